"""Clinical sessions: open, change, close, delete, list; events; readiness for trials.

A session may run trials when (1) a fit is recorded, (2) the newest don checklist is complete
and no doff checklist was started after it, and (3) the controller is connected with no latched
fault (state not FAULT or ESTOP). :func:`readiness` says which of these block.

The controller is the one of the station that owns the session (``sessions.station``): the
caller passes a :class:`ControllerView` or a function giving the view of a station by name
(the server's live view for its own station, the ``stations`` row for another,
server/crud/stations.py; docs/stations.md). A station whose state cannot be known blocks with
that reason.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy import delete, func, select, tuple_
from sqlalchemy.orm import Session

from server.core.errors import ConflictError, InvalidError, NotFoundError
from server.core.roles import Role
from server.db.models import (
    UNFINISHED,
    Checklist,
    ChecklistStep,
    ClinicalSession,
    Fit,
    Patient,
    SessionCount,
    SessionEvent,
    SessionStatus,
    Trial,
    User,
    utcnow,
)
from server.domain import audit
from server.schemas.session import EventPublic, Readiness, SessionPublic

__all__ = [
    "ControllerView",
    "ControllerViews",
    "add_event",
    "add_note",
    "close_session",
    "create_session",
    "delete_session",
    "event_public",
    "get_session",
    "list_events",
    "list_sessions",
    "readiness",
    "require_open",
    "session_public",
    "session_publics",
    "update_session",
]


@dataclass(frozen=True)
class ControllerView:
    """What readiness needs to know about the controller of a station.

    ``station``: whose (None: this server's, unnamed); ``remote``: read from the station's
    row, written by its own server, not seen live here; ``cannot_know_why``: set when the
    state cannot be known (the station's server is offline), then it blocks with this text."""

    connected: bool
    latched_fault: bool
    station: str | None = None
    remote: bool = False
    cannot_know_why: str | None = None
    safety_state: str | None = None
    faults: tuple[str, ...] = ()

    @classmethod
    def unknown(cls) -> ControllerView:
        """No controller information (not connected)."""
        return cls(connected=False, latched_fault=False)

    @classmethod
    def cannot_know(cls, station: str, why: str) -> ControllerView:
        """Station ``station``'s state cannot be known (``why``, in words)."""
        return cls(
            connected=False, latched_fault=False, station=station, remote=True, cannot_know_why=why
        )

    def blocking(self) -> str | None:
        """What of the controller blocks a trial, in words (None: nothing)."""
        at = f" at station {self.station}" if self.remote and self.station else ""
        if self.cannot_know_why is not None:
            return self.cannot_know_why
        if not self.connected:
            return "controller not connected" + at
        if self.latched_fault:
            detail = ", ".join(self.faults) or self.safety_state or ""
            return "controller fault latched" + at + (f" ({detail})" if at and detail else "")
        return None


#: A view for every session, or a function giving the view of the station a session is at.
ControllerViews = ControllerView | Callable[[str], ControllerView]


def _view_for(controller: ControllerViews, station: str) -> ControllerView:
    return controller if isinstance(controller, ControllerView) else controller(station)


def _snapshot(s: ClinicalSession) -> dict[str, Any]:
    return {
        "id": s.id,
        "patient_id": s.patient_id,
        "operator_id": s.operator_id,
        "station": s.station,
        "status": s.status,
        "notes": s.notes,
    }


def get_session(*, session: Session, session_id: str) -> ClinicalSession:
    """The clinical session with ``session_id``; :class:`NotFoundError` otherwise."""
    s = session.get(ClinicalSession, session_id)
    if s is None:
        raise NotFoundError(f"session {session_id} not found")
    return s


def require_open(s: ClinicalSession) -> ClinicalSession:
    """``s`` if it is open; :class:`ConflictError` if it is closed."""
    if s.status != SessionStatus.OPEN:
        raise ConflictError(f"session {s.id} is closed; no more changes")
    return s


def add_event(
    *,
    session: Session,
    clinical: ClinicalSession,
    kind: str,
    user: User | None,
    detail: dict[str, Any],
) -> SessionEvent:
    """Append an event to a session's log."""
    ev = SessionEvent(
        session_id=clinical.id,
        kind=kind,
        user_id=user.id if user else None,
        detail=detail,
        ts=utcnow(),
    )
    session.add(ev)
    session.flush()
    return ev


def add_note(
    *, session: Session, key: bytes, clinical: ClinicalSession, kind: str, user: User, text: str
) -> SessionEvent:
    """Add an operator's note to an open session's log (audited as ``session.note``)."""
    require_open(clinical)
    ev = add_event(session=session, clinical=clinical, kind=kind, user=user, detail={"text": text})
    audit.append(
        session=session,
        key=key,
        user=user,
        action="session.note",
        target_type="session",
        target_id=clinical.id,
        after={"event_id": ev.id, "text": text},
    )
    return ev


def event_public(ev: SessionEvent) -> EventPublic:
    """The API view of an event."""
    return EventPublic.model_validate(ev)


def list_events(
    *, session: Session, clinical: ClinicalSession, skip: int = 0, limit: int = 100
) -> tuple[list[SessionEvent], int]:
    """A session's events, oldest first."""
    cond = SessionEvent.session_id == clinical.id
    count = session.execute(select(func.count()).select_from(SessionEvent).where(cond)).scalar_one()
    rows = session.execute(
        select(SessionEvent)
        .where(cond)
        .order_by(SessionEvent.ts, SessionEvent.id)
        .offset(skip)
        .limit(limit)
    ).scalars()
    return list(rows), int(count)


def _check_operator(session: Session, operator_id: str) -> User:
    user = session.get(User, operator_id)
    if user is None or not user.is_active or Role.parse(user.role) < Role.OPERATOR:
        raise InvalidError(
            ("body", "operator_id"),
            f"operator_id {operator_id} is not an active user with the operator role or higher",
        )
    return user


def create_session(
    *, session: Session, key: bytes, actor: User, patient_id: str, station: str, notes: str
) -> ClinicalSession:
    """Open a session for a patient (audited as ``session.create``)."""
    if session.get(Patient, patient_id) is None:
        raise InvalidError(
            ("body", "patient_id"), f"patient_id {patient_id} is not a known patient"
        )
    s = ClinicalSession(
        patient_id=patient_id,
        operator_id=actor.id,
        station=station,
        status=SessionStatus.OPEN,
        notes=notes,
    )
    session.add(s)
    session.flush()
    add_event(session=session, clinical=s, kind="session_opened", user=actor, detail={})
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="session.create",
        target_type="session",
        target_id=s.id,
        after=_snapshot(s),
    )
    return s


def update_session(
    *,
    session: Session,
    key: bytes,
    actor: User,
    clinical: ClinicalSession,
    notes: str | None,
    operator_id: str | None,
) -> ClinicalSession:
    """Change notes or operator of an open session (audited as ``session.update``)."""
    require_open(clinical)
    before = _snapshot(clinical)
    if operator_id is not None:
        clinical.operator_id = _check_operator(session, operator_id).id
    if notes is not None:
        clinical.notes = notes
    if _snapshot(clinical) != before:
        clinical.updated_at = utcnow()
        session.flush()
        audit.append(
            session=session,
            key=key,
            user=actor,
            action="session.update",
            target_type="session",
            target_id=clinical.id,
            before=before,
            after=_snapshot(clinical),
        )
    return clinical


def _latest_checklist(session: Session, clinical: ClinicalSession, kind: str) -> Checklist | None:
    return session.execute(
        select(Checklist)
        .where(Checklist.session_id == clinical.id, Checklist.kind == kind)
        .order_by(Checklist.started_at.desc(), Checklist.id)
        .limit(1)
    ).scalar_one_or_none()


def close_session(
    *, session: Session, key: bytes, actor: User, clinical: ClinicalSession, reason: str | None
) -> ClinicalSession:
    """Close a session. Without a complete doff checklist after the last don, a reason is
    required (audited as ``session.close``). Refused while a trial of the session runs."""
    require_open(clinical)
    _refuse_if_trials(session, clinical, running_only=True, doing="closed")
    don = _latest_checklist(session, clinical, "don")
    doff = _latest_checklist(session, clinical, "doff")
    doffed = doff is not None and doff.completed_at is not None
    if don is not None and not doffed and not reason:
        raise InvalidError(
            ("body", "reason"),
            "no reason given: the patient was strapped in and the doff checklist is not "
            "complete; allowed: a reason of 1 to 4000 characters, or the doff checklist first",
        )
    before = _snapshot(clinical)
    now = utcnow()
    clinical.status, clinical.closed_at, clinical.updated_at = SessionStatus.CLOSED, now, now
    session.flush()
    add_event(
        session=session,
        clinical=clinical,
        kind="session_closed",
        user=actor,
        detail={"doff_complete": doffed, "reason": reason},
    )
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="session.close",
        target_type="session",
        target_id=clinical.id,
        before=before,
        after=_snapshot(clinical),
        reason=reason,
    )
    return clinical


def _refuse_if_trials(
    session: Session, clinical: ClinicalSession, *, running_only: bool, doing: str
) -> None:
    cond = Trial.session_id == clinical.id
    if running_only:
        cond = cond & Trial.status.in_(UNFINISHED)
    n = session.execute(select(func.count()).select_from(Trial).where(cond)).scalar_one()
    if n:
        what = (
            "a trial is running in it; abort or finish it first"
            if running_only
            else (
                f"it has {n} trial(s) with recordings, which are kept; allowed: deleting a session "
                "without trials"
            )
        )
        raise ConflictError(f"session {clinical.id} cannot be {doing}: {what}")


def delete_session(
    *, session: Session, key: bytes, actor: User, clinical: ClinicalSession, reason: str | None
) -> None:
    """Delete a session with its fits, checklists and events (audited as ``session.delete``).

    A session with trials is refused: their recordings are measurement data (export the
    session; it stays in the record)."""
    _refuse_if_trials(session, clinical, running_only=False, doing="deleted")
    before = _snapshot(clinical)
    before["fits"] = session.execute(
        select(func.count()).select_from(Fit).where(Fit.session_id == clinical.id)
    ).scalar_one()
    # Delete the children explicitly, steps before their checklists: the models have no
    # relationships for the unit of work to order the deletes by, and a checklist deleted first
    # would take its steps with it by the foreign key's cascade (so the steps' own DELETE would
    # match nothing). One statement per table, in the foreign keys' order, on both databases.
    checklist_ids = select(Checklist.id).where(Checklist.session_id == clinical.id)
    session.execute(
        delete(ChecklistStep)
        .where(ChecklistStep.checklist_id.in_(checklist_ids))
        .execution_options(synchronize_session="fetch")
    )
    for model in (Checklist, Fit, SessionEvent):
        session.execute(
            delete(model)
            .where(model.session_id == clinical.id)
            .execution_options(synchronize_session="fetch")
        )
    session.delete(clinical)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="session.delete",
        target_type="session",
        target_id=before["id"],
        before=before,
        reason=reason,
    )


class _ChecklistTimes(Protocol):
    """What readiness needs of a checklist: a row of :func:`_checklist_times` or a Checklist."""

    @property
    def id(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def started_at(self) -> dt.datetime: ...
    @property
    def completed_at(self) -> dt.datetime | None: ...


def _checklist_times(session: Session, session_ids: list[str]) -> dict[str, list[_ChecklistTimes]]:
    """The checklists of these sessions, as the four columns readiness reads (no ORM objects)."""
    out: dict[str, list[_ChecklistTimes]] = {}
    rows = session.execute(
        select(
            Checklist.session_id,
            Checklist.id,
            Checklist.kind,
            Checklist.started_at,
            Checklist.completed_at,
        ).where(Checklist.session_id.in_(session_ids))
    ).all()
    for row in rows:
        out.setdefault(row.session_id, []).append(row)
    return out


def _latest(cls: Sequence[_ChecklistTimes], kind: str) -> _ChecklistTimes | None:
    """The newest checklist of ``kind`` (ties: the smallest id), as ``_latest_checklist``."""
    of_kind = [c for c in cls if c.kind == kind]
    if not of_kind:
        return None
    newest = max(c.started_at for c in of_kind)
    return min((c for c in of_kind if c.started_at == newest), key=lambda c: c.id)


def _readiness(
    status: str, fit: bool, checklists: Sequence[_ChecklistTimes], controller: ControllerView
) -> Readiness:
    don, doff = _latest(checklists, "don"), _latest(checklists, "doff")
    don_ok = (
        don is not None
        and don.completed_at is not None
        and (doff is None or doff.started_at < don.completed_at)
    )
    blocking = []
    if status != SessionStatus.OPEN:
        blocking.append("session closed")
    if not fit:
        blocking.append("no fit recorded")
    if not don_ok:
        blocking.append("don checklist not complete")
    held = controller.blocking()
    if held is not None:
        blocking.append(held)
    return Readiness(
        fit_recorded=fit,
        don_complete=don_ok,
        controller_connected=controller.connected,
        no_latched_fault=controller.connected and not controller.latched_fault,
        ready=not blocking,
        blocking=blocking,
        station=controller.station,
        controller_source=(
            "unknown"
            if controller.cannot_know_why is not None
            else ("station_row" if controller.remote else "live")
        ),
    )


def readiness(
    *, session: Session, clinical: ClinicalSession, controller: ControllerViews
) -> Readiness:
    """Whether trials may start in this session, and what blocks them (the controller: the
    one of the session's station, see the module doc)."""
    fit = (
        session.execute(select(Fit.id).where(Fit.session_id == clinical.id).limit(1)).first()
        is not None
    )
    cls = _checklist_times(session, [clinical.id]).get(clinical.id, [])
    return _readiness(clinical.status, fit, cls, _view_for(controller, clinical.station))


def session_publics(
    *, session: Session, rows: list[ClinicalSession], controller: ControllerViews
) -> list[SessionPublic]:
    """The API views of several sessions, with two queries whatever their number."""
    if not rows:
        return []
    ids = [r.id for r in rows]
    fitted = select(Fit.id).where(Fit.session_id == ClinicalSession.id).exists()
    facts = {
        sid: (code, name, bool(has_fit))
        for sid, code, name, has_fit in session.execute(
            select(ClinicalSession.id, Patient.code, User.username, fitted)
            .join(Patient, Patient.id == ClinicalSession.patient_id)
            .join(User, User.id == ClinicalSession.operator_id)
            .where(ClinicalSession.id.in_(ids))
        ).all()
    }
    by_session = _checklist_times(session, ids)
    out = []
    for c in rows:
        code, name, has_fit = facts[c.id]
        view = _view_for(controller, c.station)
        ready = _readiness(c.status, has_fit, by_session.get(c.id, []), view)
        state = (
            "closed"
            if c.status != SessionStatus.OPEN
            else ("ready" if ready.ready else ready.blocking[0])
        )
        out.append(
            SessionPublic(
                id=c.id,
                patient_id=c.patient_id,
                patient_code=code,
                operator_id=c.operator_id,
                operator_username=name,
                station=c.station,
                status=SessionStatus(c.status),
                state=state,
                readiness=ready,
                notes=c.notes,
                created_at=c.created_at,
                updated_at=c.updated_at,
                closed_at=c.closed_at,
            )
        )
    return out


def session_public(
    *, session: Session, clinical: ClinicalSession, controller: ControllerViews
) -> SessionPublic:
    """The API view of a session with its readiness."""
    return session_publics(session=session, rows=[clinical], controller=controller)[0]


def list_sessions(
    *,
    session: Session,
    patient_id: str | None = None,
    status: str | None = None,
    skip: int = 0,
    limit: int = 50,
    after: tuple[dt.datetime, str] | None = None,
    with_count: bool = True,
) -> tuple[list[ClinicalSession], int]:
    """Sessions, newest first (then by id, descending), optionally of one patient and/or status,
    and how many match in all (-1 without ``with_count``: a cursor page does not count again).

    ``after`` (keyset pagination): the ``(created_at, id)`` of the previous page's last row;
    the page is the rows after it in this order (one range scan of the indexes of 0007)."""
    conds = []
    if patient_id is not None:
        conds.append(ClinicalSession.patient_id == patient_id)
    if status is not None:
        conds.append(ClinicalSession.status == status)
    if not with_count:
        count = -1
    elif patient_id is None:  # the triggers' counts (0009): no scan of the whole table
        q = select(func.coalesce(func.sum(SessionCount.n), 0))
        if status is not None:
            q = q.where(SessionCount.status == status)
        count = session.execute(q).scalar_one()
    else:  # one patient's sessions: a short range of an index
        count = session.execute(
            select(func.count()).select_from(ClinicalSession).where(*conds)
        ).scalar_one()
    if after is not None:
        conds.append(tuple_(ClinicalSession.created_at, ClinicalSession.id) < after)
    rows = session.execute(
        select(ClinicalSession)
        .where(*conds)
        .order_by(ClinicalSession.created_at.desc(), ClinicalSession.id.desc())
        .offset(skip)
        .limit(limit)
    ).scalars()
    return list(rows), int(count)
