"""Perturbation protocols: viewers read and preview; operators create, edit (a run version
makes a new version), validate and dry-run them."""

from __future__ import annotations

import uuid
from typing import Annotated

import numpy as np
from fastapi import Query, Response

from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.protocols.protocol import compile_protocol
from server.api.deps import OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, invalid, responses
from server.api.routing import api_router
from server.crud import protocols as crud
from server.domain.protocols import check
from server.schemas.protocol import (
    DryRunPublic,
    DryRunRequest,
    ProtocolBody,
    ProtocolPreviewJoint,
    ProtocolPreviewPublic,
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


MAX_PREVIEW_POINTS = 2000


def _spans(n: int, max_points: int) -> np.ndarray:
    """Start indices of at most ``max_points // 2`` spans covering ``n`` samples (and ``n``)."""
    count = max(1, min(n, max_points // 2))
    return np.unique(np.linspace(0, n, count + 1).round().astype(int))


def _min_max(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """For each span, its smallest then its largest value (so peaks survive)."""
    lo = np.minimum.reduceat(values, edges[:-1])
    hi = np.maximum.reduceat(values, edges[:-1])
    return np.column_stack([lo, hi]).ravel()


@router.post(
    "/preview",
    response_model=ProtocolPreviewPublic,
    responses=_INVALID,
    summary="The reference angle and torque per joint a protocol would play (nothing stored)",
)
def preview_protocol(body: ProtocolBody, _: ViewerUser) -> ProtocolPreviewPublic:
    c = check(body)
    if c.protocol is None:
        raise crud.ProtocolInvalidError(c.problems)
    program = compile_protocol(c.protocol)
    n = program.n_samples
    edges = _spans(n, MAX_PREVIEW_POINTS)
    starts, ends = edges[:-1], edges[1:]
    # the two points of a span sit at its first quarter and third quarter
    t = np.column_stack([starts + (ends - starts) * 0.25, starts + (ends - starts) * 0.75])
    t_s = (t.ravel() * DT_S).round(4)
    joints = [
        ProtocolPreviewJoint(
            joint=f"q{j + 1}",
            angle_deg=np.degrees(_min_max(program.ref_angle_rad[:, j], edges)).round(4).tolist(),
            torque_nm=_min_max(program.ref_torque_nm[:, j], edges).round(4).tolist(),
            torque_limit_nm=MAX_TORQUE_NM,
            rom_min_deg=round(float(np.degrees(ROM_MIN_RAD[j])), 4),
            rom_max_deg=round(float(np.degrees(ROM_MAX_RAD[j])), 4),
        )
        for j in range(N_JOINTS)
    ]
    return ProtocolPreviewPublic(
        kind=c.kind,  # type: ignore[arg-type]
        duration_s=program.duration_s,
        sample_rate_hz=1.0 / DT_S,
        points=len(t_s),
        t_s=t_s.tolist(),
        joints=joints,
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
