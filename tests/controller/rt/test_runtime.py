"""Tests of the controller process (controller/rt/runtime.py, ``limpact controller`` / ``doctor``).

Everything here runs real processes on real /dev/shm segments: ``python -m controller.cli
controller --station NAME`` as a child, a :class:`LinkClient` in the test process (the server's
side), and, for the watchdog, a separate "server" child that beats and is then stopped, killed
or told to stop beating. Station names are unique per test run; every segment is removed at
the end.

Trip times are measured on the controller's own evidence: the first published sample in the
safe state carries its UTC stamp (``utc_s``), the server's last beat is the monotonic time in
the segment's server-beat field (docs/shared-memory.md), and the two clocks are related by
reading both in the test process.
"""

from __future__ import annotations

import gc
import json
import math
import mmap
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from controller.cli import main as cli_main
from controller.commands import CommandKind
from controller.control.safety import Fault, SafetyState
from controller.control.station import CHANNEL_INDEX, channel_slice
from controller.control.tick import Mode
from controller.device import N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.process import create_process
from controller.rt.link import Ack, AckStatus, LinkClient, segment_path
from controller.rt.runtime import (
    PERIOD_NS,
    ControllerProcess,
    ExternalClockPacer,
    RuntimeOptions,
    TimingStats,
)
from controller.sim.design import sim_design

REPO = Path(__file__).resolve().parents[3]
PREFIX = f"rt{os.getpid()}"
FORBIDDEN = ("server", "web", "fastapi", "uvicorn", "starlette", "viser", "sqlalchemy", "pydantic")
START_TIMEOUT_S = 60.0

I_STATE = CHANNEL_INDEX["safety_state"]
I_MODE = CHANNEL_INDEX["mode"]
I_LATCHED = CHANNEL_INDEX["faults_latched"]
I_PROG_ID = CHANNEL_INDEX["program_id"]
I_PROG_INDEX = CHANNEL_INDEX["program_index"]
I_UTC = CHANNEL_INDEX["utc_s"]
I_LATENESS = CHANNEL_INDEX["lateness_us"]
Q = channel_slice("q")
VALVE = channel_slice("valve")


# ------------------------------------------------------------------------------ processes
def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "controller.cli", *args]


# Several controllers run at once here, all pinned to the same CPU: a short spin keeps their sum
# well below that CPU. That CPU is the first, not the default last one, where other people's
# controllers (started with the defaults) may be running on a shared machine at SCHED_FIFO.
SPIN = ("--spin-us", "100", "--cpu", str(min(os.sched_getaffinity(0))))


def _spawn_controller(station: str, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        _cli("controller", "--station", station, *SPIN, *extra),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _output(proc: subprocess.Popen[str]) -> str:
    try:
        out, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return f"stdout:\n{out}\nstderr:\n{err}"


def _attach(station: str, proc: subprocess.Popen[str]) -> LinkClient:
    """Attach once the controller beats; fail with its output if it dies first."""
    deadline = time.monotonic() + START_TIMEOUT_S
    client: LinkClient | None = None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"controller {station} exited with {proc.returncode}\n{_output(proc)}")
        if client is None:
            try:
                client = LinkClient.attach(station)
            except FileNotFoundError:
                time.sleep(0.02)
                continue
        if client.controller_alive():
            return client
        time.sleep(0.02)
    pytest.fail(f"controller {station} did not start within {START_TIMEOUT_S:g} s")


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def _remove_segment(station: str) -> None:
    path = segment_path(station)
    if path.exists():
        path.unlink()


@dataclass
class Running:
    station: str
    proc: subprocess.Popen[str]
    client: LinkClient | None = None

    def attach(self) -> LinkClient:
        if self.client is None:
            self.client = _attach(self.station, self.proc)
        return self.client


class Beater:
    """The server's heartbeat from a thread of the test process (200 Hz)."""

    def __init__(self, client: LinkClient) -> None:
        self.client = client
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
            time.sleep(0.02)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.client.beat()
            time.sleep(0.005)

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None


_SERVER_CHILD = r"""
import signal, sys, time
from controller.rt.link import LinkClient
client = LinkClient.attach(sys.argv[1])
beating = [True]
signal.signal(signal.SIGUSR1, lambda *_: beating.clear())  # stop beating, stay alive
print("beating", flush=True)
while True:
    if beating:
        client.beat()
    time.sleep(0.005)
"""


def _spawn_server_child(station: str) -> subprocess.Popen[str]:
    """A separate "server" process that beats every 5 ms (until SIGUSR1 stops its beat)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _SERVER_CHILD, station],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "beating"
    time.sleep(0.03)
    return proc


# ------------------------------------------------------------------------------ segment bytes
def _offsets(station: str) -> tuple[int, ...]:
    with open(segment_path(station), "rb") as f:
        head = f.read(160)
    return struct.unpack_from("<8Q", head, 96)


def _server_beat_ns(station: str) -> int:
    """Monotonic ns of the server's last beat, from the segment (docs/shared-memory.md)."""
    off = _offsets(station)[1]
    with open(segment_path(station), "rb") as f:
        f.seek(off + 8)
        return int(struct.unpack("<q", f.read(8))[0])


def _raw_command(station: str, kind: int, payload: list[float]) -> tuple[int, str]:
    """Write a command into the mailbox byte by byte, without the client's checks (a buggy or
    hostile client), and wait for the acknowledgement: ``(status, reason)``."""
    offsets = _offsets(station)
    mbox, ack = offsets[3], offsets[4]
    with open(segment_path(station), "r+b") as f, mmap.mmap(f.fileno(), 0) as mm:
        version, seq = struct.unpack_from("<QQ", mm, mbox)
        seq += 1
        struct.pack_into("<Q", mm, mbox, version + 1)
        struct.pack_into("<II", mm, mbox + 16, kind, len(payload))
        struct.pack_into(f"<{len(payload)}d", mm, mbox + 24, *payload)
        struct.pack_into("<Q", mm, mbox + 8, seq)
        struct.pack_into("<Q", mm, mbox, version + 2)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            ack_version, ack_seq = struct.unpack_from("<QQ", mm, ack)
            if not ack_version & 1 and ack_seq == seq:
                status, n = struct.unpack_from("<II", mm, ack + 16)
                reason = bytes(mm[ack + 24 : ack + 24 + n]).decode("utf-8")
                return int(status), reason
            time.sleep(0.0005)
    pytest.fail(f"no acknowledgement of raw command kind {kind}")


# ------------------------------------------------------------------------------ helpers
def _newest(client: LinkClient) -> tuple[int, np.ndarray]:
    got = client.newest()
    assert got is not None
    return got


def _state(client: LinkClient) -> SafetyState:
    return SafetyState(int(_newest(client)[1][I_STATE]))


def _wait_for(
    client: LinkClient, predicate: Callable[[np.ndarray], bool], timeout_s: float = 2.0
) -> tuple[int, np.ndarray]:
    deadline = time.monotonic() + timeout_s
    while True:
        tick, sample = _newest(client)
        if predicate(sample):
            return tick, sample
        if time.monotonic() > deadline:
            pytest.fail(f"condition not met within {timeout_s} s; {_diagnosis(client)}")
        time.sleep(0.001)


def _in_state(state: SafetyState) -> Callable[[np.ndarray], bool]:
    return lambda s: int(s[I_STATE]) == state


def _command(client: LinkClient, kind: CommandKind, payload: tuple[float, ...]) -> Ack:
    """Send a command; return its ack once the sample of the tick that handled it is out.

    The ack is written inside tick k, before k is published and beaten; the controller's last
    beat is then k - 1 or k, so sample (last beat + 1) is k or later.
    """
    ack = client.send_command(kind, payload)
    _wait_for_tick(client, client.controller_tick + 1)
    return ack


def _diagnosis(client: LinkClient) -> str:
    """What the station says about itself (for failure messages)."""
    tick, sample = _newest(client)
    _, recent, _ = client.read_since(tick - 3000)
    return (
        f"state {SafetyState(int(sample[I_STATE])).name}, faults latched "
        f"{Fault(int(sample[I_LATCHED]))!r}, worst lateness in the last 3 s "
        f"{recent[:, I_LATENESS].max():.0f} us"
    )


def _send(client: LinkClient, kind: CommandKind, *payload: float) -> str:
    ack = _command(client, kind, payload)
    assert ack.accepted, f"{kind.name} refused: {ack.reason}; {_diagnosis(client)}"
    return ack.reason


def _refused(client: LinkClient, kind: CommandKind, *payload: float) -> str:
    ack = _command(client, kind, payload)
    assert ack.status is AckStatus.REFUSED, f"{kind.name} accepted: {ack.reason}"
    assert ack.reason
    return ack.reason


def _wait_for_tick(client: LinkClient, tick: int, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _newest(client)[0] < tick:
        assert time.monotonic() < deadline, f"the controller did not reach tick {tick}"
        time.sleep(0.0005)


def _to_idle(client: LinkClient, beater: Beater) -> None:
    """Bring the station to IDLE with a fresh heartbeat, whatever it was in."""
    beater.start()
    state = _state(client)
    if state in (SafetyState.FAULT, SafetyState.ESTOP):
        _send(client, CommandKind.RESET_FAULT)
        state = _state(client)
    if state in (SafetyState.ARMED, SafetyState.RUNNING):
        _send(client, CommandKind.STOP)
    if _state(client) == SafetyState.OFF:
        _send(client, CommandKind.POWER_ON)
    assert _state(client) == SafetyState.IDLE


def _hold_program(client: LinkClient, seconds: float) -> int:
    q = _newest(client)[1][Q]
    n = round(seconds * 1000)
    ref_q = np.tile(q, (n, 1))
    zeros = np.zeros((n, N_JOINTS))
    return client.write_program(ref_q, zeros, zeros)


def _recover_from_a_vm_stall(client: LinkClient) -> None:
    """This VM now and then stalls for 20 ms or more (docs/runtime.md), which trips the
    overrun streak, as it should; a test that is not about it resets and goes on."""
    sample = _newest(client)[1]
    if int(sample[I_STATE]) == SafetyState.FAULT and int(sample[I_LATCHED]) == Fault.OVERRUN_STREAK:
        _send(client, CommandKind.RESET_FAULT)
        _send(client, CommandKind.POWER_ON)


def _start_hold_program(client: LinkClient) -> int:
    _recover_from_a_vm_stall(client)
    pid = _hold_program(client, 30.0)
    _send(client, CommandKind.ARM, pid, int(Mode.POSITION))
    _send(client, CommandKind.START)
    _wait_for(client, _in_state(SafetyState.RUNNING))
    return pid


def _first_in_state(
    client: LinkClient, after_tick: int, state: SafetyState
) -> tuple[int, np.ndarray]:
    ticks, samples, lost = client.read_since(after_tick)
    assert lost == 0
    hits = np.nonzero(samples[:, I_STATE] == state)[0]
    assert hits.size, f"no sample in {state.name} after tick {after_tick}"
    return int(ticks[hits[0]]), samples[hits[0]]


def _trip_delay_s(station: str, trip_sample: np.ndarray) -> float:
    """Seconds from the server's last beat to the first sample in the safe state."""
    offset_ns = time.time_ns() - time.monotonic_ns()
    trip_mono_s = trip_sample[I_UTC] - offset_ns * 1e-9
    return float(trip_mono_s - _server_beat_ns(station) * 1e-9)


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def controllers() -> Iterator[dict[str, Running]]:
    """Three controllers started together (their start-ups overlap): the shared one and two
    that the tests end (SIGTERM, kill -9)."""
    # The shared one's tests are not about the overrun streak: a stall of this VM (20-65 ms
    # seen) must not trip it under them (the trip itself is tested in test_safety.py).
    extra = {"main": ("--sim-overrun-streak", "1000"), "term": (), "kill": ()}
    running = {
        tag: Running(f"{PREFIX}-{tag}", _spawn_controller(f"{PREFIX}-{tag}", *extra[tag]))
        for tag in ("main", "term", "kill")
    }
    yield running
    for r in running.values():
        if r.client is not None:
            r.client.detach()
        _stop(r.proc)
        _remove_segment(r.station)


@pytest.fixture(scope="module")
def main(controllers: dict[str, Running]) -> Running:
    controllers["main"].attach()
    return controllers["main"]


@pytest.fixture
def client(main: Running) -> LinkClient:
    assert main.client is not None
    return main.client


@pytest.fixture
def beater(client: LinkClient) -> Iterator[Beater]:
    b = Beater(client)
    b.start()
    yield b
    b.stop()


@pytest.fixture
def server_children() -> Iterator[list[subprocess.Popen[str]]]:
    children: list[subprocess.Popen[str]] = []
    yield children
    for child in children:
        if child.poll() is None:
            child.kill()
        child.wait()
        if child.stdout is not None:
            child.stdout.close()


# ------------------------------------------------------------------------------ tests
def test_ticks_advance_at_1_khz_with_timing_in_every_sample(client: LinkClient) -> None:
    tick0, t0 = client.controller_tick, time.monotonic()
    time.sleep(3.0)  # long enough that one stall of this VM (65 ms seen) stays inside 5 %
    tick1, t1 = client.controller_tick, time.monotonic()
    rate_hz = (tick1 - tick0) / (t1 - t0)
    assert 950.0 <= rate_hz <= 1050.0
    ticks, samples, lost = client.read_since(tick1 - 500)
    assert lost == 0
    assert np.array_equal(ticks, np.arange(ticks[0], ticks[0] + ticks.size))  # one per tick
    assert np.all(samples[:, I_LATENESS] >= 0.0)
    assert np.all(samples[:, CHANNEL_INDEX["compute_us"]] > 0.0)
    assert client.channel_names[I_STATE] == "safety_state"


def test_a_program_plays_to_its_end_and_the_station_holds_in_idle(
    client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    _send(client, CommandKind.SET_MODE, int(Mode.HOLD))
    assert int(_newest(client)[1][I_MODE]) == Mode.HOLD
    q0 = _newest(client)[1][Q]
    n = 400
    ref_q = np.tile(q0, (n, 1))
    ref_q[:, 3] += 0.05 * 0.5 * (1 - np.cos(np.linspace(0, np.pi, n)))  # elbow +0.05 rad
    ref_qd = np.gradient(ref_q, 1e-3, axis=0)
    pid = client.write_program(ref_q, ref_qd, np.zeros((n, N_JOINTS)))
    assert "armed" in _send(client, CommandKind.ARM, pid, int(Mode.POSITION))
    assert _state(client) == SafetyState.ARMED
    _send(client, CommandKind.START)
    _, mid = _wait_for(client, lambda s: 100 <= s[I_PROG_INDEX] < n)
    assert int(mid[I_STATE]) == SafetyState.RUNNING and int(mid[I_PROG_ID]) == pid
    _, end = _wait_for(client, _in_state(SafetyState.IDLE))
    assert int(end[I_MODE]) == Mode.HOLD
    assert int(end[I_PROG_INDEX]) == n and int(end[I_PROG_ID]) == 0
    time.sleep(0.3)
    q_end = _newest(client)[1][Q]
    assert abs(q_end[3] - ref_q[-1, 3]) < 0.02  # the elbow followed the program
    # The program was released when it ended: the buffer may be written again.
    assert client.write_program(ref_q, ref_qd, np.zeros((n, N_JOINTS))) == pid + 1


def test_stop_returns_a_running_program_to_idle_and_releases_it(
    client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    pid = _start_hold_program(client)
    _wait_for(client, lambda s: s[I_PROG_INDEX] > 50)
    _send(client, CommandKind.STOP)
    _, sample = _wait_for(client, _in_state(SafetyState.IDLE))
    assert int(sample[I_LATCHED]) == 0
    assert _hold_program(client, 1.0) == pid + 1


def test_abort_latches_a_fault_that_only_reset_clears_and_the_black_box_holds_2_s(
    client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    _wait_for_tick(client, 2100)  # more than the black box's 2 s have been published
    _start_hold_program(client)
    time.sleep(0.1)
    before = client.controller_tick
    _send(client, CommandKind.ABORT)
    trip_tick, trip = _first_in_state(client, before, SafetyState.FAULT)
    assert int(trip[I_LATCHED]) & Fault.OPERATOR_ABORT
    assert np.all(trip[VALVE] == 0.0)
    # Latched: power on and arm are refused, and it stays in FAULT while nothing is done.
    assert "FAULT" in _refused(client, CommandKind.POWER_ON)
    time.sleep(0.2)
    assert _state(client) == SafetyState.FAULT
    box = client.read_blackbox()
    assert box is not None
    assert box.trip_tick == trip_tick
    assert box.ticks.size == 2000  # 2 s at 1 kHz
    assert np.array_equal(box.ticks, np.arange(trip_tick - 1999, trip_tick + 1))
    assert box.samples[-1, I_STATE] == SafetyState.FAULT
    assert box.samples[-2, I_STATE] == SafetyState.RUNNING
    assert "FAULT -> OFF" in _send(client, CommandKind.RESET_FAULT)
    _, sample = _newest(client)
    assert int(sample[I_STATE]) == SafetyState.OFF and int(sample[I_LATCHED]) == 0


def test_an_arm_outside_the_patient_range_is_brought_back_inside_over_the_link(
    client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    _send(client, CommandKind.POWER_OFF)
    q = _newest(client)[1][Q]
    lo = [float(v) for v in ROM_MIN_RAD]
    lo[0] = float(q[0]) + 0.03  # the patient's minimum now lies above where the arm rests
    patient = [20.0] * 4 + [250.0] + lo + [float(v) for v in ROM_MAX_RAD]
    try:
        _send(client, CommandKind.SET_LIMITS, *patient)
        reason = _refused(client, CommandKind.POWER_ON)
        assert "range-of-motion stop on q1" in reason and "return_to_range" in reason, reason
        assert "returning q1 (shoulder abduction)" in _send(client, CommandKind.RETURN_TO_RANGE)
        _, done = _wait_for(
            client,
            lambda s: int(s[I_STATE]) == SafetyState.IDLE and int(s[I_MODE]) == Mode.HOLD,
            timeout_s=5.0,
        )
        assert int(done[I_LATCHED]) == 0, _diagnosis(client)
        time.sleep(0.3)
        tick, now = _newest(client)
        assert int(now[I_STATE]) == SafetyState.IDLE, _diagnosis(client)
        assert lo[0] < float(now[Q][0]) < lo[0] + 0.1  # inside, near the soft wall's edge
        _, recent, _ = client.read_since(tick - 250)
        assert np.all(recent[:, Q][:, 0] >= lo[0])  # and it stays there
    finally:
        _command(client, CommandKind.POWER_OFF, ())
        if _state(client) == SafetyState.OFF:
            _command(client, CommandKind.SET_LIMITS, tuple(
                [20.0] * 4 + [250.0] + [float(v) for v in ROM_MIN_RAD]
                + [float(v) for v in ROM_MAX_RAD]
            ))  # fmt: skip


def test_bad_commands_are_refused_with_a_reason_and_the_loop_keeps_ticking(
    main: Running, client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    tick_before = client.controller_tick
    good = [20.0] * 4 + [250.0] + list(ROM_MIN_RAD) + list(ROM_MAX_RAD)
    assert "accepted" in _send(client, CommandKind.SET_LIMITS, *good)

    too_much_torque = list(good)
    too_much_torque[1] = 40.0
    reason = _refused(client, CommandKind.SET_LIMITS, *too_much_torque)
    assert "torque_limit_nm[1] 40" in reason and "36" in reason
    rom_outside = list(good)
    rom_outside[5 + 4 + 3] = float(ROM_MAX_RAD[3]) + 0.2  # elbow beyond Table I's 135 deg
    assert "rom_max_rad[3]" in _refused(client, CommandKind.SET_LIMITS, *rom_outside)
    rom_below = list(good)
    rom_below[5] = float(ROM_MIN_RAD[0]) - 0.1
    assert "rom_min_rad[0]" in _refused(client, CommandKind.SET_LIMITS, *rom_below)

    assert "needs 13 payload values; got 4" in _refused(client, CommandKind.SET_LIMITS, 1, 2, 3, 4)
    assert "ARM needs 2 payload values; got 1" in _refused(client, CommandKind.ARM, 1)
    assert "SET_MODE needs 1 payload values; got 3" in _refused(
        client, CommandKind.SET_MODE, 1, 2, 3
    )
    assert "SET_MODE mode 7" in _refused(client, CommandKind.SET_MODE, 7)
    assert "POWER_ON needs 0 payload values; got 1" in _refused(client, CommandKind.POWER_ON, 5)
    assert "ARM refused" in _refused(client, CommandKind.ARM, 999, int(Mode.POSITION))

    # What the client library would never send: written into the mailbox directly.
    status, reason = _raw_command(main.station, 99, [])
    assert status == AckStatus.REFUSED and reason == "unknown command kind 99"
    status, reason = _raw_command(main.station, int(CommandKind.SET_MODE), [math.nan])
    assert status == AckStatus.REFUSED and "payload[0] is nan; allowed: finite" in reason
    status, reason = _raw_command(main.station, int(CommandKind.SET_LIMITS), [*good[:12], math.inf])
    assert status == AckStatus.REFUSED and "payload[12] is inf" in reason
    status, reason = _raw_command(main.station, int(CommandKind.ARM), [1.0] * 40)
    assert status == AckStatus.REFUSED and "ARM needs 2 payload values; got 32" in reason

    # None of it tripped anything, and the loop went on.
    time.sleep(0.05)
    tick, sample = _newest(client)
    assert int(sample[I_STATE]) == SafetyState.IDLE and int(sample[I_LATCHED]) == 0
    assert tick > tick_before + 10
    assert client.controller_alive()
    assert main.proc.poll() is None


def test_heartbeat_stopped_while_running_trips_within_120_ms_of_the_last_beat(
    main: Running, client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    _start_hold_program(client)
    before = client.controller_tick
    beater.stop()
    _wait_for(client, _in_state(SafetyState.FAULT), timeout_s=1.0)
    _, trip = _first_in_state(client, before, SafetyState.FAULT)
    assert int(trip[I_LATCHED]) & Fault.HEARTBEAT_LOST
    assert np.all(trip[VALVE] == 0.0)
    assert 0.1 < _trip_delay_s(main.station, trip) <= 0.12
    # Beating again does not clear the latched fault; the reset does.
    beater.start()
    time.sleep(0.2)
    assert _state(client) == SafetyState.FAULT
    _send(client, CommandKind.RESET_FAULT)
    assert _state(client) == SafetyState.OFF


@pytest.mark.parametrize("how", ["kill -9", "SIGSTOP", "stops beating"])
def test_a_silenced_server_process_trips_the_heartbeat_within_120_ms(
    how: str,
    main: Running,
    client: LinkClient,
    beater: Beater,
    server_children: list[subprocess.Popen[str]],
) -> None:
    _to_idle(client, beater)
    beater.stop()  # from now on only the child process beats
    child = _spawn_server_child(main.station)
    server_children.append(child)
    _start_hold_program(client)
    before = client.controller_tick
    if how == "kill -9":
        child.kill()
    elif how == "SIGSTOP":
        child.send_signal(signal.SIGSTOP)
    else:
        child.send_signal(signal.SIGUSR1)
    _wait_for(client, _in_state(SafetyState.FAULT), timeout_s=2.0)
    _, trip = _first_in_state(client, before, SafetyState.FAULT)
    assert int(trip[I_LATCHED]) & Fault.HEARTBEAT_LOST
    assert np.all(trip[VALVE] == 0.0)
    assert 0.1 < _trip_delay_s(main.station, trip) <= 0.12
    if how == "stops beating":
        assert child.poll() is None  # the server process is alive, only its beat stopped
    child.kill()
    _to_idle(client, beater)


def test_arm_is_refused_without_a_server_heartbeat(
    main: Running, client: LinkClient, beater: Beater
) -> None:
    _to_idle(client, beater)
    pid = _hold_program(client, 1.0)
    beater.stop()
    time.sleep(0.15)
    assert "heartbeat is stale" in _refused(client, CommandKind.ARM, pid, int(Mode.POSITION))
    assert _state(client) == SafetyState.IDLE


def test_a_second_controller_on_the_station_is_refused(main: Running) -> None:
    out = subprocess.run(
        _cli("controller", "--station", main.station),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=START_TIMEOUT_S,
    )
    assert out.returncode == 2
    assert f"station {main.station!r} already has a controller (pid {main.proc.pid})" in out.stderr
    assert main.client is not None and main.client.controller_alive()


def test_sigterm_stops_cleanly_in_the_safe_state_and_removes_the_segment(
    controllers: dict[str, Running],
) -> None:
    r = controllers["term"]
    client = r.attach()
    _send(client, CommandKind.POWER_ON)
    assert _state(client) == SafetyState.IDLE
    r.proc.send_signal(signal.SIGTERM)
    assert r.proc.wait(timeout=10) == 0
    out = _output(r.proc)
    assert "stopped (SIGTERM)" in out
    _, last = _newest(client)  # the last sample the controller published
    assert int(last[I_STATE]) == SafetyState.OFF
    assert np.all(last[VALVE] == 0.0)
    assert not client.controller_alive()
    assert not segment_path(r.station).exists()


def test_a_killed_controller_is_noticed_by_the_client_within_100_ms(
    controllers: dict[str, Running],
) -> None:
    r = controllers["kill"]
    client = r.attach()
    assert client.controller_alive()
    t_kill = time.monotonic()
    r.proc.kill()
    while client.controller_alive():
        assert time.monotonic() - t_kill < 1.0
        time.sleep(0.0005)
    assert time.monotonic() - t_kill < 0.1
    r.proc.wait()
    _remove_segment(r.station)


_IMPORT_CHECK = r"""
import json, sys
from controller.cli import main
rc = main(["controller", "--station", sys.argv[1], "--seconds", "0.3", *sys.argv[3:]])
forbidden = tuple(sys.argv[2].split(","))
bad = sorted(m for m in sys.modules if m.split(".")[0] in forbidden)
print(json.dumps({"rc": rc, "bad": bad, "runtime": "controller.rt.runtime" in sys.modules}))
"""
DAQ_STATION = f"{PREFIX}-daq"
IMPORTS_STATION = f"{PREFIX}-imports"
_ONE_SHOT = {
    "imports": [sys.executable, "-c", _IMPORT_CHECK, IMPORTS_STATION, ",".join(FORBIDDEN), *SPIN],
    # the one-shots run side by side: a stall of this VM must not trip the report's run
    "doctor-json": _cli(
        "doctor", "--seconds", "2", "--json", "--sim-overrun-streak", "1000", *SPIN
    ),
    "daq": _cli(
        "controller",
        *("--backend", "daq", "--station", DAQ_STATION),
        *("--config", str(REPO / "examples" / "daq-station.toml")),
    ),
    "no-config": _cli("controller", "--backend", "daq"),
    "bad-station": _cli("controller", "--station", "Bad Name"),
    "bad-seconds": _cli("controller", "--seconds", "-1"),
}


@dataclass
class Finished:
    returncode: int
    stdout: str
    stderr: str
    elapsed_s: float


class OneShots:
    """Commands that run to their end, all started at once (their start-ups overlap)."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.procs = {
            name: subprocess.Popen(
                cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
            for name, cmd in _ONE_SHOT.items()
        }
        self.done: dict[str, Finished] = {}

    def result(self, name: str) -> Finished:
        if name not in self.done:
            proc = self.procs[name]
            out, err = proc.communicate(timeout=START_TIMEOUT_S)
            self.done[name] = Finished(proc.returncode, out, err, time.monotonic() - self.t0)
        return self.done[name]

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
            proc.communicate()
        for station in (DAQ_STATION, IMPORTS_STATION):
            _remove_segment(station)


@pytest.fixture(scope="module")
def one_shots() -> Iterator[OneShots]:
    runs = OneShots()
    yield runs
    runs.close()


def test_the_controller_process_imports_no_web_framework(one_shots: OneShots) -> None:
    out = one_shots.result("imports")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result == {"rc": 0, "bad": [], "runtime": True}


def test_doctor_reports_the_loop_timing_and_the_realtime_grants_as_json(
    one_shots: OneShots,
) -> None:
    out = one_shots.result("doctor-json")
    assert out.returncode == 0, out.stderr
    assert out.elapsed_s >= 2.0  # paced, not free-running
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["ticks"] == 2000
    assert 0 <= r["missed"] <= r["ticks"]
    for key in ("lateness_us", "compute_us"):
        p = r[key]
        assert set(p) == {"p50", "p99", "max"}
        assert 0.0 <= p["p50"] <= p["p99"] <= p["max"]
    assert r["compute_us"]["p50"] > 0.0
    assert set(r["realtime"]) == {"sched_fifo", "affinity", "mlock"}
    assert all(isinstance(v, bool) for v in r["realtime"].values())
    assert r["state"] == "IDLE"  # doctor powers on: the whole control stack ran
    assert not segment_path(r["station"]).exists()


def test_doctor_prints_a_table_with_the_realtime_lines(
    capsys: pytest.CaptureFixture[str],
) -> None:
    # In this process (the control stack is loaded already), without real-time requests.
    handlers = (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT))
    assert cli_main(["doctor", "--seconds", "0.5", "--no-realtime", "--spin-us", "100"]) == 0
    text = capsys.readouterr().out
    assert "SCHED_FIFO: refused (not requested" in text
    assert "lateness us" in text and "compute us" in text
    assert "ticks 500," in text
    assert "realtime: sched_fifo no, affinity no, mlock no" in text
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == handlers


def test_the_daq_backend_without_nidaqmx_or_its_driver_exits_2_with_the_reason(
    one_shots: OneShots,
) -> None:
    out = one_shots.result("daq")
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("limpact: error: ")
    assert (
        "the Python package nidaqmx is not installed" in lines[0]
        or "the NI-DAQmx driver (runtime) is missing" in lines[0]
    )
    assert not segment_path(DAQ_STATION).exists()  # the link made before the backend is gone


@pytest.mark.parametrize(
    ("name", "text"),
    [
        ("no-config", "needs the station's config file (--config FILE)"),
        ("bad-station", "is not a valid station name"),
        ("bad-seconds", "--seconds -1 is out of range"),
    ],
)
def test_bad_controller_arguments_exit_2_with_one_line(
    one_shots: OneShots, name: str, text: str
) -> None:
    out = one_shots.result(name)
    assert out.returncode == 2
    assert text in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


# ------------------------------------------------------------------------------ in-process parts
def test_timing_stats_keep_a_window_and_totals_since_the_start() -> None:
    stats = TimingStats(capacity=10)
    lateness_ns = [i * 200_000 for i in range(25)]  # 0 .. 4.8 ms
    for i, late in enumerate(lateness_ns):
        stats.record(late, 50_000 + i * 1000)
    s = stats.summary()
    assert s.ticks == 25 and s.window_ticks == 10
    assert s.missed == sum(1 for x in lateness_ns if x > 1_000_000)  # over 1 ms only
    window_us = np.array(lateness_ns[-10:]) / 1e3
    assert s.lateness_us[0] == pytest.approx(np.percentile(window_us, 50))
    assert s.lateness_us[1] == pytest.approx(np.percentile(window_us, 99))
    assert s.lateness_us[2] == pytest.approx(4800.0)
    assert s.compute_us[2] == pytest.approx(74.0)
    assert s.missed_fraction == pytest.approx(s.missed / 25)
    d = s.as_dict()
    assert set(d) == {"ticks", "missed", "lateness_us", "compute_us"}
    empty = TimingStats(5).summary()
    assert empty.ticks == 0 and math.isnan(empty.lateness_us[0])


def test_external_clock_pacer_measures_late_ticks_against_the_previous_deadline() -> None:
    answers = iter([False, True, False])
    pacer = ExternalClockPacer(lambda: next(answers), PERIOD_NS)
    pacer.start(0)
    d0 = pacer.wait()
    assert d0 <= time.monotonic_ns()  # on time: the deadline is the wake-up
    time.sleep(0.003)
    d1 = pacer.wait()  # the card says it was late
    assert d1 == d0 + PERIOD_NS
    assert time.monotonic_ns() - d1 > 2_000_000
    d2 = pacer.wait()  # on time again: re-anchored at the wake-up
    assert d2 > d1 + PERIOD_NS


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"backend": "usb"}, "backend 'usb' is unknown; allowed: sim, daq"),
        ({"backend": "daq"}, "needs the station's config file"),
        ({"pacing": "busy"}, "pacing 'busy' is unknown"),
        ({"spin_us": 2000.0}, "spin_us 2000.0 is out of range"),
        ({"priority": 0}, "priority 0 is out of range"),
        ({"stats_window_s": 0.5}, "stats_window_s 0.5 s is out of range"),
        ({"start_pose_rad": (0.0, 0.0, 0.0, -0.1)}, "start_pose_rad[3] -0.1 rad is out of range"),
        ({"start_pose_rad": (0.0, 0.0)}, "must have 4 values"),
    ],
)
def test_runtime_options_are_checked_up_front(kwargs: dict[str, object], text: str) -> None:
    with pytest.raises(ValueError, match=re.escape(text)):
        RuntimeOptions(station="opts", **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a valid station name"):
        RuntimeOptions(station="Bad Name")


@pytest.fixture
def in_process() -> Iterator[ControllerProcess]:
    station = f"{PREFIX}-inproc"
    proc = create_process(RuntimeOptions(station=station, realtime=False, spin_us=100))
    # Without SCHED_FIFO in the busy test process, 20 late ticks in a row can happen; these
    # tests are about the loop's bookkeeping, not the overrun trip.
    safety = proc.station.safety
    assert safety.set_limits(replace(safety.limits, overrun_streak=1000))[0]
    yield proc
    proc.close()
    _remove_segment(station)


def test_run_in_process_stops_on_request_reports_and_removes_the_segment(
    in_process: ControllerProcess,
) -> None:
    proc = in_process
    ok, reason = proc.station.handle(CommandKind.POWER_ON, np.empty(0), proc.tick)
    assert ok, reason
    report = proc.run(0.3)
    assert report.timing.ticks == 300 and report.stop_reason == "duration"
    assert report.state == SafetyState.IDLE and report.shutdown_state == SafetyState.OFF
    assert report.error is None
    assert report.grants.as_dict() == {"sched_fifo": False, "affinity": False, "mlock": False}
    assert not segment_path(proc.options.station).exists()
    assert np.all(proc.command.valve_command_v == 0.0) and not proc.command.power_enable
    with pytest.raises(RuntimeError, match="runs once"):
        proc.run(0.1)


def test_a_stop_request_ends_the_loop_from_another_thread(in_process: ControllerProcess) -> None:
    timer = threading.Timer(0.2, in_process.request_stop, args=("test",))
    timer.start()
    t0 = time.monotonic()
    report = in_process.run()
    assert report.stop_reason == "test"
    assert 0.15 < time.monotonic() - t0 < 5.0
    assert 150 <= report.timing.ticks <= 1000


def test_set_arm_straps_the_same_arm_to_the_simulated_plant(in_process: ControllerProcess) -> None:
    proc = in_process
    assert proc.backend.model.load is None  # type: ignore[attr-defined]
    ok, reason = proc.station.handle(CommandKind.SET_ARM, np.array([80.0, 0.31, 0.24]), proc.tick)
    assert ok, reason
    plant = proc.backend.model  # type: ignore[attr-defined]
    ctl = proc.station.controller.model
    assert plant is not ctl and plant.load == ctl.load and plant.load is not None
    assert (plant.upper_arm_m, plant.forearm_m) == (0.31, 0.24)
    for _ in range(300):  # unpowered: the springs carry the arm where it hangs
        proc._tick_unpaced(beat=True)
    tau = proc.station.sample[channel_slice("tau_meas")]
    q = proc.station.sample[channel_slice("q")]
    np.testing.assert_allclose(tau, ctl.gravity(q), rtol=0.05, atol=0.5)


def test_the_tick_keeps_no_new_gc_tracked_objects(in_process: ControllerProcess) -> None:
    proc = in_process
    proc.station.handle(CommandKind.POWER_ON, np.empty(0), proc.tick)
    for _ in range(200):  # warm up (first calls, caches)
        proc._tick_unpaced(beat=True)
    gc.collect()
    before = len(gc.get_objects())
    for _ in range(2000):
        proc._tick_unpaced(beat=True)
    gc.collect()
    assert len(gc.get_objects()) - before <= 10


def test_the_sim_overrun_streak_is_for_the_simulated_backend_only() -> None:
    from controller.rt.runtime import RuntimeOptions, build_station

    with pytest.raises(ValueError, match="allowed only with the simulated backend"):
        RuntimeOptions(station="t1", backend="daq", daq_config="x.toml", sim_overrun_streak=100)
    with pytest.raises(ValueError, match="1 <= sim_overrun_streak <= 1000"):
        RuntimeOptions(station="t1", sim_overrun_streak=0)
    assert RuntimeOptions(station="t1", sim_overrun_streak=500).sim_overrun_streak == 500
    assert build_station(sim_design(), 500).safety.limits.overrun_streak == 500
    assert build_station(sim_design()).safety.limits.overrun_streak == 20
    with pytest.raises(ValueError, match="allowed only with the simulated backend"):
        RuntimeOptions(
            station="t1", backend="daq", daq_config="x.toml", sim_heartbeat_timeout_s=0.5
        )
    with pytest.raises(ValueError, match="sim_heartbeat_timeout_s"):
        RuntimeOptions(station="t1", sim_heartbeat_timeout_s=2.0)
    assert build_station(sim_design(), None, 0.5).safety.limits.heartbeat_timeout_s == 0.5
    assert build_station(sim_design()).safety.limits.heartbeat_timeout_s == 0.1
