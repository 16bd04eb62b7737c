"""Dry-runs of a protocol version for a session's patient, and the cache the trial gate uses.

:func:`dry_run_for` plays a stored protocol version in the offline simulator with the patient's
arm (Winter's table from body mass and the fitted segment lengths), at the fitted lengths and
under the session's limits (:mod:`controller.protocols.dryrun`), with the weight-support linkage
set to the fit's spring position r1 (``spring_r1_m``, Section II-B). The outcome is kept in a
:class:`DryRunCache` keyed by (protocol version, fit): a trial of that protocol in a session
with that fit starts only if its dry-run completes without a predicted trip, and a dry-run the
operator already asked for is not run again.

The simulation runs in a worker process (:class:`DryRunner`): a dry-run is seconds of pure
Python and numpy, and in the server process it would hold the interpreter lock long enough
to starve the station monitor's heartbeat (measured: 178 ms stale during a 60 s dry-run,
beyond the controller's 100 ms watchdog, which would trip a trial running meanwhile). The
protocol is checked in the server; the worker compiles and simulates.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from controller.anthropometry import ArmLoad
from controller.control.safety import SafetyLimits
from controller.protocols.dryrun import DryRunReport, dry_run
from controller.protocols.protocol import Protocol as ControllerProtocol
from controller.protocols.protocol import compile_protocol
from controller.sim.support import SupportLinkage
from server.core.errors import ConflictError, UnavailableError
from server.crud.protocols import ProtocolInvalidError
from server.db.models import Fit, Patient, Protocol
from server.domain.protocols import check, session_arm, session_limits
from server.schemas.protocol import DryRunJoint, DryRunPublic, ProtocolBody

__all__ = [
    "DryRunCache",
    "DryRunner",
    "dry_run_for",
    "fit_body_mass_kg",
    "report_public",
    "support_r1_m",
    "trip_text",
]


class DryRunCache:
    """The newest dry-run reports by (protocol id, fit id, seed); bounded, thread-safe."""

    def __init__(self, max_entries: int = 256) -> None:
        self._max = max_entries
        self._items: OrderedDict[tuple[str, str, int], DryRunReport] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str, int]) -> DryRunReport | None:
        with self._lock:
            return self._items.get(key)

    def put(self, key: tuple[str, str, int], report: DryRunReport) -> None:
        with self._lock:
            self._items[key] = report
            self._items.move_to_end(key)
            while len(self._items) > self._max:
                self._items.popitem(last=False)


def _job(
    protocol: ControllerProtocol,
    limits: SafetyLimits,
    upper_arm_m: float,
    forearm_m: float,
    load: ArmLoad,
    seed: int,
    support_r1_m: float | None = None,
) -> DryRunReport:
    """In the worker: compile and play the protocol."""
    program = compile_protocol(protocol, limits)
    return dry_run(
        program,
        upper_arm_m=upper_arm_m,
        forearm_m=forearm_m,
        load=load,
        limits=limits,
        seed=seed,
        support_r1_m=support_r1_m,
    )


def _init_worker(parent_pid: int) -> None:
    """In the worker: die with the server (a kill -9 of the server must not leave it behind).

    A thread watches the parent pid (``PR_SET_PDEATHSIG`` would fire when the *thread* that
    started the worker ends, which in a thread pool is any time)."""

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(0)
            time.sleep(0.5)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    # Below the server: on a busy CPU the server's threads (the heartbeat) come first.
    with contextlib.suppress(OSError):
        os.nice(10)


def _ready() -> bool:
    """In the worker: imports done (the first submit warms the worker up)."""
    return True


class DryRunner:
    """One worker process for dry-runs, started on first use (or by :meth:`warm`)."""

    def __init__(self, timeout_s: float = 300.0) -> None:
        self._timeout_s = timeout_s
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(os.getpid(),),
                )
            return self._pool

    def warm(self) -> Future[bool]:
        """Start the worker now (its imports take a second or two); done when it is ready."""
        return self._executor().submit(_ready)

    def run(
        self,
        protocol: ControllerProtocol,
        limits: SafetyLimits,
        upper_arm_m: float,
        forearm_m: float,
        load: ArmLoad,
        seed: int,
        support_r1_m: float | None = None,
    ) -> DryRunReport:
        """Dry-run in the worker; a dead worker is replaced and the request refused (503)."""
        try:
            fut = self._executor().submit(
                _job, protocol, limits, upper_arm_m, forearm_m, load, seed, support_r1_m
            )
            return fut.result(timeout=self._timeout_s)
        except BrokenProcessPool:
            with self._lock:
                self._pool = None
            raise UnavailableError("the dry-run worker stopped; try again") from None
        except TimeoutError:
            raise UnavailableError(
                f"the dry-run took longer than {self._timeout_s:g} s; try again"
            ) from None

    def close(self) -> None:
        """Stop the worker."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def dry_run_for(
    protocol: Protocol,
    fit: Fit,
    patient: Patient | None,
    *,
    seed: int = 0,
    runner: DryRunner | None = None,
) -> DryRunReport:
    """Dry-run ``protocol`` with the patient's arm, the fit's lengths and support linkage (its
    ``spring_r1_m``; a fit stored without one gets none) and the session's limits.

    ``runner``: the worker to simulate in (the server's); None runs it in this process.

    Raises
    ------
    UnavailableError
        The worker stopped or timed out.
    ProtocolInvalidError
        The protocol breaks the session's limits (every problem, under ``protocol.body``).
    ConflictError
        The fit cannot give an arm model.
    """
    limits = session_limits(fit.result)
    c = check(ProtocolBody.model_validate(protocol.body), limits)
    if not c.valid or c.protocol is None:
        raise ProtocolInvalidError(c.problems, prefix=("protocol", "body"))
    try:
        arm = session_arm({"body_mass_kg": fit_body_mass_kg(fit, patient)}, fit.result)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConflictError(f"the session's fit cannot give an arm model: {exc}") from exc
    r1 = support_r1_m(fit.result)
    if runner is None:  # in this process (tools, tests of the function itself)
        return _job(c.protocol, limits, arm.upper_arm_m, arm.forearm_m, arm.load, seed, r1)
    return runner.run(c.protocol, limits, arm.upper_arm_m, arm.forearm_m, arm.load, seed, r1)


def support_r1_m(fit_result: dict[str, Any] | None) -> float | None:
    """The fit's spring position of the support linkage, m (None: the fit has none).

    Raises
    ------
    ConflictError
        The stored value is not a number in the linkage's range (0.075-0.158 m).
    """
    raw = (fit_result or {}).get("spring_r1_m")
    if raw is None:
        return None
    try:
        if isinstance(raw, bool):
            raise ValueError(f"support_r1_m {raw!r} is not a number")
        return SupportLinkage(float(raw)).r1_m
    except (TypeError, ValueError) as exc:
        raise ConflictError(f"the session's fit has spring_r1_m {raw!r}: {exc}") from exc


def fit_body_mass_kg(fit: Fit, patient: Patient | None) -> float | None:
    """The body mass the fit was computed with, kg: the one the clinician typed into the fit,
    else the patient's at the time (both resolved into the fit's SI inputs when it was
    recorded), else the patient's now (a fit stored without SI inputs)."""
    stored: dict[str, Any] = fit.inputs if isinstance(fit.inputs, dict) else {}
    places = [stored.get("si"), stored.get("request"), stored]
    for place in places:
        mass = place.get("body_mass_kg") if isinstance(place, dict) else None
        if mass is not None:
            return float(mass)
    return None if patient is None else float(patient.body_mass_kg)


def trip_text(report: DryRunReport) -> str:
    """One line on the predicted trip of ``report`` (which must have one)."""
    trip = report.trip or {}
    where = f" in block '{trip['block']}'" if trip.get("block") else ""
    desc = f": {trip['description']}" if trip.get("description") else ""
    return f"{trip.get('fault', 'a fault')} at {trip.get('time_s', 0.0):.2f} s{where}{desc}"


def report_public(report: DryRunReport) -> DryRunPublic:
    """The API view of a dry-run report (angles in degrees)."""
    deg = math.degrees
    return DryRunPublic(
        completed=report.completed,
        would_trip=report.trip is not None,
        trip=report.trip,
        duration_s=report.duration_s,
        simulated_s=report.simulated_s,
        wall_time_s=report.wall_time_s,
        power_limit_w=report.peak_power_limit_w,
        warnings=report.warnings,
        joints=[
            DryRunJoint(
                joint=j.joint,
                peak_torque_nm=round(j.peak_torque_nm, 3),
                torque_limit_nm=j.torque_limit_nm,
                peak_velocity_deg_s=round(deg(j.peak_velocity_rad_s), 2),
                peak_power_w=round(j.peak_power_w, 2),
                min_angle_deg=round(deg(j.min_angle_rad), 2),
                max_angle_deg=round(deg(j.max_angle_rad), 2),
                rom_use_pct=round(j.rom_use_pct, 1),
                closest_to_limit_deg=round(deg(j.closest_to_limit_rad), 2),
            )
            for j in report.joints
        ],
    )
