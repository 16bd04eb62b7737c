"""Stations as stored: a server registers its station and refreshes it; the others read it.

Each ``limpact serve`` writes its station's row (:class:`server.db.models.Station`) when it
starts (:func:`register`, with a ``server_id`` made for that start) and about once a second
while it runs (:func:`refresh`: liveness, the controller's state as it sees it, the trial and
session it runs). Another server reads the row for what it cannot see itself: a session's
readiness at the station that owns it (:func:`controller_view_of`: never "ready" from a row
older than :data:`FRESH_WITHIN_S`) and the overview (:func:`station_publics`).
Times are the servers' clocks (UTC; the hosts of one installation keep NTP time).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.crud.sessions import ControllerView
from server.db.models import ClinicalSession, Patient, SessionStatus, Station, utcnow
from server.schemas.station import StationPublic

__all__ = [
    "FRESH_WITHIN_S",
    "StationReport",
    "controller_view_of",
    "mark_stopped",
    "newest_open_session",
    "refresh",
    "register",
    "station_publics",
]

#: A station whose server has not refreshed its row for longer than this is offline, s.
FRESH_WITHIN_S = 5.0


@dataclass(frozen=True)
class StationReport:
    """What a running server reports of its station in each refresh."""

    controller_alive: bool
    safety_state: str | None
    mode: str | None
    latched_fault: bool
    faults: tuple[str, ...]
    session_id: str | None
    trial_id: str | None
    operator_username: str | None


def register(
    *,
    session: Session,
    name: str,
    server_id: str,
    host: str,
    pid: int,
    backend: str,
    now: dt.datetime | None = None,
) -> Station | None:
    """Write the station's row for a server that starts (its new ``server_id``); return a
    copy of the row as it was before (None: a new station), so the caller can warn when
    another server still refreshed it (one station name used twice)."""
    now = now or utcnow()
    row = session.get(Station, name)
    before = None
    if row is None:
        row = Station(name=name)
        session.add(row)
    else:
        before = Station(
            name=row.name,
            server_id=row.server_id,
            host=row.host,
            pid=row.pid,
            last_seen_at=row.last_seen_at,
            stopped_at=row.stopped_at,
        )
    row.server_id, row.host, row.pid, row.backend = server_id, host[:255], pid, backend
    row.started_at = row.last_seen_at = now
    row.stopped_at = None
    row.controller_alive, row.latched_fault = False, False
    row.safety_state = row.mode = None
    row.faults = ""
    row.session_id = row.trial_id = row.operator_username = None
    session.flush()
    return before


def refresh(
    *, session: Session, name: str, server_id: str, report: StationReport, now: dt.datetime
) -> bool:
    """Refresh the row of this server's station; False (nothing written) if another server
    has registered the station name since (it is that server's now)."""
    row = session.get(Station, name)
    if row is None or row.server_id != server_id:
        return False
    row.last_seen_at = now
    row.controller_alive = report.controller_alive
    row.safety_state = report.safety_state
    row.mode = report.mode
    row.latched_fault = report.latched_fault
    row.faults = ", ".join(report.faults)[:500]
    row.session_id, row.trial_id = report.session_id, report.trial_id
    row.operator_username = report.operator_username
    session.flush()
    return True


def mark_stopped(*, session: Session, name: str, server_id: str) -> None:
    """Note a clean stop of this server (the station is offline at once)."""
    row = session.get(Station, name)
    if row is not None and row.server_id == server_id:
        now = utcnow()
        row.stopped_at = row.last_seen_at = now
        row.controller_alive = False
        row.trial_id = None
        session.flush()


def newest_open_session(*, session: Session, station: str) -> tuple[str, str] | None:
    """The newest session open at ``station``: its id and its operator's user name."""
    from server.db.models import User

    got = session.execute(
        select(ClinicalSession.id, User.username)
        .join(User, User.id == ClinicalSession.operator_id)
        .where(ClinicalSession.station == station, ClinicalSession.status == SessionStatus.OPEN)
        .order_by(ClinicalSession.created_at.desc(), ClinicalSession.id)
        .limit(1)
    ).first()
    return None if got is None else (str(got[0]), str(got[1]))


def _age_s(row: Station, now: dt.datetime) -> float:
    return max(0.0, (now - row.last_seen_at).total_seconds())


def _online(row: Station, now: dt.datetime) -> bool:
    return row.stopped_at is None and _age_s(row, now) <= FRESH_WITHIN_S


def controller_view_of(
    *, session: Session, station: str, now: dt.datetime | None = None
) -> ControllerView:
    """Station ``station``'s controller as its own server last reported it, for a session's
    readiness on another server; "cannot be known" when no server of it is online."""
    now = now or utcnow()
    row = session.get(Station, station)
    if row is None:
        return ControllerView.cannot_know(
            station, f"station {station}'s state cannot be known (no server of it has run)"
        )
    if not _online(row, now):
        why = (
            f"station {station}'s state cannot be known (its server stopped "
            f"{_age_s(row, now):.0f} s ago)"
            if row.stopped_at is not None
            else f"station {station}'s state cannot be known (its server was last seen "
            f"{_age_s(row, now):.0f} s ago)"
        )
        return ControllerView.cannot_know(station, why)
    faults = tuple(f for f in row.faults.split(", ") if f)
    return ControllerView(
        connected=row.controller_alive,
        latched_fault=row.latched_fault,
        station=station,
        remote=True,
        safety_state=row.safety_state,
        faults=faults,
    )


def station_publics(
    *, session: Session, this_station: str, now: dt.datetime | None = None
) -> list[StationPublic]:
    """Every station, by name, with its state (online/offline) and the patient code of the
    session it runs."""
    now = now or utcnow()
    rows = list(session.execute(select(Station).order_by(Station.name)).scalars())
    sids = [r.session_id for r in rows if r.session_id]
    codes: dict[str, str] = {}
    if sids:
        codes = {
            str(sid): str(code)
            for sid, code in session.execute(
                select(ClinicalSession.id, Patient.code)
                .join(Patient, Patient.id == ClinicalSession.patient_id)
                .where(ClinicalSession.id.in_(sids))
            ).all()
        }
    out = []
    for r in rows:
        online = _online(r, now)
        out.append(
            StationPublic(
                name=r.name,
                state="online" if online else "offline",
                this_server=r.name == this_station,
                server_id=r.server_id,
                host=r.host,
                pid=r.pid,
                backend=r.backend,
                started_at=r.started_at,
                last_seen_at=r.last_seen_at,
                last_seen_age_s=round(_age_s(r, now), 1),
                stopped_at=r.stopped_at,
                controller_alive=r.controller_alive and online,
                safety_state=r.safety_state,
                mode=r.mode,
                latched_fault=r.latched_fault,
                faults=[f for f in r.faults.split(", ") if f],
                session_id=r.session_id,
                patient_code=codes.get(r.session_id) if r.session_id else None,
                trial_id=r.trial_id if online else None,
                operator_username=r.operator_username,
            )
        )
    return out
