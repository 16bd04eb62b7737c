"""Trials on a real controller process: start, record, follow, finish, trip and refusals."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.commands import CommandKind
from controller.control.safety import SafetyLimits
from controller.protocols.protocol import Block, Protocol, compile_protocol
from controller.rt.link import Ack, LinkClient
from server.trials.recording import read_recording
from server.trials.runner import TrialRunner, TrialStartError

POSE = (0.35, 0.35, 0.0, 1.0)


class Station:
    """A real `limpact controller` process (real-time: SCHED_FIFO, pinned, mlockall, as in
    production; without them this VM stalled an unlocked process for up to 216 ms now and then
    while it touches new memory), a client and a heartbeat thread."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "controller.cli",
                "controller",
                "--station",
                name,
                # this VM steals ~20 ms from a core now and then: these tests are about the
                # trial flow, not the loop's timing (the sim's plant waits for a stall)
                "--sim-overrun-streak",
                "1000",
                "--sim-heartbeat-timeout",  # this test's heartbeat is a thread of pytest
                "1.0",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        self.client = LinkClient.attach(name, timeout_s=30.0)
        deadline = time.monotonic() + 30
        while not self.client.controller_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        self._lock = threading.Lock()
        self._beating = True
        self._beat = threading.Thread(target=self._beat_loop, daemon=True)
        self._beat.start()

    def _beat_loop(self) -> None:
        while self._beating:
            self.client.beat()
            time.sleep(0.01)

    def send(self, kind, payload, timeout_s):
        with self._lock:
            return self.client.send_command(kind, payload, timeout_s)

    def pose(self) -> np.ndarray:
        _, vals = self.client.newest()
        names = self.client.channel_names
        return np.array([vals[names.index(f"q_q{j}")] for j in range(1, 5)])

    def close(self) -> None:
        self._beating = False
        self._beat.join(1)
        self.client.detach()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture()
def station() -> Iterator[Station]:
    st = Station(f"trial-{uuid.uuid4().hex[:8]}")
    yield st
    st.close()


def torque_program(amplitude: float = 1.0):
    block = Block(
        "torque_prbs", joints=(4,), amplitude=amplitude, prbs_bits=8, periods=2, rest_after_s=0.2
    )
    return compile_protocol(Protocol("t", (block,), start_pose_rad=POSE))


def test_a_trial_plays_records_every_sample_and_completes(station: Station, tmp_path: Path) -> None:
    prog = torque_program()
    done = []
    runner = TrialRunner(
        station.client,
        station.send,
        prog,
        SafetyLimits(),
        tmp_path / "t1.arrows",
        "t1",
        on_finish=done.append,
    )
    runner.start()
    seen = []
    while runner.wait(0.1) is None:
        seen.append(runner.progress()["percent"])
    result = runner.result
    assert result is not None and result.status == "completed", result
    assert result.samples_played == prog.n_samples
    assert done == [result]
    assert seen and seen == sorted(seen) and max(seen) <= 100.0
    stats = result.recording
    assert stats is not None and stats.lost == 0 and stats.complete
    rec = read_recording(tmp_path / "t1.arrows")
    assert rec.gaps() == 0
    # every program sample is in the recording, in order
    running = rec.channels["safety_state"] == 3  # RUNNING
    idx = rec.channels["program_index"].astype(int)[running]
    np.testing.assert_array_equal(idx, np.arange(1, prog.n_samples + 1))
    # and the reference torque recorded is the program's
    ref = rec.channels["ref_tau_q4"][running]
    np.testing.assert_allclose(ref, prog.ref_torque_nm[:, 3].astype(np.float32), atol=1e-6)
    assert runner.progress()["percent"] == 100.0


def _gravity_now(station: Station) -> tuple[np.ndarray, np.ndarray]:
    """The newest sample's measured pose and the controller's gravity torque."""
    _, vals = station.client.newest()
    names = station.client.channel_names
    q = np.array([vals[names.index(f"q_q{j}")] for j in range(1, 5)])
    g = np.array([vals[names.index(f"gravity_q{j}")] for j in range(1, 5)])
    return q, g


def test_the_controller_compensates_the_arm_of_the_session_it_runs(
    station: Station, tmp_path: Path
) -> None:
    from controller.anthropometry import patient_arm
    from controller.control.model import ExoModel

    def send(kind: CommandKind, payload: list[float], timeout_s: float) -> Ack:
        ack = station.send(kind, payload, timeout_s)
        acks.append((kind, ack.reason))
        return ack

    for n, arm in enumerate([(75.0, 0.30, 0.25), (95.0, 0.32, 0.24)]):
        acks: list[tuple[CommandKind, str]] = []
        prog = compile_protocol(
            Protocol("t", (Block("torque_prbs", joints=(4,), amplitude=1.0, prbs_bits=8),)),
            SafetyLimits(),
            current_pose_rad=station.pose(),
        )
        path = tmp_path / f"arm{n}.arrows"
        runner = TrialRunner(station.client, send, prog, SafetyLimits(), path, f"a{n}", arm=arm)
        t0 = time.monotonic()
        runner.start()
        result = runner.wait(30.0)
        assert result is not None and result.status == "completed", result
        assert acks[0][0] == CommandKind.SET_ARM
        assert f"{arm[0]:g} kg, upper arm {arm[1]:.3f} m, forearm {arm[2]:.3f} m" in acks[0][1]
        if n == 1:  # the second arm came while the station was powered: it was blended in
            assert "blending in over 2 s" in acks[0][1]
            assert time.monotonic() - t0 > 2.0
        q, g = _gravity_now(station)
        model = ExoModel(arm[1], arm[2], load=patient_arm(*arm))
        np.testing.assert_allclose(g, model.gravity(q), atol=1e-6)
        exo_alone = ExoModel(arm[1], arm[2]).gravity(q)
        assert abs(float(g[1] - exo_alone[1])) > 3.0  # the arm's share of the shoulder torque


def test_progress_never_writes_the_sample_the_follower_decides_from(
    station: Station, tmp_path: Path
) -> None:
    """Progress requests come on request threads at any time; the follower reads the newest
    sample into its own buffer and takes the outcome from it. A progress call that read into
    the same buffer could change (or tear) that sample between the follower's read and use."""
    runner = TrialRunner(
        station.client, station.send, torque_program(), SafetyLimits(), tmp_path / "p.arrows", "p"
    )
    deadline = time.monotonic() + 5.0
    while station.client.newest(np.zeros(len(station.client.channel_names))) is None:
        assert time.monotonic() < deadline, "the station published no sample"
        time.sleep(0.01)
    runner._last[:] = -7.0
    answer = runner.progress()
    assert answer["state"] != "UNKNOWN" and answer["status"] == "running"
    assert (runner._last == -7.0).all()


def test_samples_from_before_the_start_are_not_taken_for_the_end_of_the_program(
    station: Station, tmp_path: Path
) -> None:
    # The START ack is written inside the tick that handles it, before that tick's sample is
    # published. A recorder that drained the ring right after the ack could end its batch on
    # a sample that still said ARMED, a few ticks after the one taken at ARM, and that once
    # ended the trial at its start ("failed": the program played on unrecorded).
    from controller.control.safety import SafetyState

    def slow_start(kind: CommandKind, payload: list[float], timeout_s: float) -> Ack:
        if kind == CommandKind.START:
            time.sleep(0.005)  # a loaded server: START leaves some ticks after ARM
        return station.send(kind, payload, timeout_s)

    prog = torque_program()
    runner = TrialRunner(
        station.client, slow_start, prog, SafetyLimits(), tmp_path / "t.arrows", "t"
    )
    runner.start()
    names = station.client.channel_names
    before_start = np.arange(runner.started_tick + 1, runner._start_seen_tick + 1)
    assert before_start.size >= 3
    samples = np.zeros((before_start.size, len(names)))
    samples[:, names.index("safety_state")] = SafetyState.ARMED
    assert not runner._program_over(before_start, samples)
    result = runner.wait(30.0)
    assert result is not None and result.status == "completed", result
    assert result.samples_played == prog.n_samples


def test_a_recording_that_breaks_mid_trial_fails_the_trial_and_says_why(
    station: Station, tmp_path: Path
) -> None:
    prog = torque_program()
    runner = TrialRunner(
        station.client, station.send, prog, SafetyLimits(), tmp_path / "t.arrows", "t"
    )
    runner.start()
    assert runner.recorder is not None
    runner.recorder._file.close()  # the disk went away under the recorder
    result = runner.wait(30.0)
    try:
        assert result is not None and result.status == "failed", result
        # the recorder's error stopped the program: nothing plays on unrecorded
        assert result.reason.startswith("the recording could not be written")
        assert "ValueError" in result.reason and "silent" not in result.reason
        assert "the program was stopped after" in result.reason
        assert result.samples_played < prog.n_samples
        got = station.client.newest()
        assert got is not None
        assert int(got[1][station.client.channel_names.index("safety_state")]) != 3  # RUNNING
    finally:
        station.send(CommandKind.STOP, [], 1.0)


def test_a_position_trial_refused_far_from_the_arm_leaves_nothing_playing(
    station: Station, tmp_path: Path
) -> None:
    block = Block("ramp_and_hold", joints=(4,), amplitude=0.3, velocity_rad_s=2.0, hold_s=0.2)
    far = (0.35, 0.35, 0.0, 1.6)
    prog = compile_protocol(Protocol("p", (block,), start_pose_rad=far))  # no transfer move
    runner = TrialRunner(
        station.client, station.send, prog, SafetyLimits(), tmp_path / "p.arrows", "p"
    )
    with pytest.raises(TrialStartError, match=r"ARM refused.*from the current pose"):
        runner.start()
    assert not (tmp_path / "p.arrows").exists()
    # with the transfer move from the current pose it starts
    prog2 = compile_protocol(
        Protocol("p", (block,), start_pose_rad=far), current_pose_rad=station.pose()
    )
    runner2 = TrialRunner(
        station.client, station.send, prog2, SafetyLimits(), tmp_path / "p2.arrows", "p2"
    )
    runner2.start()
    result = runner2.wait(60)
    assert result is not None and result.status == "completed", result


def test_an_operator_stop_ends_the_trial_as_aborted(station: Station, tmp_path: Path) -> None:
    block = Block("zero_impedance", duration_s=20.0)
    prog = compile_protocol(Protocol("z", (block,), start_pose_rad=POSE))
    runner = TrialRunner(
        station.client, station.send, prog, SafetyLimits(), tmp_path / "z.arrows", "z"
    )
    runner.start()
    time.sleep(0.5)
    assert runner.stop("patient asked to stop").accepted
    result = runner.wait(10)
    assert result is not None and result.status == "aborted"
    assert result.reason == "patient asked to stop"
    assert 0 < result.samples_played < prog.n_samples
    assert read_recording(tmp_path / "z.arrows").gaps() == 0


def test_a_trip_during_a_trial_ends_it_and_names_the_fault(
    station: Station, tmp_path: Path
) -> None:
    lim = SafetyLimits(torque_limit_nm=(30.0, 30.0, 30.0, 6.0))
    prog = torque_program(amplitude=5.5)
    runner = TrialRunner(station.client, station.send, prog, lim, tmp_path / "x.arrows", "x")
    runner.start()
    result = runner.wait(60)
    assert result is not None and result.status == "tripped", result
    assert "TORQUE_LIMIT" in result.faults
    assert result.samples_played < prog.n_samples
    rec = read_recording(tmp_path / "x.arrows")
    assert rec.n_samples > 0 and rec.gaps() == 0
    # a new trial is refused until the fault is reset
    again = TrialRunner(
        station.client, station.send, torque_program(), SafetyLimits(), tmp_path / "y.arrows", "y"
    )
    with pytest.raises(TrialStartError, match=r"FAULT.*TORQUE_LIMIT.*reset"):
        again.start()
    assert station.send(CommandKind.RESET_FAULT, [], 1.0).accepted


def test_limits_beyond_the_device_refuse_the_start(station: Station, tmp_path: Path) -> None:
    # SafetyLimits refuses 40 N m itself; a SET_LIMITS payload built by hand is refused by the
    # controller with its reason.
    ack = station.send(CommandKind.SET_LIMITS, [40.0] * 4 + [250.0] + [0.0] * 8, 1.0)
    assert not ack.accepted and "36" in ack.reason
