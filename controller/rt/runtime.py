"""The real-time controller process: one station's 1 kHz loop behind the shared-memory link.

:class:`ControllerProcess` is what ``limpact controller`` and ``limpact doctor`` run. Start-up
(:meth:`ControllerProcess.create`):

1. create the station's :class:`~controller.rt.link.ControllerLink` (first, so that a second
   controller on the same station is refused at once with
   :class:`~controller.rt.link.StationBusyError`);
2. build the backend with the factory it is given (the runtime imports neither the simulator nor
   the hardware: :mod:`controller.process` picks a
   :class:`~controller.sim.simulator.SimBackend` or a :class:`~controller.hw.daq.DaqBackend`);
3. build the :class:`~controller.control.station.Station`: the controller's
   :class:`~controller.control.model.ExoModel`, the torque-loop design it is given as data
   (:class:`~controller.control.torque_loop.SmithPredictorDesign`), Table IV gains, and the
   :class:`~controller.control.safety.SafetyLimits` defaults, which the server narrows with
   ``SET_LIMITS`` (the patient's arm comes with ``SET_ARM``); its programs come from the
   link's program buffer;
4. run tick 0 unpaced (the safety layer sees real sensor values; power on needs one checked
   sample). It is published, but the controller heartbeat starts with the loop, so a client's
   ``controller_alive()`` means that the loop runs.

:meth:`ControllerProcess.run` then asks for the real-time grants (:mod:`controller.rt.pacing`),
collects
and freezes the garbage collector (``gc.freeze()``; automatic collection stays on with a high
threshold, see docs/runtime.md), and loops until :meth:`request_stop` (SIGTERM/SIGINT) or the
given duration. One tick::

    wait for the deadline -> lateness = now - deadline -> backend.read(station.frame)
    -> poll at most one command -> station.handle -> ack
    -> station.step(heartbeat age, late = lateness > 1 ms, lateness, compute of the last tick)
    -> backend.write -> link.publish(tick, station.sample) -> link.beat(tick)
    -> freeze the black box when a fault latches; release the program when it has ended

Deadlines are absolute (:mod:`controller.rt.pacing`): a tick that starts late runs at once and so
do the
next ones until the loop has caught up, so tick *k* is due at ``t_start + (k - k_start)`` ms and a
stall of *n* ms shows as about *n* late ticks in a row, which the safety layer's overrun streak
(20) turns into ``OVERRUN_STREAK``.

Shutdown (:meth:`ControllerProcess.run` returning): power off through the station, one last
unpaced tick so that the published sample shows the safe state (valves 0 V, power off),
``backend.safe_state()``, then the link is closed (the segment is removed) and the backend
released. An exception escaping a tick (a backend I/O error) ends the loop the same way and is
reported in :attr:`RunReport.error`.

Timing. :class:`TimingStats` keeps every tick's lateness and compute time in preallocated rings
(the last 10 s, or longer if asked) and running totals since the start (ticks, misses, maxima);
:meth:`TimingStats.summary` gives percentiles over the ring. The per-tick values are also
published in every sample (channels ``lateness_us`` and ``compute_us``; a sample carries the
compute time of the tick before it, which had not ended when the sample was filled), so a
reader (the server, ``bench_runtime``) computes its own summaries from the telemetry ring.

This module imports nothing of ``server`` and no web framework.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from types import FrameType
from typing import Any, cast

import numpy as np

from controller.backend import ActuatorCommand, Backend
from controller.checks import check_int_range, check_positive
from controller.commands import CommandKind
from controller.control.model import ExoModel
from controller.control.safety import SafetyLimits, SafetyState
from controller.control.station import CHANNELS, ProgramSource, Station
from controller.control.tick import TABLE_IV_GAINS, Controller
from controller.control.torque_loop import SmithPredictorDesign
from controller.device import (
    N_JOINTS,
    RATE_HZ,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
    SUPPLY_PRESSURE_HIGH_PA,
    SUPPLY_PRESSURE_LOW_PA,
)
from controller.rt.link import ControllerLink, check_station
from controller.rt.pacing import (
    DEFAULT_PACING,
    DEFAULT_SPIN_NS,
    PACING_METHODS,
    Pacer,
    RealtimeGrants,
    make_pacer,
    release_realtime,
    setup_realtime,
)

__all__ = [
    "BACKENDS",
    "DEFAULT_FOREARM_M",
    "DEFAULT_UPPER_ARM_M",
    "GC_THRESHOLD",
    "LATE_THRESHOLD_NS",
    "PERIOD_NS",
    "SIM_START_POSE_RAD",
    "ControllerProcess",
    "ExternalClockPacer",
    "RunReport",
    "RuntimeOptions",
    "TimingStats",
    "TimingSummary",
    "build_station",
]

logger = logging.getLogger(__name__)

#: The tick period, ns.
PERIOD_NS = 1_000_000_000 // RATE_HZ
#: A tick that starts more than this after its deadline is late (a missed deadline), ns.
LATE_THRESHOLD_NS = 1_000_000
#: The simulated pump unit's settings (``limpact controller --sim-supply``), Pa.
SIM_SUPPLY_PA = {"high": SUPPLY_PRESSURE_HIGH_PA, "low": SUPPLY_PRESSURE_LOW_PA}

#: The backends ``limpact controller --backend`` accepts.
BACKENDS = ("sim", "daq")
#: Where the simulated arm starts, rad (q1..q4): resting in the support linkage at 10 degrees
#: abduction and flexion, the elbow flexed 30 degrees (inside any fitted ROM, whose margins keep
#: a hanging arm at q1 = 0 outside it).
SIM_START_POSE_RAD = (0.1745, 0.1745, 0.0, 0.5236)
#: ``gc.set_threshold`` while the loop runs (after ``gc.freeze()``; see docs/runtime.md).
GC_THRESHOLD = (20_000, 50, 1000)
#: Arm lengths of the controller's model until the server sends the patient's fit (and of the
#: simulated plant), m.
DEFAULT_UPPER_ARM_M = 0.30
DEFAULT_FOREARM_M = 0.22
_SAFE_STATES = (SafetyState.FAULT, SafetyState.ESTOP)


# ---------------------------------------------------------------------------------- timing
@dataclass(frozen=True)
class TimingSummary:
    """Tick timing: percentiles over the kept window, totals and maxima since the start."""

    ticks: int
    missed: int
    window_ticks: int
    lateness_us: tuple[float, float, float]  # p50, p99, max
    compute_us: tuple[float, float, float]

    @property
    def missed_fraction(self) -> float:
        """Missed deadlines over ticks (0 before the first tick)."""
        return self.missed / self.ticks if self.ticks else 0.0

    def as_dict(self) -> dict[str, Any]:
        """``{"ticks", "missed", "lateness_us": {"p50", "p99", "max"}, "compute_us": ...}``."""
        keys = ("p50", "p99", "max")
        return {
            "ticks": self.ticks,
            "missed": self.missed,
            "lateness_us": {k: round(v, 3) for k, v in zip(keys, self.lateness_us, strict=True)},
            "compute_us": {k: round(v, 3) for k, v in zip(keys, self.compute_us, strict=True)},
        }


class TimingStats:
    """Per-tick lateness and compute time in preallocated rings, plus totals since the start.

    Parameters
    ----------
    capacity : int
        Ticks kept in the rings (default 10 s at 1 kHz).

    :meth:`record` allocates nothing beyond Python ints and floats.
    """

    def __init__(self, capacity: int = 10 * RATE_HZ) -> None:
        self.capacity = check_int_range("capacity", capacity, 1, 100_000_000)
        self.lateness_us = np.zeros(self.capacity)
        self.compute_us = np.zeros(self.capacity)
        self.ticks = 0
        self.missed = 0
        self.lateness_max_us = 0.0
        self.compute_max_us = 0.0

    def record(self, lateness_ns: int, compute_ns: int) -> None:
        """Add one tick (lateness against its deadline and compute time, ns)."""
        i = self.ticks % self.capacity
        late_us = lateness_ns * 1e-3
        comp_us = compute_ns * 1e-3
        self.lateness_us[i] = late_us
        self.compute_us[i] = comp_us
        self.ticks += 1
        if lateness_ns > LATE_THRESHOLD_NS:
            self.missed += 1
        if late_us > self.lateness_max_us:
            self.lateness_max_us = late_us
        if comp_us > self.compute_max_us:
            self.compute_max_us = comp_us

    def summary(self) -> TimingSummary:
        """p50 and p99 over the ticks still in the rings; max and misses since the start."""
        n = min(self.ticks, self.capacity)
        if n == 0:
            nan = (math.nan, math.nan, math.nan)
            return TimingSummary(0, 0, 0, nan, nan)
        lat = np.percentile(self.lateness_us[:n], [50, 99])
        comp = np.percentile(self.compute_us[:n], [50, 99])
        return TimingSummary(
            ticks=self.ticks,
            missed=self.missed,
            window_ticks=n,
            lateness_us=(float(lat[0]), float(lat[1]), self.lateness_max_us),
            compute_us=(float(comp[0]), float(comp[1]), self.compute_max_us),
        )


# ---------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class RuntimeOptions:
    """How to start a controller process.

    Parameters
    ----------
    station : str
        Station name (``[a-z0-9][a-z0-9_-]{0,31}``); the segment is ``/dev/shm/limpact-<name>``.
    backend : str
        ``"sim"`` or ``"daq"``.
    daq_config : str or Path, optional
        The station's TOML file (needed for ``daq``).
    pacing : str
        One of :data:`controller.rt.pacing.PACING_METHODS` (the software clock; ``daq`` is paced by
        the
        card's sample clock instead).
    spin_us : float
        Spin before each deadline for the ``-spin`` pacings, us (0-900; default 150).
    realtime : bool
        Ask for SCHED_FIFO, CPU affinity and a memory lock.
    priority : int
        SCHED_FIFO priority (1-99).
    cpu : int, optional
        CPU to pin to (default: the last allowed one).
    stats_window_s : float
        Seconds of per-tick timing kept for the percentiles (10 s; 1-3600 s).
    start_pose_rad : tuple of 4 float
        Initial pose of the simulated arm, rad, inside the device range of motion.
    sim_overrun_streak : int, optional
        The safety layer's ``overrun_streak`` (consecutive late ticks that trip) for the
        simulated backend only (1-1000; default the safety layer's 20). The simulated plant
        waits for a stalled loop, so a stall endangers nobody there; tests of the trial flow on
        a noisy shared VM raise it. Refused with the DAQ backend: a real arm does not wait.
    sim_supply : str
        The simulated pump unit's setting, ``"high"`` (8 MPa, the default) or ``"low"``
        (3.5 MPa, the setting Section II-F uses while a subject is strapped in). On hardware the
        setting is the pump unit's own switch, so anything but the default is refused there.
    """

    station: str
    backend: str = "sim"
    daq_config: str | Path | None = None
    pacing: str = DEFAULT_PACING
    spin_us: float = DEFAULT_SPIN_NS / 1000.0
    realtime: bool = True
    priority: int = 50
    cpu: int | None = None
    stats_window_s: float = 10.0
    start_pose_rad: tuple[float, ...] = SIM_START_POSE_RAD
    sim_overrun_streak: int | None = None
    sim_heartbeat_timeout_s: float | None = None
    sim_supply: str = "high"

    def __post_init__(self) -> None:
        check_station(self.station)
        if self.sim_supply not in SIM_SUPPLY_PA:
            raise ValueError(
                f"sim_supply {self.sim_supply!r} is unknown; allowed: {', '.join(SIM_SUPPLY_PA)}"
            )
        if self.sim_supply != "high" and self.backend != "sim":
            raise ValueError(
                f"sim_supply {self.sim_supply!r} is not allowed with backend {self.backend!r}; "
                "on hardware the supply setting is the pump unit's own switch"
            )
        if self.sim_heartbeat_timeout_s is not None:
            if self.backend != "sim":
                raise ValueError(
                    f"sim_heartbeat_timeout_s {self.sim_heartbeat_timeout_s!r} is not allowed "
                    f"with backend {self.backend!r}; allowed only with the simulated backend"
                )
            check_positive("sim_heartbeat_timeout_s", self.sim_heartbeat_timeout_s, "s", hi=1.0)
        if self.sim_overrun_streak is not None:
            if self.backend != "sim":
                raise ValueError(
                    f"sim_overrun_streak {self.sim_overrun_streak!r} is not allowed with backend "
                    f"{self.backend!r}; allowed only with the simulated backend (a real arm does "
                    "not wait for a stalled loop)"
                )
            check_int_range("sim_overrun_streak", self.sim_overrun_streak, 1, 1000)
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} is unknown; allowed: {', '.join(BACKENDS)}")
        if self.backend == "daq" and self.daq_config is None:
            raise ValueError("backend 'daq' needs the station's config file (--config FILE)")
        if self.pacing not in PACING_METHODS:
            raise ValueError(
                f"pacing {self.pacing!r} is unknown; allowed: {', '.join(PACING_METHODS)}"
            )
        spin = float(self.spin_us)
        if not (math.isfinite(spin) and 0.0 <= spin <= 900.0):
            raise ValueError(
                f"spin_us {self.spin_us!r} is out of range; allowed 0 <= spin_us <= 900 us"
            )
        check_int_range("priority", self.priority, 1, 99)
        if self.cpu is not None:
            check_int_range("cpu", self.cpu, 0, 4095)
        check_positive("stats_window_s", self.stats_window_s, "s", hi=3600.0)
        if self.stats_window_s < 1.0:
            raise ValueError(
                f"stats_window_s {self.stats_window_s:g} s is out of range; allowed 1 <= "
                "stats_window_s <= 3600 s"
            )
        pose = tuple(float(x) for x in self.start_pose_rad)
        if len(pose) != N_JOINTS:
            raise ValueError(f"start_pose_rad {self.start_pose_rad!r} must have {N_JOINTS} values")
        for j, q in enumerate(pose):
            lo, hi = float(ROM_MIN_RAD[j]), float(ROM_MAX_RAD[j])
            if not lo <= q <= hi:
                raise ValueError(
                    f"start_pose_rad[{j}] {q:g} rad is out of range; allowed {lo:.4f} <= "
                    f"start_pose_rad[{j}] <= {hi:.4f} rad (the device ROM)"
                )
        object.__setattr__(self, "start_pose_rad", pose)


@dataclass(frozen=True)
class RunReport:
    """How a :meth:`ControllerProcess.run` ended.

    ``state`` and ``state_description`` are the safety state when the loop stopped (before
    the shutdown powered off); ``shutdown_state`` is the state the shutdown left.
    """

    station: str
    backend: str
    pacing: str
    timing: TimingSummary
    grants: RealtimeGrants
    state: SafetyState
    state_description: str
    shutdown_state: SafetyState
    stop_reason: str
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The ``doctor`` JSON: timing keys, ``realtime`` grants, the final state."""
        out = self.timing.as_dict()
        out["realtime"] = self.grants.as_dict()
        out.update(
            {
                "station": self.station,
                "backend": self.backend,
                "pacing": self.pacing,
                "state": self.state.name,
                "state_description": self.state_description,
                "shutdown_state": self.shutdown_state.name,
                "stop_reason": self.stop_reason,
                "error": self.error,
            }
        )
        return out


# ---------------------------------------------------------------------------------- builders
def build_station(
    design: SmithPredictorDesign,
    overrun_streak: int | None = None,
    heartbeat_timeout_s: float | None = None,
) -> Station:
    """The station of the controller process: the runner's controller, default limits.

    The controller's gravity model uses the default arm lengths (0.30 m, 0.22 m) and the
    torque loop ``design``; the safety limits are
    :class:`~controller.control.safety.SafetyLimits` ``()`` (20 N m, 250 W, the device ROM).
    """
    model = ExoModel(DEFAULT_UPPER_ARM_M, DEFAULT_FOREARM_M)
    controller = Controller(model, design, TABLE_IV_GAINS)
    limits = SafetyLimits()
    if overrun_streak is not None:
        limits = replace(limits, overrun_streak=overrun_streak)
    if heartbeat_timeout_s is not None:
        limits = replace(limits, heartbeat_timeout_s=float(heartbeat_timeout_s))
    return Station(controller, limits)


class ExternalClockPacer:
    """Paced by a hardware clock: ``wait_fn()`` blocks until the next clock edge and returns
    True when the call came after the edge it should have waited for (a missed clock).

    The deadline of an on-time tick is its wake-up; a late tick's deadline is the previous
    deadline plus one period, so its lateness is measured on the software clock.
    """

    name = "hardware-clock"

    def __init__(self, wait_fn: Callable[[], bool], period_ns: int = PERIOD_NS) -> None:
        self._wait = wait_fn
        self.period_ns = int(period_ns)
        self._next_ns: int | None = None

    def start(self, t_start_ns: int) -> None:
        self._next_ns = None

    def wait(self) -> int:
        late = self._wait()
        now = time.monotonic_ns()
        expected = self._next_ns
        deadline = expected if late and expected is not None else now
        self._next_ns = deadline + self.period_ns
        return deadline

    def close(self) -> None:
        """Nothing to release."""


# ---------------------------------------------------------------------------------- process
class ControllerProcess:
    """One station's real-time loop: backend, station, link, pacing and timing.

    Make it with :meth:`create`; run it with :meth:`run` (once). See the module docstring.
    """

    def __init__(
        self,
        options: RuntimeOptions,
        link: ControllerLink,
        backend: Backend,
        station: Station,
    ) -> None:
        self.options = options
        self.link = link
        self.backend = backend
        self.station = station
        self.command = ActuatorCommand()
        self.stats = TimingStats(round(options.stats_window_s * RATE_HZ))
        self.tick = 0
        self.grants = setup_realtime(enabled=False)
        self._stop_reason: str | None = None
        self._program_marked = False
        self._frozen = False
        self._compute_prev_us = 0.0
        self._closed = False
        self._ran = False
        self._gc_frozen = False
        self._previous_handlers: dict[int, Any] = {}
        station.programs = self._program
        # A backend that simulates the patient straps on the arm SET_ARM gives the controller.
        attach = getattr(backend, "attach_arm", None)
        if callable(attach):
            station.on_model_change = attach
        self.pacer: Pacer | ExternalClockPacer = self._make_pacer()

    @classmethod
    def create(
        cls,
        options: RuntimeOptions,
        make_backend: Callable[[], Backend],
        design: SmithPredictorDesign,
    ) -> ControllerProcess:
        """Create the link, build the backend (``make_backend()``) and the station, run tick 0.

        ``design`` is the torque loop's (data, see :mod:`controller.control.torque_loop`).
        :func:`controller.process.create_process` passes the ones ``options`` ask for.

        Raises
        ------
        StationBusyError
            Another controller holds the station.
        DaqUnavailable
            ``nidaqmx`` or the NI-DAQmx driver is missing (``daq`` backend).
        ValueError
            A bad option or a bad value in the DAQ config file.
        """
        names = [name for name, _ in CHANNELS]
        units = [unit for _, unit in CHANNELS]
        link = ControllerLink.create(options.station, names, channel_units=units)
        backend: Backend | None = None
        proc: ControllerProcess | None = None
        try:
            backend = make_backend()
            station = build_station(
                design, options.sim_overrun_streak, options.sim_heartbeat_timeout_s
            )
            proc = cls(options, link, backend, station)
            # Tick 0 is published but not beaten: the controller heartbeat (which clients take
            # for "the loop runs") starts with the loop.
            proc._tick_unpaced(beat=False)
        except BaseException:
            if backend is not None:
                with contextlib.suppress(Exception):
                    backend.safe_state()
            if proc is not None:
                proc.close()  # the pacer, the link and the backend
            else:
                if backend is not None:
                    with contextlib.suppress(Exception):
                        backend.close()
                link.close()
            raise
        return proc

    def _make_pacer(self) -> Pacer | ExternalClockPacer:
        wait = getattr(self.backend, "wait_for_next_sample_clock", None)
        if self.options.backend == "daq" and wait is not None:
            try:
                wait()
            except RuntimeError as exc:  # DaqIOError: the C wait function is not reachable
                logger.warning(
                    "station %r: %s; the loop is paced by read() and lateness is not measured",
                    self.options.station,
                    exc,
                )
                return ExternalClockPacer(lambda: False)
            return ExternalClockPacer(wait)
        return make_pacer(self.options.pacing, PERIOD_NS, round(self.options.spin_us * 1000.0))

    @property
    def pacing(self) -> str:
        """The name of the pacing in use."""
        return str(getattr(self.pacer, "name", type(self.pacer).__name__))

    # ------------------------------------------------------------------ programs, signals
    def _program(self, program_id: int) -> ProgramSource:
        self._program_marked = True
        # Program is frozen (read-only fields); it has everything a ProgramSource is read for.
        return cast(ProgramSource, self.link.program(program_id))

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to end after the current tick (safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.request_stop(signal.Signals(signum).name)

    # ------------------------------------------------------------------ one tick
    def _tick_unpaced(self, *, beat: bool) -> None:
        """A tick outside the loop (start-up and shutdown): no deadline, no timing record."""
        t0 = time.monotonic_ns()
        self._tick_body(t0, 0, beat)
        self._compute_prev_us = (time.monotonic_ns() - t0) * 1e-3

    def _tick_body(self, t0_ns: int, lateness_ns: int, beat: bool = True) -> None:
        station = self.station
        link = self.link
        tick = self.tick
        self.backend.read(station.frame)
        cmd = link.poll_command()
        if cmd is not None:
            ok, reason = station.handle(cmd.kind, cmd.payload, tick)
            link.ack(cmd.seq, ok, reason)
        station.step(
            station.frame,
            self.command,
            tick,
            heartbeat_age_s=link.server_heartbeat_age_s(t0_ns),
            late=lateness_ns > LATE_THRESHOLD_NS,
            lateness_us=lateness_ns * 1e-3,
            compute_us=self._compute_prev_us,
        )
        self.backend.write(self.command)
        link.publish(tick, station.sample)
        if beat:
            link.beat(tick)
        tripped = station.safety.latched_bits != 0
        if tripped is not self._frozen:
            if tripped:
                link.freeze_blackbox(tick)
            self._frozen = tripped
        if self._program_marked and station.program is None:
            link.release_program()
            self._program_marked = False
        self.tick = tick + 1

    # ------------------------------------------------------------------ the loop
    def _freeze_gc(self) -> None:
        """Collect once and move every object to the permanent generation (idempotent)."""
        if not self._gc_frozen:
            gc.collect()  # 20-30 ms with the ~120k objects of start-up: before SCHED_FIFO
            gc.freeze()
            self._gc_frozen = True

    def setup_realtime(self) -> RealtimeGrants:
        """Freeze the garbage collector, then ask for the memory lock, the affinity and
        SCHED_FIFO (if the options say so). Never raises; the grants say what was refused."""
        self._freeze_gc()
        o = self.options
        self.grants = setup_realtime(enabled=o.realtime, priority=o.priority, cpu=o.cpu)
        return self.grants

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT end the loop cleanly (main thread only); :meth:`close` puts the
        previous handlers back."""
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous = signal.signal(signum, self._on_signal)
            self._previous_handlers.setdefault(signum, previous)

    def run(self, duration_s: float | None = None) -> RunReport:
        """Run the loop until :meth:`request_stop` or for ``duration_s`` seconds, then shut down.

        Parameters
        ----------
        duration_s : float, optional
            Seconds to run (0 < x <= 1e6); default until stopped.

        Returns
        -------
        RunReport
            Timing, grants, the final safety state and why the loop ended.

        Raises
        ------
        ValueError
            ``duration_s`` out of range.
        RuntimeError
            The process has already run or been closed.
        """
        if self._ran or self._closed:
            raise RuntimeError("a ControllerProcess runs once; create a new one")
        end_tick = None
        if duration_s is not None:
            duration_s = check_positive("duration_s", duration_s, "s", hi=1e6)
            end_tick = self.tick + max(1, round(duration_s * RATE_HZ))
        self._ran = True
        error: str | None = None
        self._freeze_gc()
        old_threshold = gc.get_threshold()
        gc.set_threshold(*GC_THRESHOLD)
        safety = self.station.safety
        try:
            self._loop(end_tick)
        except Exception as exc:  # a backend failure: go to the safe state and report it
            error = f"{type(exc).__name__}: {exc}"
            logger.exception("station %r: the loop failed", self.options.station)
            self.request_stop("error")
        finally:
            gc.set_threshold(*old_threshold)
            state, description = safety.state, safety.describe()
            error = self._shut_down(error)
        return RunReport(
            station=self.options.station,
            backend=self.options.backend,
            pacing=self.pacing,
            timing=self.stats.summary(),
            grants=self.grants,
            state=state,
            state_description=description,
            shutdown_state=safety.state,
            stop_reason=self._stop_reason or "duration",
            error=error,
        )

    def _loop(self, end_tick: int | None) -> None:
        clock = time.monotonic_ns
        pacer = self.pacer
        record = self.stats.record
        body = self._tick_body
        pacer.start(clock() + PERIOD_NS)
        while self._stop_reason is None:
            deadline = pacer.wait()
            t0 = clock()
            lateness = t0 - deadline
            body(t0, lateness)
            compute = clock() - t0
            record(lateness, compute)
            self._compute_prev_us = compute * 1e-3
            if end_tick is not None and self.tick >= end_tick:
                break

    def _shut_down(self, error: str | None) -> str | None:
        """Power off, one last tick (the telemetry shows the safe state), the backend's safe
        state, then close the link (remove the segment) and the backend."""
        try:
            self.station.handle(CommandKind.POWER_OFF, np.empty(0), self.tick)
            self._tick_unpaced(beat=True)
        except Exception as exc:
            error = error or f"{type(exc).__name__}: {exc}"
        try:
            self.backend.safe_state()
        except Exception as exc:
            error = error or f"{type(exc).__name__}: {exc}"
        self.close()
        return error

    def close(self) -> None:
        """Release the realtime grants, the signal handlers, the pacer, the link and the
        backend (idempotent)."""
        if self._closed:
            return
        self._closed = True
        release_realtime(self.grants)
        for signum, handler in self._previous_handlers.items():
            with contextlib.suppress(ValueError, TypeError):  # not the main thread / None
                signal.signal(signum, handler)
        with contextlib.suppress(Exception):
            self.pacer.close()
        with contextlib.suppress(Exception):
            self.link.release_program()
        self.link.close()
        try:
            self.backend.close()
        except Exception:
            logger.exception("station %r: closing the backend failed", self.options.station)
