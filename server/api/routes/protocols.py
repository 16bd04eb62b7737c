"""Perturbation protocols: viewers read; operators create, edit (a run version makes a new
version), validate and dry-run them."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import Query, Response

from server.api.deps import OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, invalid, responses
from server.api.routing import api_router
from server.crud import protocols as crud
from server.schemas.protocol import (
    DryRunPublic,
    DryRunRequest,
    ProtocolBody,
    ProtocolPublic,
    ProtocolsPublic,
    ValidationPublic,
)
from server.trials.dryruns import report_public

__all__ = ["router"]

router = api_router(prefix="/protocols", tags=["protocols"], responses=responses(AUTH, UNAVAILABLE))

_INVALID = invalid("The protocol has problems: every one, with field, value and allowed range")


@router.get("", response_model=ProtocolsPublic, summary="List protocol versions")
def list_protocols(
    session: SessionDep,
    _: ViewerUser,
    name: Annotated[str | None, Query(max_length=100)] = None,
    latest: Annotated[bool, Query(description="only the newest version of each name")] = False,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> ProtocolsPublic:
    rows, count = crud.list_protocols(
        session=session, name=name, latest_only=latest, skip=skip, limit=limit
    )
    return ProtocolsPublic(data=[crud.protocol_public(p) for p in rows], count=count)


@router.post(
    "",
    response_model=ProtocolPublic,
    status_code=201,
    responses=_INVALID,
    summary="Store a protocol (version 1, or the next version of an existing name)",
)
def create_protocol(
    body: ProtocolBody, session: SessionDep, user: OperatorUser, services: ServicesDep
) -> ProtocolPublic:
    p = crud.create_protocol(session=session, key=services.audit_key, actor=user, body=body)
    session.commit()
    return crud.protocol_public(p)


@router.post(
    "/validate",
    response_model=ValidationPublic,
    responses=responses(NOT_FOUND, CONFLICT, _INVALID),
    summary="Check a protocol against the device, or a session's patient limits",
)
def validate_protocol(
    body: ProtocolBody,
    session: SessionDep,
    _: OperatorUser,
    session_id: Annotated[
        uuid.UUID | None, Query(description="check against this session's fitted limits")
    ] = None,
) -> ValidationPublic:
    return crud.validate_protocol(
        session=session, body=body, session_id=None if session_id is None else str(session_id)
    )


@router.get(
    "/{protocol_id:uuid}", response_model=ProtocolPublic, responses=NOT_FOUND, summary="One version"
)
def get_protocol(protocol_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> ProtocolPublic:
    return crud.protocol_public(crud.get_protocol(session=session, protocol_id=str(protocol_id)))


@router.put(
    "/{protocol_id:uuid}",
    response_model=ProtocolPublic,
    responses=responses(
        NOT_FOUND,
        _INVALID,
        {201: {"model": ProtocolPublic, "description": "stored as a new version"}},
    ),
    summary="Edit a version (in place if it has never run, else as a new version: 201)",
)
def update_protocol(
    protocol_id: uuid.UUID,
    body: ProtocolBody,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
    response: Response,
) -> ProtocolPublic:
    p = crud.get_protocol(session=session, protocol_id=str(protocol_id))
    stored, new = crud.update_protocol(
        session=session, key=services.audit_key, actor=user, protocol=p, body=body
    )
    session.commit()
    if new:
        response.status_code = 201
    return crud.protocol_public(stored)


@router.post(
    "/{protocol_id:uuid}/dry-run",
    response_model=DryRunPublic,
    responses=responses(NOT_FOUND, CONFLICT, _INVALID),
    summary="Play the protocol in the simulator with a session's patient arm, fit and limits",
)
def dry_run_protocol(
    protocol_id: uuid.UUID,
    body: DryRunRequest,
    session: SessionDep,
    _: OperatorUser,
    services: ServicesDep,
) -> DryRunPublic:
    report = services.dry_run(
        session, protocol_id=str(protocol_id), session_id=str(body.session_id), seed=body.seed
    )
    return report_public(report)
