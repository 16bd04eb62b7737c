"""A stand-in for the 1 kHz controller process, for the server's tests and benchmark.

It creates the station's shared-memory segment with ``ControllerLink.create``, publishes one
sample per tick (joint angles, safety state, mode, fault bits, lateness, missed flag) and
acknowledges commands with a tiny state machine: ESTOP -> ESTOP (fault bit ESTOP), RESET_FAULT
from FAULT/ESTOP -> OFF, POWER_ON -> IDLE, ARM -> ARMED, START -> RUNNING, STOP -> IDLE.

In-process: ``FakeController(station).start()`` (a thread); as a process:
``python -m tests.server.fake_controller --station NAME [--state ARMED] [--exit-after S]
[--ignore-sigterm]`` (also takes and ignores ``--backend``, like the real command line).
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
import time

import numpy as np

from controller.commands import CommandKind
from controller.control.safety import Fault, SafetyState
from controller.rt.link import ControllerLink

__all__ = ["CHANNELS", "FakeController", "main"]

CHANNELS = ("q1", "q2", "q3", "q4", "safety_state", "mode", "faults", "tick_late_s", "tick_missed")
_I_STATE, _I_MODE, _I_FAULTS, _I_LATE, _I_MISSED = 4, 5, 6, 7, 8


class FakeController:
    """Publishes samples and answers commands on ``station`` until :meth:`stop`."""

    def __init__(
        self, station: str, *, state: SafetyState = SafetyState.OFF, period_s: float = 1e-3
    ) -> None:
        self.station = station
        self.state = state
        self.faults = 0
        self.mode = 0
        self.period_s = period_s
        self.received: list[CommandKind] = []
        self.answer_commands = True
        self.link = ControllerLink.create(station, CHANNELS)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.tick = 0

    def _handle(self, kind: CommandKind) -> tuple[bool, str]:
        if kind == CommandKind.ESTOP:
            self.state, self.faults = SafetyState.ESTOP, self.faults | int(Fault.ESTOP)
            return True, "e-stop latched"
        if kind == CommandKind.RESET_FAULT:
            if self.state not in (SafetyState.FAULT, SafetyState.ESTOP):
                return False, "no fault is latched"
            self.state, self.faults = SafetyState.OFF, 0
            return True, "reset to OFF"
        moves = {
            CommandKind.POWER_ON: (SafetyState.OFF, SafetyState.IDLE),
            CommandKind.ARM: (SafetyState.IDLE, SafetyState.ARMED),
            CommandKind.START: (SafetyState.ARMED, SafetyState.RUNNING),
            CommandKind.STOP: (SafetyState.RUNNING, SafetyState.IDLE),
        }
        if kind in moves and self.state == moves[kind][0]:
            self.state = moves[kind][1]
            return True, ""
        return False, f"{kind.name} not allowed in {self.state.name}"

    def step(self, late_s: float = 0.0) -> None:
        """One tick: answer a command, publish a sample, beat."""
        if self.answer_commands:
            cmd = self.link.poll_command()
            if cmd is not None:
                self.received.append(cmd.kind)
                ok, reason = self._handle(cmd.kind)
                self.link.ack(cmd.seq, ok, reason)
        sample = np.zeros(len(CHANNELS))
        sample[:4] = 0.1 * math.sin(self.tick * 1e-3)
        sample[_I_STATE], sample[_I_MODE], sample[_I_FAULTS] = (
            int(self.state),
            self.mode,
            self.faults,
        )
        sample[_I_LATE] = late_s
        sample[_I_MISSED] = 1.0 if late_s > 1e-3 else 0.0
        self.link.publish(self.tick, sample)
        self.link.beat(self.tick)
        self.tick += 1

    def run(self, duration_s: float | None = None) -> None:
        """Tick at ``period_s`` against absolute deadlines until stopped (or ``duration_s``)."""
        t0 = time.monotonic()
        deadline = t0
        while not self._stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                return
            self.step(max(0.0, now - deadline))
            deadline += self.period_s
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif -delay > 0.5:
                deadline = time.monotonic()  # far behind (suspended): do not burst

    def start(self) -> FakeController:
        """Run in a daemon thread."""
        self._thread = threading.Thread(
            target=self.run, name=f"fake-controller-{self.station}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop ticking and remove the segment."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.link.close()


def main(argv: list[str] | None = None) -> int:
    """Run as a process (see the module doc)."""
    p = argparse.ArgumentParser(prog="fake_controller")
    p.add_argument("--station", required=True)
    p.add_argument("--backend", default="sim")
    p.add_argument("--state", default="OFF", choices=[s.name for s in SafetyState])
    p.add_argument("--exit-after", type=float, default=None)
    p.add_argument("--ignore-sigterm", action="store_true")
    args = p.parse_args(argv)
    fake = FakeController(args.station, state=SafetyState[args.state])
    if args.ignore_sigterm:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    else:
        signal.signal(signal.SIGTERM, lambda *_: fake._stop.set())
    try:
        fake.run(args.exit_after)
    finally:
        fake.link.close()
    return 3 if args.exit_after is not None else 0


if __name__ == "__main__":
    raise SystemExit(main())
