"""Start, watch and stop the controller process that ``limpact serve`` runs as a child.

The child is started with the configured command (default
``[python, -m, controller.cli, controller, --station, NAME, --backend, B]``; tests inject a
fake) in a session of its own, so a Ctrl-C in the terminal reaches only the server, which then
stops the child: SIGTERM, wait up to ``stop_timeout_s``, then SIGKILL. Its output goes to
``<data dir>/controller.log``.

A watcher thread notices when the child exits unexpectedly. It logs an error, reports the death
through :meth:`ControllerSupervisor.status` (exit code, time, the safety state it was last seen
in) and calls ``on_event("controller.died", ...)`` (the app writes it to the audit trail).

A controller that outlived a killed server (it runs in a session of its own, so a kill -9 of
the server leaves it playing until its heartbeat watchdog trips) is *adopted* by the next
server: the supervisor finds the live holder of the station's segment and watches and stops
that process instead of starting a second controller that could not take the station. It
adopts only while this process holds the station's server lock
(:func:`server.station.monitor.take_station_lock`, taken when the services are built, which proves
the
previous server gone: its lock, its pid, its heartbeat); otherwise the controller belongs to
a live server and is left alone.

Restart policy:

* a controller that died while **ARMED or RUNNING** (or powered: IDLE, or with a fault latched)
  is never restarted automatically: a patient may be strapped in; somebody has to look, then
  ask for a clean restart (:meth:`restart`, ``POST /api/v1/status/controller/restart``);
* one that died while OFF, or before it published anything, is restarted automatically, at most
  ``max_auto_restarts`` times within ``auto_restart_window_s`` (a command that cannot start at
  all is then reported, not retried forever).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import signal
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from controller.rt.link import pid_alive, station_holder_pid
from server.station.monitor import StationMonitor, station_lock_holder

__all__ = ["AUTO_RESTART_STATES", "ControllerSupervisor", "RestartRefusedError", "SupervisorStatus"]

logger = logging.getLogger(__name__)

#: Safety states (or "never seen") after which a dead controller may be restarted by itself.
AUTO_RESTART_STATES = (None, "OFF")


class RestartRefusedError(RuntimeError):
    """A restart was asked for while the controller is armed or running."""


@dataclass(frozen=True)
class SupervisorStatus:
    """What the supervisor knows about its child."""

    command: tuple[str, ...]
    running: bool
    pid: int | None
    started_at: dt.datetime | None
    exit_code: int | None
    died_at: dt.datetime | None
    died_in_state: str | None
    restarts: int
    auto_restart_blocked: str | None


class _Adopted:
    """A controller process that is not our child (see the module doc), behind the part of the
    ``Popen`` interface the supervisor uses. Its exit code cannot be known: -1."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None and not pid_alive(self.pid):
            self.returncode = -1
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.02)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        os.kill(self.pid, sig)


class ControllerSupervisor:
    """The controller child process and its restart policy (see the module doc)."""

    def __init__(
        self,
        command: Sequence[str],
        *,
        monitor: StationMonitor | None = None,
        log_path: Path | None = None,
        on_event: Callable[[str, dict[str, Any]], None] | None = None,
        stop_timeout_s: float = 5.0,
        max_auto_restarts: int = 3,
        auto_restart_window_s: float = 60.0,
        poll_period_s: float = 0.1,
        station: str | None = None,
    ) -> None:
        if not command:
            raise ValueError("command [] is empty; allowed: a program and its arguments")
        self.command = tuple(command)
        self._monitor = monitor
        self._log_path = log_path
        self._on_event = on_event
        self._stop_timeout_s = stop_timeout_s
        self._max_auto = max_auto_restarts
        self._window_s = auto_restart_window_s
        self._poll_s = poll_period_s
        self._lock = threading.RLock()
        self._station = station
        self._proc: subprocess.Popen[bytes] | _Adopted | None = None
        self._log: IO[bytes] | None = None
        self._stopping = False
        self._started_at: dt.datetime | None = None
        self._exit_code: int | None = None
        self._died_at: dt.datetime | None = None
        self._died_in_state: str | None = None
        self._restarts = 0
        self._auto_times: deque[float] = deque()
        self._blocked: str | None = None
        self._last_state: str | None = None
        self._watcher: threading.Thread | None = None
        self._closed = threading.Event()

    # ---- control ------------------------------------------------------------------------

    def start(self) -> None:
        """Start the child and the watcher thread."""
        with self._lock:
            self._closed.clear()
            self._spawn()
            if self._watcher is None:
                self._watcher = threading.Thread(
                    target=self._watch, name="controller-supervisor", daemon=True
                )
                self._watcher.start()

    def _spawn(self) -> None:
        holder = station_holder_pid(self._station) if self._station else None
        if holder is not None and holder != os.getpid():
            server = station_lock_holder(self._station) if self._station else None
            if server != os.getpid():
                self._proc = None
                self._blocked = (
                    f"the controller (pid {holder}) of station {self._station!r} is not adopted: "
                    f"this server does not hold the station (its server: pid {server}); "
                    "allowed: one server per station"
                )
                logger.error("%s", self._blocked)
                return
            self._proc = _Adopted(holder)
            self._stopping = False
            self._started_at = dt.datetime.now(dt.UTC)
            self._last_state = None
            logger.warning(
                "a controller (pid %d) already runs station %r, left by a server that stopped; "
                "adopting it instead of starting another",
                holder,
                self._station,
            )
            self._emit("controller.adopted", {"pid": holder})
            return
        if self._log_path is not None and self._log is None:
            self._log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self._log_path, "ab")  # noqa: SIM115 - kept open for the child
        out = self._log if self._log is not None else subprocess.DEVNULL
        self._proc = subprocess.Popen(
            list(self.command),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=out,
            start_new_session=True,
        )
        self._stopping = False
        self._started_at = dt.datetime.now(dt.UTC)
        self._last_state = None
        logger.info("controller started: pid %d, %s", self._proc.pid, " ".join(self.command))

    def _terminate(self) -> int | None:
        proc = self._proc
        if proc is None:
            return None
        self._stopping = True
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=self._stop_timeout_s)
            except subprocess.TimeoutExpired:
                logger.warning(
                    "controller pid %d ignored SIGTERM for %g s; SIGKILL",
                    proc.pid,
                    self._stop_timeout_s,
                )
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
        return proc.returncode

    def stop(self) -> int | None:
        """Stop the child (SIGTERM, wait, SIGKILL) and the watcher; returns its exit code."""
        with self._lock:
            self._closed.set()
            code = self._terminate()
        if self._watcher is not None:
            self._watcher.join(timeout=2.0)
            self._watcher = None
        if self._log is not None:
            self._log.close()
            self._log = None
        return code

    def restart(self) -> None:
        """A clean restart on request; refused while the controller is armed or running."""
        snap = self._monitor.snapshot() if self._monitor is not None else None
        if snap is not None and snap.alive and snap.armed_or_running:
            raise RestartRefusedError(
                f"the controller is {snap.safety_state}; stop the trial before restarting it"
            )
        with self._lock:
            self._terminate()
            self._restarts += 1
            self._blocked = None
            self._exit_code = None
            self._died_at = None
            self._died_in_state = None
            self._spawn()
        self._emit(
            "controller.restart",
            {"pid": self._proc.pid if self._proc else None, "automatic": False},
        )

    def status(self) -> SupervisorStatus:
        """A copy of what the supervisor knows now."""
        with self._lock:
            proc = self._proc
            running = proc is not None and proc.poll() is None
            return SupervisorStatus(
                command=self.command,
                running=running,
                pid=proc.pid if proc is not None and running else None,
                started_at=self._started_at,
                exit_code=self._exit_code,
                died_at=self._died_at,
                died_in_state=self._died_in_state,
                restarts=self._restarts,
                auto_restart_blocked=self._blocked,
            )

    # ---- the watcher --------------------------------------------------------------------

    def _emit(self, action: str, detail: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(action, detail)
        except Exception:
            logger.exception("could not record %s", action)

    def _watch(self) -> None:
        while not self._closed.wait(self._poll_s):
            if self._monitor is not None:
                snap = self._monitor.snapshot()
                if snap.attached and snap.alive and snap.safety_state is not None:
                    self._last_state = snap.safety_state
            with self._lock:
                proc = self._proc
                if proc is None or self._stopping or self._closed.is_set():
                    continue
                code = proc.poll()
                if code is None:
                    continue
                self._exit_code = code
                self._died_at = dt.datetime.now(dt.UTC)
                self._died_in_state = self._last_state
                state = self._last_state
                now = time.monotonic()
                while self._auto_times and now - self._auto_times[0] > self._window_s:
                    self._auto_times.popleft()
                if state not in AUTO_RESTART_STATES:
                    self._blocked = (
                        f"died while {state}: not restarted automatically; check the patient and "
                        "the device, then restart on request"
                    )
                elif len(self._auto_times) >= self._max_auto:
                    self._blocked = (
                        f"died {len(self._auto_times) + 1} times within {self._window_s:g} s; not "
                        "restarted again automatically (see controller.log)"
                    )
                else:
                    self._blocked = None
                self._stopping = True  # until a restart, this child is done
            detail = {"exit_code": code, "state": state, "auto_restart_blocked": self._blocked}
            logger.error(
                "controller pid %d exited with code %s while %s%s",
                proc.pid,
                code,
                state or "not yet reporting",
                f"; {self._blocked}" if self._blocked else "; restarting it",
            )
            self._emit("controller.died", detail)
            if self._blocked is None:
                time.sleep(min(1.0, self._poll_s * 5))
                with self._lock:
                    if self._closed.is_set():
                        return
                    self._auto_times.append(time.monotonic())
                    self._restarts += 1
                    self._spawn()
                self._emit(
                    "controller.restart",
                    {"pid": self._proc.pid if self._proc else None, "automatic": True},
                )
