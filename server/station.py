"""The server's view of one controller station through the shared-memory link.

:class:`StationMonitor` runs one thread that

* attaches to the station's segment (:meth:`controller.link.LinkClient.attach`) and attaches
  again when the controller restarts (``replaced()``);
* beats the server heartbeat every 20 ms (the controller trips ``HEARTBEAT_LOST`` in ARMED and
  RUNNING after 0.1 s of silence), unless an e-stop could not be delivered: then the heartbeat
  is withheld for :data:`ESTOP_HEARTBEAT_HOLD_S` so that the controller trips on its own;
* drains the telemetry ring at 10 Hz and keeps the figures ``GET /api/v1/status`` shows: the
  safety state, mode and faults of the newest sample, and the tick timing over the last 10 s and
  since start (samples, missed deadlines and their rate, lateness percentiles, lost samples).

API requests never touch the link for reading: they get the newest :class:`StationSnapshot`,
replaced whole by the thread (no lock on the read path). Commands (e-stop, reset) go through
:meth:`StationMonitor.send` on the request's thread.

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
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller.device import DT_S
from controller.link import Ack, CommandKind, LinkClient, LinkError
from controller.safety import Fault, SafetyState

__all__ = [
    "CHANNEL_ALIASES",
    "ESTOP_HEARTBEAT_HOLD_S",
    "MODES",
    "EstopResult",
    "StationMonitor",
    "StationSnapshot",
    "TimingWindow",
    "fault_names",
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
#: How long the heartbeat is withheld after an e-stop that was not acknowledged, s.
ESTOP_HEARTBEAT_HOLD_S = 1.0
_WINDOW_S = 10.0


def fault_names(bits: int) -> list[str]:
    """The names of the :class:`controller.safety.Fault` flags set in ``bits``."""
    return [f.name for f in Fault if f.value and bits & f.value and f.name is not None]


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
    error: str | None = None
    updated_monotonic: float = field(default_factory=time.monotonic)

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
    """What became of an e-stop request."""

    delivered: bool
    accepted: bool
    reason: str
    heartbeat_withheld: bool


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
    ) -> None:
        self.station = station
        self._attach = attach
        self._beat_period_s = beat_period_s
        self._read_period_s = read_period_s
        self._alive_timeout_s = alive_timeout_s
        self._client: LinkClient | None = None
        self._retired: list[tuple[float, LinkClient]] = []
        self._snapshot = StationSnapshot(station=station, attached=False, alive=False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._withhold_until = 0.0
        self._reset_stats()

    # ---- lifetime -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the monitor thread."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"station-{self.station}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and detach."""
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
        LinkError
            Not attached to a live controller.
        TimeoutError
            No acknowledgement in time.
        """
        client = self._client
        if client is None or not self._snapshot.alive:
            raise LinkError(f"station {self.station!r}: no live controller attached")
        return client.send_command(kind, payload, timeout_s)

    def estop(self, timeout_s: float = 0.25) -> EstopResult:
        """Send ESTOP; if it is not acknowledged, withhold the heartbeat so the controller trips."""
        client = self._client
        if client is None or not self._snapshot.alive:
            return EstopResult(False, False, "no live controller attached", False)
        try:
            ack = client.send_command(CommandKind.ESTOP, (), timeout_s)
        except (TimeoutError, LinkError, OSError) as exc:
            self._withhold_until = time.monotonic() + ESTOP_HEARTBEAT_HOLD_S
            logger.error("e-stop not acknowledged (%s); withholding the heartbeat", exc)
            return EstopResult(False, False, str(exc), True)
        return EstopResult(True, ack.accepted, ack.reason, False)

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
                    if now >= self._withhold_until:
                        client.beat()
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

    def _publish_detached(self, error: str | None) -> None:
        self._snapshot = StationSnapshot(
            station=self.station,
            attached=False,
            alive=False,
            error=error,
            heartbeat_withheld=time.monotonic() < self._withhold_until,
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
            heartbeat_withheld=time.monotonic() < self._withhold_until,
        )
