"""Running one trial on a station: program, limits, arm, start, record, follow, finish.

:class:`TrialRunner` is the server side of a trial, below the HTTP layer. Given a compiled
program (:mod:`controller.protocols.protocol`) and the patient's safety limits it

1. checks that the controller is alive and not in a latched fault;
2. sends the patient's arm (``SET_ARM``: body mass and fitted lengths, so that the controller's
   gravity compensation carries the arm; powered, it waits the controller's 2 s blend) and
   limits (``SET_LIMITS``), writes the program into the station's program
   buffer, powers on if needed, arms it (the controller checks the first sample against the
   arm's pose) and starts it; any refusal stops there, says why, and leaves the station in
   IDLE with nothing playing;
3. records every sample from the start to the end of the program (:mod:`server.trials.recording`);
4. follows the telemetry: progress (percent, time left, current block), and the end: the
   program played to its end (``completed``), the operator stopped it (``aborted``), or the
   safety layer tripped (``tripped``, with the fault names);
5. stops the program at once (``STOP``: the station holds the arm where it is) when the trial
   can no longer be kept: the recorder failed (a full recordings disk), or the caller's
   ``watch`` names a reason (the manager's: a disk of the trial's below
   :data:`server.trials.disk.LOW_WATER_BYTES` free). The trial ends ``failed`` with that reason. A
   program still playing when the following ends for any other cause (the telemetry was silent
   beyond the grace) is sent a STOP too: nothing the server no longer follows keeps playing.

Commands go through the caller's ``send`` (the server's station monitor owns the mailbox, so
that one process never has two writers on it) and the program and the telemetry through the
caller's link client.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.commands import CommandKind
from controller.control.safety import Fault, SafetyLimits, SafetyState
from controller.control.station import SET_ARM_BLENDING
from controller.control.tick import MODEL_BLEND_S
from controller.device import DT_S
from controller.protocols.protocol import CompiledProgram
from controller.rt.link import Ack, LinkClient
from controller.rt.runtime import DEFAULT_FOREARM_M, DEFAULT_UPPER_ARM_M
from server.db.models import TrialStatus
from server.trials.disk import disk_full_text, is_disk_full
from server.trials.recording import ChunkSink, RecordingStats, TrialRecorder

__all__ = [
    "FOLLOW_GRACE_S",
    "NO_ARM",
    "TrialResult",
    "TrialRunner",
    "TrialStartError",
    "arm_payload",
    "fault_names",
    "limits_payload",
]

log = logging.getLogger(__name__)

#: How long the controller's beat may stay stale (s) before a trial stops being followed.
FOLLOW_GRACE_S = 2.0
#: How often the follower looks at the controller, the recorder and the ``watch`` (s).
FOLLOW_PERIOD_S = 0.02
#: How long the follower waits for a stopped program to leave RUNNING before it decides (s).
STOP_WAIT_S = 1.0

Send = Callable[[CommandKind, list[float], float], Ack]


class TrialStartError(RuntimeError):
    """The trial could not start; the message says which step refused and why."""


#: SET_ARM's payload for a session without a fit: no arm, the exoskeleton's default lengths.
NO_ARM = (0.0, DEFAULT_UPPER_ARM_M, DEFAULT_FOREARM_M)


def arm_payload(
    body_mass_kg: float | None, fit_result: dict[str, Any] | None
) -> tuple[float, float, float]:
    """SET_ARM's payload for a session: the patient's body mass and the fitted lengths.

    Without a fit (or a body mass) the controller models no arm (:data:`NO_ARM`).
    """
    if not fit_result or body_mass_kg is None:
        return NO_ARM
    upper = float(fit_result["upper_arm_setting_m"])
    fore = float(fit_result["forearm_setting_m"])
    return (float(body_mass_kg), upper, fore)


def limits_payload(limits: SafetyLimits) -> list[float]:
    """The 13 values of a SET_LIMITS command (torque x4, power, ROM min x4, ROM max x4)."""
    return [*limits.torque_limit_nm, limits.power_limit_w, *limits.rom_min_rad, *limits.rom_max_rad]


def fault_names(bits: int) -> list[str]:
    """Names of the fault flags set in ``bits``."""
    return [f.name for f in Fault if f.value and int(bits) & f.value and f.name is not None]


@dataclass
class TrialResult:
    """How a trial ended."""

    status: TrialStatus  # completed | aborted | tripped | failed
    reason: str
    samples_played: int
    n_samples: int
    faults: list[str] = field(default_factory=list)
    recording: RecordingStats | None = None
    started_tick: int = 0
    ended_tick: int = 0


class TrialRunner:
    """Start, follow and finish one trial (see the module docstring)."""

    def __init__(
        self,
        client: LinkClient,
        send: Send,
        program: CompiledProgram,
        limits: SafetyLimits,
        recording_path: Path,
        trial_id: str,
        *,
        on_finish: Callable[[TrialResult], None] | None = None,
        command_timeout_s: float = 1.0,
        watch: Callable[[], str | None] | None = None,
        recording_sink: ChunkSink | None = None,
        arm: tuple[float, float, float] = NO_ARM,
    ) -> None:
        self.arm = arm  # SET_ARM's payload: body mass (kg; 0 = no arm), upper arm, forearm (m)
        self.client = client
        self.recording_sink = recording_sink  # the database copy (server.trials.chunks)
        self.send = send
        self.program = program
        self.limits = limits
        self.recording_path = Path(recording_path)
        self.trial_id = trial_id
        self.on_finish = on_finish
        self.timeout_s = command_timeout_s
        self.watch = watch
        names = client.channel_names
        self._i_state = names.index("safety_state")
        self._i_index = names.index("program_index")
        self._i_pid = names.index("program_id")
        self._i_faults = names.index("faults_latched")
        self.program_id = 0
        self.result: TrialResult | None = None
        self.recorder: TrialRecorder | None = None
        self._last = np.zeros(len(names))
        self._done = threading.Event()
        self._stop_requested = ""
        # Why the server stopped the program itself (first reason wins), and whether the
        # controller acknowledged that STOP.
        self._failure = ""
        self._halt_acked = False
        self._halt_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.started_tick = 0
        # The newest tick seen once START was acknowledged. The ack is written inside the tick
        # that handles START, before that tick's sample is published: a sample up to this tick
        # may still say ARMED, and must not be taken for the end of the program.
        self._start_seen_tick = 0

    # ------------------------------------------------------------------ start
    def _command(self, kind: CommandKind, payload: list[float] | None = None) -> Ack:
        ack = self.send(kind, payload or [], self.timeout_s)
        if not ack.accepted:
            raise TrialStartError(f"{kind.name} refused by the controller: {ack.reason}")
        return ack

    def _state(self) -> SafetyState:
        got = self.client.newest(self._last)
        if got is None:
            raise TrialStartError("the controller has published no sample yet")
        return SafetyState(int(self._last[self._i_state]))

    def start(self) -> None:
        """Start the trial (raises :class:`TrialStartError`; nothing is left playing then)."""
        if not self.client.controller_alive():
            raise TrialStartError("the controller is not running (no heartbeat)")
        state = self._state()
        if state in (SafetyState.FAULT, SafetyState.ESTOP):
            names = ", ".join(fault_names(int(self._last[self._i_faults]))) or state.name
            raise TrialStartError(f"the station is in {state.name} ({names}); reset it first")
        if state in (SafetyState.ARMED, SafetyState.RUNNING):
            raise TrialStartError(f"the station is {state.name}: another trial is under way")
        try:
            ack = self._command(CommandKind.SET_ARM, list(self.arm))
            if SET_ARM_BLENDING in ack.reason:  # powered: wait until the model is in full use
                time.sleep(MODEL_BLEND_S + 0.05)
            self._command(CommandKind.SET_LIMITS, limits_payload(self.limits))
            p = self.program
            self.program_id = self.client.write_program(
                p.ref_angle_rad, p.ref_velocity_rad_s, p.ref_torque_nm
            )
            if state == SafetyState.OFF:
                self._command(CommandKind.POWER_ON)
            self._command(CommandKind.ARM, [float(self.program_id), float(int(p.mode))])
            got = self.client.newest(self._last)
            self.started_tick = got[0] if got else 0
            self.recorder = TrialRecorder(
                self.client,
                self.recording_path,
                self.trial_id,
                start_after_tick=self.started_tick,
                stop_when=self._program_over,
                on_error=self._recording_failed,
                sink=self.recording_sink,
            )
            self._command(CommandKind.START)
            self._start_seen_tick = self.client.controller_tick
        except TrialStartError:
            self._back_to_idle()
            raise
        except Exception as exc:
            self._back_to_idle()
            raise TrialStartError(f"the trial could not start: {exc}") from exc
        self.recorder.start()
        self._thread = threading.Thread(
            target=self._follow, name=f"trial-{self.trial_id}", daemon=True
        )
        self._thread.start()

    def _back_to_idle(self) -> None:
        with contextlib.suppress(Exception):  # the controller may be gone; nothing to undo
            self.send(CommandKind.STOP, [], self.timeout_s)
        if self.recording_sink is not None:
            self.recording_sink.discard()
        if self.recorder is not None:
            self.recorder.stop()
            self.recording_path.unlink(missing_ok=True)
            self.recorder = None

    # ------------------------------------------------------------------ following
    def _program_over(self, ticks: np.ndarray, samples: np.ndarray) -> bool:
        """The recorder's end condition: the program is no longer running."""
        state = samples[-1, self._i_state]
        return bool(int(state) != SafetyState.RUNNING and ticks[-1] > self._start_seen_tick + 1)

    def _recording_failed(self, exc: BaseException) -> None:
        """The recorder's error callback (its thread): stop the program now, say why."""
        what = f"{type(exc).__name__}: {exc}"
        if is_disk_full(exc):
            where = disk_full_text("recordings", self.recording_path.parent)
            self.halt(f"{where}: the recording could not be written ({what})")
        else:
            self.halt(f"the recording could not be written ({what})")

    def halt(self, reason: str) -> bool:
        """Stop the program because the trial cannot be kept (the trial ends ``failed`` with
        ``reason``); True if the controller acknowledged the STOP. Any thread; the first
        reason is kept, later calls only repeat an unacknowledged STOP."""
        with self._halt_lock:
            if not self._failure:
                self._failure = reason
            if self._halt_acked:
                return True
            try:
                self._halt_acked = bool(self.send(CommandKind.STOP, [], self.timeout_s).accepted)
            except Exception as exc:  # the controller may be gone: the follower says so
                self._halt_acked = False
                log.warning(
                    "trial %s: the STOP after '%s' was not delivered: %s",
                    self.trial_id,
                    reason,
                    exc,
                )
            return self._halt_acked

    def _wait_not_running(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        row = np.zeros_like(self._last)
        while time.monotonic() < end:
            if self.client.newest(row) is None or int(row[self._i_state]) != SafetyState.RUNNING:
                return
            time.sleep(0.005)

    def _follow(self) -> None:
        assert self.recorder is not None
        rec = self.recorder
        silent_since: float | None = None
        gave_up = False
        while not rec.wait(FOLLOW_PERIOD_S):
            if self.watch is not None and not self._failure:
                why = self.watch()
                if why:
                    self.halt(why)  # the recorder records to the end of the program
            # A silence shorter than the grace is a stall (of this VM, of the controller's
            # process, of this one), not the end: the program plays on and the recorder
            # catches up from the ring. Giving up at the first stale beat once recorded a
            # playing trial as "aborted".
            if self.client.controller_alive(timeout_s=0.5):
                silent_since = None
                continue
            now = time.monotonic()
            if silent_since is None:
                silent_since = now
            elif now - silent_since > FOLLOW_GRACE_S:
                rec.stop()
                gave_up = True
                break
        stats = rec.stop()
        # Nobody records the program any more: it must not play on. A STOP for a failure the
        # follower or the recorder saw (again, if the first was not acknowledged), or for a
        # program the recording (or the telemetry) left behind still playing.
        played_on = self._still_running()
        if self._failure or played_on:
            self.halt(self._failure)
            self._wait_not_running(STOP_WAIT_S)
        got = self.client.newest(self._last)
        last = self._last
        state = SafetyState(int(last[self._i_state])) if got else SafetyState.OFF
        faults = fault_names(int(last[self._i_faults])) if got else []
        played = self._played(stats)
        n = self.program.n_samples
        after = (
            f"the program was stopped after {played} of {n} samples"
            if state is not SafetyState.RUNNING
            else "the stop was not acknowledged: the program may still be playing (use the e-stop)"
        )
        if not self.client.controller_alive(timeout_s=0.5):
            status, reason = TrialStatus.FAILED, "the controller stopped during the trial"
        elif state in (SafetyState.FAULT, SafetyState.ESTOP):
            status = TrialStatus.TRIPPED
            reason = f"the safety layer tripped ({', '.join(faults) or state.name})"
        elif self._failure:
            status, reason = TrialStatus.FAILED, f"{self._failure}; {after}"
        elif played_on and gave_up:
            status = TrialStatus.FAILED
            reason = (
                f"the controller's telemetry was silent for more than {FOLLOW_GRACE_S:g} s "
                f"during the trial; {after}"
            )
        elif played_on:
            status = TrialStatus.FAILED
            reason = (
                "the recording ended while the program was still playing "
                f"({stats.error or 'no recorder error'}); {after}"
            )
        elif played >= n:
            status, reason = TrialStatus.COMPLETED, "the program played to its end"
        else:
            status = TrialStatus.ABORTED
            reason = self._stop_requested or "the program was stopped before its end"
        self.result = TrialResult(
            status, reason, played, n, faults, stats, self.started_tick, got[0] if got else 0
        )
        self._done.set()
        if self.on_finish is not None:
            self.on_finish(self.result)

    def _still_running(self) -> bool:
        row = np.zeros_like(self._last)
        got = self.client.newest(row)
        return got is not None and int(row[self._i_state]) == SafetyState.RUNNING

    def _played(self, stats: RecordingStats) -> int:
        idx = int(self._last[self._i_index])
        pid = int(self._last[self._i_pid])
        if pid == self.program_id or pid == 0:
            return min(idx, self.program.n_samples)
        return 0

    # ------------------------------------------------------------------ operator
    def progress(self) -> dict[str, Any]:
        """Percent done, time left, the current block, and the state."""
        n = self.program.n_samples
        if self.result is not None:  # over: the link may be detached; the last sample stands
            last = self._last  # the follower wrote it before the result, and no more after
            got: tuple[int, np.ndarray] | None = (self.result.ended_tick, last)
            idx = self.result.samples_played
        else:
            # A buffer of this call's own: requests may ask at any time, and the follower
            # decides the outcome from what it read into self._last.
            last = np.zeros_like(self._last)
            got = self.client.newest(last)
            idx = int(last[self._i_index]) if got else 0
        ev = self.program.event_at(max(idx - 1, 0))
        return {
            "percent": 100.0 * min(idx, n) / n,
            "samples_played": idx,
            "n_samples": n,
            "time_left_s": max(n - idx, 0) * DT_S,
            "current_block": ev.label if ev else None,
            "state": SafetyState(int(last[self._i_state])).name if got else "UNKNOWN",
            "status": self.result.status if self.result else TrialStatus.RUNNING,
        }

    def station_state(self) -> SafetyState | None:
        """The station's safety state in its newest sample, read now into a buffer of this
        call's own (None before the first sample or once the link is gone)."""
        buf = np.zeros_like(self._last)
        try:
            got = self.client.newest(buf)
        except Exception:  # the link may be detached after the trial
            return None
        return SafetyState(int(buf[self._i_state])) if got else None

    def stop(self, reason: str = "stopped by the operator") -> Ack:
        """Stop the program (the station holds where the arm is; no fault is latched)."""
        self._stop_requested = reason
        return self.send(CommandKind.STOP, [], self.timeout_s)

    def wait(self, timeout_s: float | None = None) -> TrialResult | None:
        """Wait for the end of the trial; return its result (None on time-out)."""
        self._done.wait(timeout_s)
        return self.result
