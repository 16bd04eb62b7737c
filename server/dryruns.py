"""Dry-runs of a protocol version for a session's patient, and the cache the trial gate uses.

:func:`dry_run_for` plays a stored protocol version in the offline simulator with the patient's
arm (Winter's table from body mass and the fitted segment lengths), at the fitted lengths and
under the session's limits (:mod:`controller.dryrun`). The outcome is kept in a
:class:`DryRunCache` keyed by (protocol version, fit): a trial of that protocol in a session
with that fit starts only if its dry-run completes without a predicted trip, and a dry-run the
operator already asked for is not run again.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import Any

from controller.dryrun import DryRunReport, dry_run
from controller.protocol import compile_protocol
from server.core.errors import ConflictError
from server.crud.protocols import ProtocolInvalidError
from server.db.models import Fit, Patient, Protocol
from server.domain.protocols import check, session_arm, session_limits
from server.schemas.protocol import DryRunJoint, DryRunPublic, ProtocolBody

__all__ = ["DryRunCache", "dry_run_for", "report_public", "trip_text"]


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


def dry_run_for(
    protocol: Protocol, fit: Fit, patient: Patient | None, *, seed: int = 0
) -> DryRunReport:
    """Dry-run ``protocol`` with the patient's arm, the fit's lengths and the session's limits.

    Raises
    ------
    ProtocolInvalidError
        The protocol breaks the session's limits (every problem, under ``protocol.body``).
    ConflictError
        The fit cannot give an arm model.
    """
    inputs: dict[str, Any] = dict(fit.inputs)
    if inputs.get("body_mass_kg") is None and patient is not None:
        inputs["body_mass_kg"] = patient.body_mass_kg
    limits = session_limits(fit.result)
    c = check(ProtocolBody.model_validate(protocol.body), limits)
    if not c.valid or c.protocol is None:
        raise ProtocolInvalidError(c.problems, prefix=("protocol", "body"))
    try:
        arm = session_arm(inputs, fit.result)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConflictError(f"the session's fit cannot give an arm model: {exc}") from exc
    program = compile_protocol(c.protocol, limits)
    return dry_run(
        program,
        upper_arm_m=arm.upper_arm_m,
        forearm_m=arm.forearm_m,
        load=arm.load,
        limits=limits,
        seed=seed,
    )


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
