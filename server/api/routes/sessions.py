"""Clinical sessions and their events: viewers read; operators open, change and close;
clinicians delete.

A session opens at the station of the server it is opened on; its readiness and state come
from that station (this server's live view for its own, the station's row for another's:
docs/stations.md)."""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Mapping
from typing import Annotated, Any, Literal

from fastapi import Query, Response, status
from pydantic import StringConstraints

from server.api.deps import ClinicianUser, OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router, light_read
from server.core.cursor import MAX_LIMIT, decode_cursor, encode_cursor
from server.core.errors import InvalidError
from server.crud import sessions as crud
from server.schemas.common import NO_CONTROL_CHARS
from server.schemas.session import (
    EventCreate,
    EventPublic,
    EventsPublic,
    Readiness,
    SessionClose,
    SessionCreate,
    SessionPublic,
    SessionsPublic,
    SessionUpdate,
)
from server.services import AppServices

__all__ = ["router"]

router = api_router(prefix="/sessions", tags=["sessions"], responses=responses(AUTH, UNAVAILABLE))
ReasonQuery = Annotated[str, StringConstraints(max_length=1000, pattern=NO_CONTROL_CHARS)]


def _controller_of(kwargs: Mapping[str, Any]) -> crud.ControllerView:
    """What a session's readiness reads besides the database (the read cache's ``vary``)."""
    services: AppServices = kwargs["services"]
    return services.controller_view()


@router.get("", response_model=SessionsPublic, summary="List sessions, newest first")
@light_read(vary=_controller_of)
def list_sessions(
    session: SessionDep,
    services: ServicesDep,
    _: ViewerUser,
    patient_id: Annotated[uuid.UUID | None, Query()] = None,
    status_: Annotated[Literal["open", "closed"] | None, Query(alias="status")] = None,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = 50,
    cursor: Annotated[
        str | None,
        Query(max_length=400, description="the next_cursor of the previous page (keyset)"),
    ] = None,
) -> SessionsPublic:
    if skip and cursor is not None:
        raise InvalidError(
            ("query", "skip"),
            f"skip {skip} cannot be combined with a cursor; allowed: skip (offset pages) or "
            "cursor (keyset pages)",
        )
    after = None
    if cursor is not None:
        created, sid = decode_cursor(cursor, "sessions", (str, str))
        try:
            after = (dt.datetime.fromisoformat(created), sid)
        except ValueError:
            raise InvalidError(
                ("query", "cursor"), f"cursor {cursor[:80]!r} is not a cursor of this list"
            ) from None
    rows, count = crud.list_sessions(
        session=session,
        patient_id=str(patient_id) if patient_id else None,
        status=status_,
        skip=skip,
        limit=limit + 1,
        after=after,
        with_count=cursor is None,
    )
    more = len(rows) > limit
    rows = rows[:limit]
    view = services.controller_views(session)
    return SessionsPublic(
        data=crud.session_publics(session=session, rows=rows, controller=view),
        count=count,
        next_cursor=(
            encode_cursor("sessions", rows[-1].created_at.isoformat(), rows[-1].id)
            if more
            else None
        ),
    )


@router.post(
    "", response_model=SessionPublic, status_code=201, summary="Open a session for a patient"
)
def create_session(
    body: SessionCreate, session: SessionDep, user: OperatorUser, services: ServicesDep
) -> SessionPublic:
    s = crud.create_session(
        session=session,
        key=services.audit_key,
        actor=user,
        patient_id=str(body.patient_id),
        station=services.settings.station,
        notes=body.notes,
    )
    session.commit()
    return crud.session_public(
        session=session, clinical=s, controller=services.controller_views(session)
    )


@router.get(
    "/{session_id}", response_model=SessionPublic, responses=NOT_FOUND, summary="One session"
)
@light_read(vary=_controller_of)
def get_session(
    session_id: uuid.UUID, session: SessionDep, services: ServicesDep, _: ViewerUser
) -> SessionPublic:
    s = crud.get_session(session=session, session_id=str(session_id))
    return crud.session_public(
        session=session, clinical=s, controller=services.controller_views(session)
    )


@router.get(
    "/{session_id}/readiness",
    response_model=Readiness,
    responses=NOT_FOUND,
    summary="Whether trials may start (fit recorded, don complete, no latched fault)",
)
@light_read(vary=_controller_of)
def get_readiness(
    session_id: uuid.UUID, session: SessionDep, services: ServicesDep, _: ViewerUser
) -> Readiness:
    s = crud.get_session(session=session, session_id=str(session_id))
    return crud.readiness(
        session=session, clinical=s, controller=services.controller_views(session)
    )


@router.patch(
    "/{session_id}",
    response_model=SessionPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Change notes or operator of an open session",
)
def update_session(
    session_id: uuid.UUID,
    body: SessionUpdate,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> SessionPublic:
    s = crud.get_session(session=session, session_id=str(session_id))
    crud.update_session(
        session=session,
        key=services.audit_key,
        actor=user,
        clinical=s,
        notes=body.notes,
        operator_id=str(body.operator_id) if body.operator_id else None,
    )
    session.commit()
    return crud.session_public(
        session=session, clinical=s, controller=services.controller_views(session)
    )


@router.post(
    "/{session_id}/close",
    response_model=SessionPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Close a session (a reason is needed if the patient was not doffed)",
)
def close_session(
    session_id: uuid.UUID,
    body: SessionClose,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> SessionPublic:
    s = crud.get_session(session=session, session_id=str(session_id))
    crud.close_session(
        session=session, key=services.audit_key, actor=user, clinical=s, reason=body.reason
    )
    session.commit()
    services.anchor_audit("session.close")  # the head, with this close, outside the database
    return crud.session_public(
        session=session, clinical=s, controller=services.controller_views(session)
    )


@router.delete(
    "/{session_id}",
    status_code=204,
    responses=NOT_FOUND,
    summary="Delete a session with its fits, checklists and events",
)
def delete_session(
    session_id: uuid.UUID,
    session: SessionDep,
    user: ClinicianUser,
    services: ServicesDep,
    reason: Annotated[ReasonQuery | None, Query(description="why (audited)")] = None,
) -> Response:
    s = crud.get_session(session=session, session_id=str(session_id))
    crud.delete_session(
        session=session, key=services.audit_key, actor=user, clinical=s, reason=reason
    )
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{session_id}/events",
    response_model=EventsPublic,
    responses=NOT_FOUND,
    summary="A session's events",
)
@light_read
def list_events(
    session_id: uuid.UUID,
    session: SessionDep,
    _: ViewerUser,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> EventsPublic:
    s = crud.get_session(session=session, session_id=str(session_id))
    rows, count = crud.list_events(session=session, clinical=s, skip=skip, limit=limit)
    return EventsPublic(data=[crud.event_public(e) for e in rows], count=count)


@router.post(
    "/{session_id}/events",
    response_model=EventPublic,
    status_code=201,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Add a note to a session",
)
def add_event(
    session_id: uuid.UUID,
    body: EventCreate,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> EventPublic:
    s = crud.get_session(session=session, session_id=str(session_id))
    ev = crud.add_note(
        session=session,
        key=services.audit_key,
        clinical=s,
        kind=body.kind,
        user=user,
        text=body.text,
    )
    session.commit()
    return crud.event_public(ev)
