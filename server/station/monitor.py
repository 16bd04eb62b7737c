"""The server's view of one controller station through the shared-memory link.

:class:`StationMonitor` runs one thread that

* attaches to the station's segment (:meth:`controller.rt.link.LinkClient.attach`) and attaches
  again when the controller restarts (``replaced()``);
* beats the server heartbeat every 20 ms (the controller trips ``HEARTBEAT_LOST`` in ARMED and
  RUNNING after 0.1 s of silence), except while an e-stop is latched (below);
* drains the telemetry ring at 10 Hz and keeps the figures ``GET /api/v1/status`` shows: the
  safety state, mode and faults of the newest sample, and the tick timing over the last 10 s and
  since start (samples, missed deadlines and their rate, lateness percentiles, lost samples).

API requests never touch the link for reading: they get the newest :class:`StationSnapshot`,
replaced whole by the thread (no lock on the read path). Commands go through
:meth:`StationMonitor.send` on the request's thread; it waits for the acknowledgement without
holding the mailbox, so that an e-stop never waits behind another command.

The e-stop (:meth:`StationMonitor.estop`) does everything it can, whatever state the
controller is in, stalled or absent included:

1. it latches the server's e-stop: from this moment the heartbeat is withheld, so that an
   ARMED or RUNNING controller trips ``HEARTBEAT_LOST`` the moment it runs again (its watchdog
   compares the age of the last beat with its timeout at every tick, a resumed tick included);
2. it writes ESTOP into the mailbox of the station's segment if there is one, and waits up to
   0.25 s for the acknowledgement. A controller that is stopped (SIGSTOP, a stalled machine)
   reads it at its first tick when it runs again, before its safety check;
3. until the controller has acknowledged it, the monitor thread keeps the ESTOP in the mailbox
   (it writes it again if the mailbox was overwritten by another process, or into the segment
   of a controller that appears or restarts) and refuses every other command, which would
   overwrite it. Once acknowledged, only the commands that make things safer (``STOP``,
   ``ABORT``, ``POWER_OFF``) pass until the reset.

The latch lasts until an operator resets (:meth:`StationMonitor.release_estop`, called by
``POST /status/reset-fault`` before it sends ``RESET_FAULT``): the heartbeat then resumes, and
the reset is sent once the controller has seen fresh beats (two of its ticks). The reset is
refused while the controller is not connected or has not acknowledged the ESTOP yet: the
latch stays.

Channel names come from the segment header. The monitor looks for these (first match wins;
missing ones are reported as unknown, never guessed):

================  ======================================================  =================
figure            channel names                                           meaning
================  ======================================================  =================
safety state      ``safety_state``                                        ``SafetyState``
mode              ``mode``, ``control_mode``                              index in MODES
faults            ``faults_latched``, ``faults``, ``fault_flags``         ``Fault`` bits
lateness          ``lateness_us`` (us), ``tick_late_s``, ``late_s`` (s)   vs the deadline
compute time      ``compute_us`` (us)                                     of the last tick
missed (flag)     ``tick_missed``, ``deadline_missed``, ``tick_late``     1 = missed
missed (count)    ``missed_deadlines``, ``deadline_misses``, ``overruns`` since start
================  ======================================================  =================

A tick counts as a missed deadline when its flag is 1, or, with lateness only, when it was more
than one period (1 ms) late. With a cumulative count channel, "since start" is since the
controller started; otherwise it is since this server attached (``since`` says which).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import logging
import math
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from controller.commands import CommandKind
from controller.control.safety import Fault, SafetyState
from controller.device import DT_S
from controller.rt.link import Ack, LinkClient, LinkError, pid_alive, segment_path

__all__ = [
    "CHANNEL_ALIASES",
    "MODES",
    "SAFER_COMMANDS",
    "EstopLatchedError",
    "EstopResult",
    "StationLockError",
    "StationMonitor",
    "StationSnapshot",
    "TimingWindow",
    "fault_names",
    "release_station_lock",
    "station_lock_holder",
    "station_lock_path",
    "take_station_lock",
    "timing_of",
]

logger = logging.getLogger(__name__)

#: Mode index -> name, in the order of DESIGN.md's list of modes.
MODES = ("off", "zero_impedance", "hold", "position", "torque")
CHANNEL_ALIASES: dict[str, tuple[str, ...]] = {
    "safety_state": ("safety_state",),
    "mode": ("mode", "control_mode"),
    "faults": ("faults_latched", "faults", "fault_flags", "latched_faults"),
    "late_s": ("tick_late_s", "late_s", "lateness_s"),
    "late_us": ("lateness_us", "tick_late_us", "late_us"),
    "compute_us": ("compute_us",),
    "missed_flag": ("tick_missed", "deadline_missed", "tick_late"),
    "missed_total": ("missed_deadlines", "deadline_misses", "overruns"),
}
#: Commands that still pass while the e-stop is latched (and acknowledged): they make things safer.
SAFER_COMMANDS = frozenset({CommandKind.STOP, CommandKind.ABORT, CommandKind.POWER_OFF})
#: How long writing the ESTOP waits for a client of another process that holds the mailbox, s
#: (the monitor thread tries again every beat period).
_ESTOP_WRITE_WAIT_S = 0.02
_WINDOW_S = 10.0


def fault_names(bits: int) -> list[str]:
    """The names of the :class:`controller.control.safety.Fault` flags set in ``bits``."""
    return [f.name for f in Fault if f.value and bits & f.value and f.name is not None]


# ---- one server per station --------------------------------------------------------------


class StationLockError(ValueError):
    """Another server serves the station, or its previous server is not provably gone."""


def station_lock_path(station: str) -> Path:
    """``/dev/shm/limpact-<station>.server``: held (``flock``) by the station's server."""
    seg = segment_path(station)
    return seg.with_name(seg.name + ".server")


def _process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (Linux), to tell a pid
    from a later process that got the same number."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace")
        return int(stat[stat.rfind(")") + 2 :].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _holder_record(fd: int) -> dict[str, object]:
    try:
        got = json.loads(os.pread(fd, 4096, 0).decode("utf-8", errors="replace") or "{}")
    except ValueError:
        return {}
    return got if isinstance(got, dict) else {}


def _describe(rec: dict[str, object]) -> str:
    return (
        f"pid {rec.get('pid', '?')} on {rec.get('host', '?')}, data directory "
        f"{rec.get('data_dir', '?')}, since {rec.get('started_utc', '?')}"
    )


def _same_process_runs(rec: dict[str, object]) -> bool:
    pid = rec.get("pid")
    if not isinstance(pid, int) or not pid_alive(pid):
        return False
    start = rec.get("process_start")
    return start is None or _process_start(pid) in (None, start)


def _beaten_by_someone(station: str, watch_s: float) -> int | None:
    """The pid of the station's live controller if some client still beats its server
    heartbeat (the beat counter moves within ``watch_s``), else None."""
    try:
        client = LinkClient.attach(station)
    except (FileNotFoundError, LinkError, OSError):
        return None
    try:
        if not client.controller_alive(0.5):
            return None
        beats = client.server_beats
        end = time.monotonic() + watch_s
        while time.monotonic() < end:
            if client.server_beats != beats:
                return client.info.controller_pid
            time.sleep(0.01)
        return None
    finally:
        client.detach()


def station_lock_holder(station: str) -> int | None:
    """The pid of the server that holds ``station`` (this process included), or None."""
    try:
        fd = os.open(station_lock_path(station), os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _holder_record(fd).get("pid")
            return pid if isinstance(pid, int) else -1
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def release_station_lock(station: str, fd: int) -> None:
    """Give up the station (the descriptor of :func:`take_station_lock`): the file is removed
    while still locked, so that no server is left holding a file that no longer has the name."""
    with contextlib.suppress(OSError):
        if os.stat(station_lock_path(station)).st_ino == os.fstat(fd).st_ino:
            os.unlink(station_lock_path(station))
    with contextlib.suppress(OSError):
        os.close(fd)


def take_station_lock(
    station: str, data_dir: Path, *, exit_wait_s: float = 2.0, beat_watch_s: float = 0.3
) -> int:
    """Make this process the one server of ``station``; return the descriptor that holds it.

    The lock is an exclusive ``flock`` on :func:`station_lock_path`, held until
    :func:`release_station_lock` (which removes the file while it still holds it) or the
    process's death (the kernel drops it, a kill -9 included, and the file stays with the
    holder's record: pid and its start time, host, data directory, since when). A controller
    left on the station may then be adopted only because its previous server is provably gone:

    1. its lock is free (else: refused, naming the holder);
    2. its pid no longer runs (the same pid with the same start time; a server that released
       the lock while exiting gets ``exit_wait_s``);
    3. nothing still beats the server heartbeat of the station's live controller (watched for
       ``beat_watch_s``; a server of an older version, or a tool, that holds no lock).

    Raises
    ------
    StationLockError
        One of these does not hold; the message says who holds the station.
    """
    path = station_lock_path(station)
    for _ in range(5):
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _describe(_holder_record(fd))
            os.close(fd)
            raise StationLockError(
                f"station {station!r} is served by another server ({holder}); allowed: one "
                "server per station: stop that server first, or use another --station"
            ) from None
        with contextlib.suppress(FileNotFoundError):
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        os.close(fd)  # removed by the server that released it meanwhile: open it again
    else:
        raise StationLockError(f"{path} kept changing while this server tried to lock it")
    try:
        previous = _holder_record(fd)
        end = time.monotonic() + exit_wait_s
        while _same_process_runs(previous):
            if time.monotonic() >= end:
                raise StationLockError(
                    f"station {station!r}: its previous server ({_describe(previous)}) still "
                    "runs although it released the station; allowed: one server per station: "
                    "stop that process first"
                )
            time.sleep(0.05)
        beaten = _beaten_by_someone(station, beat_watch_s)
        if beaten is not None:
            raise StationLockError(
                f"station {station!r}: something still beats the server heartbeat of its "
                f"controller (pid {beaten}) although no server holds the station (last holder: "
                f"{_describe(previous) if previous else 'none'}); allowed: one server per "
                "station: stop that process first"
            )
        record = {
            "pid": os.getpid(),
            "process_start": _process_start(os.getpid()),
            "host": socket.gethostname(),
            "data_dir": str(Path(data_dir).resolve()),
            "started_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
    except BaseException:
        os.close(fd)
        raise
    if previous:
        logger.info(
            "station %r: its previous server (%s) is gone: lock free, process gone, no heartbeat",
            station,
            _describe(previous),
        )
    return fd


@dataclass(frozen=True)
class TimingWindow:
    """Tick timing over a span of samples (lateness in microseconds)."""

    samples: int
    missed: int | None
    missed_rate: float | None
    late_p50_us: float | None
    late_p99_us: float | None
    late_max_us: float | None
    lost_samples: int
    since: str
    compute_p50_us: float | None = None
    compute_p99_us: float | None = None
    compute_max_us: float | None = None


@dataclass(frozen=True)
class StationSnapshot:
    """What the monitor knows about the station right now."""

    station: str
    attached: bool
    alive: bool
    controller_pid: int | None = None
    channels: tuple[str, ...] = ()
    tick: int | None = None
    heartbeat_age_s: float | None = None
    safety_state: str | None = None
    mode: str | None = None
    faults: tuple[str, ...] = ()
    fault_bits: int = 0
    last_10s: TimingWindow | None = None
    since_start: TimingWindow | None = None
    heartbeat_withheld: bool = False
    estop_latched_at: dt.datetime | None = None
    estop_acknowledged: bool = False
    error: str | None = None

    @property
    def latched_fault(self) -> bool:
        """True when the controller is in FAULT or ESTOP or reports fault bits."""
        return self.safety_state in ("FAULT", "ESTOP") or bool(self.fault_bits)

    @property
    def armed_or_running(self) -> bool:
        """True in ARMED or RUNNING."""
        return self.safety_state in ("ARMED", "RUNNING")


@dataclass(frozen=True)
class EstopResult:
    """What an e-stop press did (see the module doc)."""

    #: ESTOP is in the mailbox of the station's segment (False: there is no segment).
    written: bool
    #: The controller acknowledged it within the wait (it is in ESTOP).
    acknowledged: bool
    accepted: bool
    reason: str
    #: Always True: the heartbeat is withheld until the reset.
    heartbeat_withheld: bool
    controller_pid: int | None = None
    #: Whether the controller's beat was fresh when the e-stop was pressed.
    controller_alive: bool = False


class EstopLatchedError(LinkError):
    """The server's e-stop is latched: the command is refused, or the latch must stay."""


@dataclass
class _EstopLatch:
    """The server's e-stop from the press to the reset (guarded by the monitor's lock)."""

    pressed_utc: dt.datetime
    client: LinkClient | None = None  # the segment ESTOP was written into
    seq: int = 0
    ack: Ack | None = None
    write_error: str | None = None

    def acknowledged_by(self, client: LinkClient | None) -> bool:
        return client is not None and self.client is client and self.ack is not None


class _Columns:
    """Indices of the known channels in a sample (None when the controller has no such one)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        index = {n: i for i, n in enumerate(names)}

        def find(key: str) -> int | None:
            for alias in CHANNEL_ALIASES[key]:
                if alias in index:
                    return index[alias]
            return None

        self.state = find("safety_state")
        self.mode = find("mode")
        self.faults = find("faults")
        self.late_s = find("late_s")
        self.late_us = find("late_us")
        self.missed_flag = find("missed_flag")
        self.missed_total = find("missed_total")
        self.compute_us = find("compute_us")

    def timing_indices(self) -> tuple[int | None, ...]:
        return (self.late_s, self.late_us, self.missed_flag, self.compute_us)

    def lateness_us(self, vals: npt.NDArray[np.float64]) -> npt.NDArray[np.float64] | None:
        if self.late_s is not None:
            return vals[:, self.late_s] * 1e6
        if self.late_us is not None:
            return vals[:, self.late_us].astype(float)
        return None

    def missed(self, vals: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_] | None:
        if self.missed_flag is not None:
            return vals[:, self.missed_flag] >= 0.5
        late = self.lateness_us(vals)
        if late is not None:
            return late > DT_S * 1e6
        return None


def timing_of(
    channel_names: tuple[str, ...], vals: npt.NDArray[np.float64], lost: int, since: str
) -> TimingWindow:
    """Timing figures of a block of samples (rows) of a controller with these channels."""
    cols = _Columns(channel_names)
    late = cols.lateness_us(vals) if vals.size else None
    missed = cols.missed(vals) if vals.size else None
    comp = vals[:, cols.compute_us] if (cols.compute_us is not None and vals.size) else None
    n = int(vals.shape[0])
    if missed is not None:
        k = int(np.count_nonzero(missed))
        n_missed: int | None = k
        rate: float | None = k / n if n else 0.0
    elif (cols.missed_flag is None and cols.late_s is None and cols.late_us is None) or n == 0:
        n_missed, rate = None, None
    else:
        n_missed, rate = 0, 0.0
    return TimingWindow(
        samples=n,
        missed=n_missed,
        missed_rate=rate,
        late_p50_us=float(np.percentile(late, 50)) if late is not None and late.size else None,
        late_p99_us=float(np.percentile(late, 99)) if late is not None and late.size else None,
        late_max_us=float(np.max(late)) if late is not None and late.size else None,
        lost_samples=lost,
        since=since,
        compute_p50_us=float(np.percentile(comp, 50)) if comp is not None and comp.size else None,
        compute_p99_us=float(np.percentile(comp, 99)) if comp is not None and comp.size else None,
        compute_max_us=float(np.max(comp)) if comp is not None and comp.size else None,
    )


#: SCHED_FIFO priority of the monitor thread (below the controller's own).
MONITOR_FIFO_PRIORITY = 10


def _raise_thread_priority() -> str:
    """Run the calling thread (the heartbeat's) before the server's other work: SCHED_FIFO at
    a low priority, else nice -10, else as it is. When it wakes it then gets the CPU at once
    and the interpreter lock within one switch interval, however busy the server's CPU is (a
    starved heartbeat trips the controller's 100 ms watchdog). Returns what was granted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(MONITOR_FIFO_PRIORITY))
        granted = f"SCHED_FIFO {MONITOR_FIFO_PRIORITY}"
    except (AttributeError, OSError, PermissionError):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
            granted = "nice -10"
        except (AttributeError, OSError, PermissionError):
            granted = "none (default priority)"
    logger.info("station monitor thread priority: %s", granted)
    return granted


class _Companion(Protocol):
    """Something that starts and stops with the monitor."""

    def start(self) -> None: ...
    def stop(self) -> None: ...


class StationMonitor:
    """Heartbeat, telemetry figures and commands of one station (see the module doc)."""

    def __init__(
        self,
        station: str,
        *,
        attach: Callable[[str], LinkClient] = LinkClient.attach,
        beat_period_s: float = 0.02,
        read_period_s: float = 0.1,
        alive_timeout_s: float = 0.5,
        station_lock: int | None = None,
    ) -> None:
        self.station = station
        # The descriptor of take_station_lock(): released by stop(), after the supervisor has
        # stopped the controller, so that the next server may adopt only what is left.
        self._station_lock = station_lock
        self._attach = attach
        self._beat_period_s = beat_period_s
        self._read_period_s = read_period_s
        self._alive_timeout_s = alive_timeout_s
        self._client: LinkClient | None = None
        self._retired: list[tuple[float, LinkClient]] = []
        self._snapshot = StationSnapshot(station=station, attached=False, alive=False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._estop: _EstopLatch | None = None
        self._estop_lock = threading.Lock()
        self._send_lock = threading.Lock()
        #: Things started and stopped with the monitor, on threads of their own (the
        #: station's database row: server/station/registry.py).
        self.companions: list[_Companion] = []
        self._reset_stats()

    # ---- lifetime -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the monitor thread (and its companions)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"station-{self.station}", daemon=True
        )
        self._thread.start()
        for c in self.companions:
            c.start()

    def stop(self) -> None:
        """Stop the companions and the thread, detach, and release the station lock (if it
        holds it)."""
        for c in self.companions:
            with contextlib.suppress(Exception):
                c.stop()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._client is not None:
            with contextlib.suppress(Exception):
                self._client.detach()
            self._client = None
        for _, old in self._retired:
            with contextlib.suppress(Exception):
                old.detach()
        self._retired.clear()
        if self._station_lock is not None:
            release_station_lock(self.station, self._station_lock)
            self._station_lock = None

    def snapshot(self) -> StationSnapshot:
        """The newest figures (never waits)."""
        return self._snapshot

    # ---- commands -----------------------------------------------------------------------

    def send(
        self, kind: CommandKind, payload: tuple[float, ...] = (), timeout_s: float = 0.5
    ) -> Ack:
        """Send a command to the controller and wait for its acknowledgement.

        Raises
        ------
        EstopLatchedError
            The e-stop is latched: it has not reached the controller yet (no command may
            overwrite it), or ``kind`` is not one of :data:`SAFER_COMMANDS`.
        LinkError
            Not attached to a live controller, or an e-stop overwrote the command.
        TimeoutError
            No acknowledgement in time.
        """
        client = self._client
        if client is None or not self._snapshot.alive:
            raise LinkError(f"station {self.station!r}: no live controller attached")
        deadline = time.monotonic() + timeout_s
        if not self._send_lock.acquire(timeout=timeout_s):
            raise TimeoutError(
                f"station {self.station!r}: another command kept the mailbox for {timeout_s:g} s"
            )
        try:
            while True:
                # The latch is checked and the command written under the e-stop's lock, so a
                # press cannot fall between them; the write waits only briefly for a client of
                # another process, so that a press never waits long for this lock.
                with self._estop_lock:
                    self._refuse_while_latched(kind, client)
                    try:
                        seq = client.post_command(kind, payload, _ESTOP_WRITE_WAIT_S)
                        break
                    except TimeoutError:
                        if time.monotonic() >= deadline:
                            raise
            while True:
                ack = client.ack_of(seq)
                if ack is not None:
                    return ack
                if client.mailbox_seq != seq:
                    raise LinkError(
                        f"station {self.station!r}: {kind.name} was overwritten by an e-stop "
                        "before the controller read it"
                    )
                if time.monotonic() >= deadline:
                    raise TimeoutError(
                        f"station {self.station!r}: no acknowledgement of command {kind.name} "
                        f"(seq {seq}) within {timeout_s:g} s; is the controller (pid "
                        f"{client.info.controller_pid}) running?"
                    )
                time.sleep(50e-6)
        finally:
            self._send_lock.release()

    def _refuse_while_latched(self, kind: CommandKind, client: LinkClient) -> None:
        latch = self._estop
        if latch is None:
            return
        if not latch.acknowledged_by(client):
            raise EstopLatchedError(
                f"{kind.name} refused: an e-stop is waiting in the mailbox for the controller "
                "to read it; nothing may overwrite it"
            )
        if kind not in SAFER_COMMANDS:
            raise EstopLatchedError(
                f"{kind.name} refused: the e-stop is latched (pressed at "
                f"{latch.pressed_utc:%H:%M:%S} UTC); reset it first"
            )

    def estop(self, timeout_s: float = 0.25) -> EstopResult:
        """Latch the e-stop (heartbeat withheld until the reset), write ESTOP into the
        station's mailbox and wait up to ``timeout_s`` for the acknowledgement; never raises.
        See the module doc."""
        now = time.monotonic()
        with self._estop_lock:
            if self._estop is None:
                self._estop = _EstopLatch(dt.datetime.now(dt.UTC))
            else:  # pressed again: ESTOP goes out again, and is acknowledged again
                self._estop.client, self._estop.seq, self._estop.ack = None, 0, None
            latch = self._estop
        snap = self._snapshot
        logger.warning(
            "e-stop pressed on station %r: heartbeat withheld until the reset", self.station
        )
        deadline = now + timeout_s
        while True:
            client = self._client
            with self._estop_lock:
                if client is not None:
                    self._deliver_estop(client, latch)
                done = latch.acknowledged_by(client)
            if done or time.monotonic() >= deadline:
                break
            time.sleep(100e-6)
        with self._estop_lock:
            written = client is not None and latch.client is client and latch.seq > 0
            ack = latch.ack if latch.acknowledged_by(client) else None
            error = latch.write_error
        if ack is not None:
            reason = ack.reason
        elif written:
            reason = (
                f"the controller did not acknowledge within {timeout_s:g} s; ESTOP waits in "
                "its mailbox for its next tick"
            )
        elif client is None:
            reason = f"station {self.station!r} has no controller link segment"
        else:
            reason = f"ESTOP could not be written into the mailbox: {error}"
        return EstopResult(
            written=written,
            acknowledged=ack is not None,
            accepted=ack is not None and ack.accepted,
            reason=reason,
            heartbeat_withheld=True,
            controller_pid=client.info.controller_pid if client is not None else None,
            controller_alive=snap.attached and snap.alive,
        )

    def _deliver_estop(self, client: LinkClient, latch: _EstopLatch) -> None:
        """Keep the latched ESTOP in ``client``'s mailbox until it is acknowledged (called
        with the lock held; the write waits at most :data:`_ESTOP_WRITE_WAIT_S`)."""
        if latch.client is client and latch.seq:
            if latch.ack is not None:
                return
            try:
                ack = client.ack_of(latch.seq)
                if ack is not None:
                    latch.ack = ack
                    logger.warning(
                        "station %r: the controller acknowledged the e-stop: %s",
                        self.station,
                        ack.reason,
                    )
                    return
                if client.mailbox_seq == latch.seq:
                    return  # still waiting for the controller's next tick
            except (LinkError, OSError) as exc:
                latch.write_error = str(exc)
                return
        try:
            seq = client.post_command(CommandKind.ESTOP, (), _ESTOP_WRITE_WAIT_S)
        except (TimeoutError, LinkError, OSError) as exc:
            latch.write_error = str(exc)
            return
        latch.client, latch.seq, latch.ack, latch.write_error = client, seq, None, None

    def release_estop(self, timeout_s: float = 0.2) -> bool:
        """Release a latched e-stop before a reset: resume the heartbeat and wait until the
        controller has seen it (two of its ticks, at most ``timeout_s``). Returns False when
        nothing was latched.

        Raises
        ------
        EstopLatchedError
            The controller is not connected, or has not acknowledged the ESTOP yet: the
            latch stays.
        """
        with self._estop_lock:
            latch = self._estop
            if latch is None:
                return False
            client = self._client
            if client is None or not self._snapshot.alive:
                raise EstopLatchedError(
                    "the e-stop stays latched: the controller is not connected (the heartbeat "
                    "stays withheld and ESTOP is sent when it runs again)"
                )
            if not latch.acknowledged_by(client):
                raise EstopLatchedError(
                    "the e-stop stays latched: the controller has not acknowledged it yet "
                    "(ESTOP waits in its mailbox); try again once it is in ESTOP"
                )
            self._estop = None
            client.beat()
        logger.warning("station %r: e-stop latch released; heartbeat resumed", self.station)
        first = client.controller_tick
        end = time.monotonic() + timeout_s
        while client.controller_tick < first + 2 and time.monotonic() < end:
            time.sleep(0.001)
        return True

    # ---- the thread ---------------------------------------------------------------------

    def _reset_stats(self) -> None:
        self._last_tick = -1
        self._names: tuple[str, ...] = ()
        self._window: deque[tuple[float, npt.NDArray[np.float64], int]] = deque()
        self._total_samples = 0
        self._total_missed = 0
        self._total_lost = 0
        self._total_late_max: float | None = None
        self._newest: npt.NDArray[np.float64] | None = None
        self._newest_tick: int | None = None

    def _run(self) -> None:
        _raise_thread_priority()
        next_read = 0.0
        next_attach = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                client = self._client
                if client is not None and client.replaced():
                    self._retire(client, now)
                    client = None
                if client is None and now >= next_attach:
                    next_attach = now + 0.25
                    client = self._try_attach()
                if client is not None:
                    latch = self._estop
                    if latch is None:
                        client.beat()
                    else:
                        with self._estop_lock:
                            self._deliver_estop(client, latch)
                    if now >= next_read:
                        next_read = now + self._read_period_s
                        self._drain(client, now)
                elif now >= next_read:
                    next_read = now + self._read_period_s
                    self._publish_detached(None)
                self._reap(now)
            except Exception as exc:  # the monitor must keep beating whatever happens
                logger.exception("station monitor error")
                self._publish_detached(str(exc))
            self._stop.wait(self._beat_period_s)

    def _try_attach(self) -> LinkClient | None:
        try:
            client = self._attach(self.station)
        except (FileNotFoundError, LinkError, OSError):
            return None
        self._reset_stats()
        self._names = tuple(client.channel_names)
        self._client = client
        logger.info(
            "attached to station %r (controller pid %d)", self.station, client.info.controller_pid
        )
        return client

    def _retire(self, client: LinkClient, now: float) -> None:
        self._client = None
        self._retired.append((now, client))

    def _reap(self, now: float) -> None:
        # Detach replaced clients once no request can still be using them.
        while self._retired and now - self._retired[0][0] > 5.0:
            _, old = self._retired.pop(0)
            with contextlib.suppress(Exception):
                old.detach()

    def _estop_view(self, client: LinkClient | None) -> tuple[dt.datetime | None, bool]:
        """When the latched e-stop was pressed (None: not latched), and whether ``client``'s
        controller acknowledged it."""
        latch = self._estop
        if latch is None:
            return None, False
        return latch.pressed_utc, latch.acknowledged_by(client)

    def _publish_detached(self, error: str | None) -> None:
        latched_at, _ = self._estop_view(None)
        self._snapshot = StationSnapshot(
            station=self.station,
            attached=False,
            alive=False,
            error=error,
            heartbeat_withheld=latched_at is not None,
            estop_latched_at=latched_at,
        )

    def _drain(self, client: LinkClient, now: float) -> None:
        ticks, vals, lost = client.read_since(self._last_tick)
        cols = _Columns(self._names)
        if ticks.size:
            self._last_tick = int(ticks[-1])
            self._newest = vals[-1].copy()
            self._newest_tick = int(ticks[-1])
            self._total_samples += int(ticks.size)
            missed = cols.missed(vals)
            if missed is not None:
                self._total_missed += int(np.count_nonzero(missed))
            late = cols.lateness_us(vals)
            if late is not None and late.size:
                m = float(np.max(late))
                self._total_late_max = (
                    m if self._total_late_max is None else max(self._total_late_max, m)
                )
        self._total_lost += lost
        # Keep only the timing columns for the 10 s window (a few per sample, not all of them).
        keep = [i for i in cols.timing_indices() if i is not None]
        timing_names = tuple(self._names[i] for i in keep)
        self._window.append((now, vals[:, keep].copy(), lost))
        while self._window and now - self._window[0][0] > _WINDOW_S:
            self._window.popleft()
        recent = [v for _, v, _ in self._window if v.size]
        block = np.concatenate(recent) if recent else np.empty((0, len(keep)))
        last = timing_of(timing_names, block, sum(x for _, _, x in self._window), "last 10 s")
        self._snapshot = self._build(client, cols, last)

    def _build(self, client: LinkClient, cols: _Columns, last: TimingWindow) -> StationSnapshot:
        newest = self._newest
        state = mode = None
        bits = 0
        if newest is not None:
            if cols.state is not None and math.isfinite(newest[cols.state]):
                v = int(newest[cols.state])
                state = SafetyState(v).name if v in SafetyState._value2member_map_ else f"state {v}"
            if cols.mode is not None and math.isfinite(newest[cols.mode]):
                v = int(newest[cols.mode])
                mode = MODES[v] if 0 <= v < len(MODES) else f"mode {v}"
            if cols.faults is not None and math.isfinite(newest[cols.faults]):
                bits = int(newest[cols.faults])
        has_timing = (
            cols.missed_flag is not None or cols.late_s is not None or cols.late_us is not None
        )
        if cols.missed_total is not None and newest is not None:
            since = "controller start"
            total = client.samples_published
            missed_total: int | None = int(newest[cols.missed_total])
        else:
            since = "server attach"
            total = self._total_samples
            missed_total = self._total_missed if has_timing else None
        since_start = TimingWindow(
            samples=total,
            missed=missed_total,
            missed_rate=(missed_total / total) if (missed_total is not None and total) else None,
            late_p50_us=None,
            late_p99_us=None,
            late_max_us=self._total_late_max,
            lost_samples=self._total_lost,
            since=since,
        )
        age = client.controller_heartbeat_age_s()
        latched_at, acknowledged = self._estop_view(client)
        return StationSnapshot(
            station=self.station,
            attached=True,
            alive=client.controller_alive(self._alive_timeout_s),
            controller_pid=client.info.controller_pid,
            channels=self._names,
            tick=self._newest_tick,
            heartbeat_age_s=None if math.isinf(age) else age,
            safety_state=state,
            mode=mode,
            faults=tuple(fault_names(bits)),
            fault_bits=bits,
            last_10s=last,
            since_start=since_start,
            heartbeat_withheld=latched_at is not None,
            estop_latched_at=latched_at,
            estop_acknowledged=acknowledged,
        )
