"""Perturbation protocols: viewers read; operators create, edit (a run version makes a new
version), validate and dry-run them."""

from __future__ import annotations

import math
import uuid
from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from server.api.deps import OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.core.errors import ConflictError, NotFoundError
from server.crud import fits as fits_crud
from server.crud import protocols as crud
from server.crud import sessions as sessions_crud
from server.crud.protocols import ProtocolInvalidError
from server.db.models import ClinicalSession, Fit, Patient
from server.domain.protocols import check, session_arm, session_limits
from server.schemas.protocol import (
    DryRunJoint,
    DryRunPublic,
    DryRunRequest,
    ProtocolBody,
    ProtocolPublic,
    ProtocolsPublic,
    ValidationPublic,
)

__all__ = ["router"]

router = APIRouter(prefix="/protocols", tags=["protocols"], responses=responses(AUTH, UNAVAILABLE))

_INVALID: dict[int | str, dict[str, Any]] = {
    422: {
        "description": "The protocol has problems: every one, with field, value and allowed range"
    }
}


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


def _limits_of_session(session: SessionDep, session_id: uuid.UUID | None) -> tuple[object, str]:
    if session_id is None:
        return None, "device"
    clinical = sessions_crud.get_session(session=session, session_id=str(session_id))
    fit = _fit_of(session, clinical)
    return session_limits(fit.result), f"session {clinical.id}"


def _fit_of(session: SessionDep, clinical: ClinicalSession) -> Fit:
    try:
        return fits_crud.latest_fit(session=session, clinical=clinical)
    except NotFoundError:
        raise ConflictError(
            f"session {clinical.id} has no fit recorded; record the fit first (its joint "
            "limits and the patient's arm are what the protocol is checked against)"
        ) from None


@router.post(
    "/validate",
    response_model=ValidationPublic,
    responses=responses(NOT_FOUND, _INVALID),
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
    limits, against = _limits_of_session(session, session_id)
    c = check(body, limits)  # type: ignore[arg-type]
    if not c.valid:
        raise ProtocolInvalidError(c.problems)
    from controller.protocol import compile_protocol

    assert c.protocol is not None
    return ValidationPublic(
        valid=True,
        against=against,
        duration_s=compile_protocol(c.protocol).duration_s,
        kind=c.kind,  # type: ignore[arg-type]
        problems=[],
    )


@router.get(
    "/{protocol_id}", response_model=ProtocolPublic, responses=NOT_FOUND, summary="One version"
)
def get_protocol(protocol_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> ProtocolPublic:
    return crud.protocol_public(crud.get_protocol(session=session, protocol_id=str(protocol_id)))


@router.put(
    "/{protocol_id}",
    response_model=ProtocolPublic,
    responses=responses(NOT_FOUND, _INVALID, {201: {"description": "stored as a new version"}}),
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
    "/{protocol_id}/dry-run",
    response_model=DryRunPublic,
    responses=responses(NOT_FOUND, CONFLICT, _INVALID),
    summary="Play the protocol in the simulator with a session's patient arm, fit and limits",
)
def dry_run_protocol(
    protocol_id: uuid.UUID, body: DryRunRequest, session: SessionDep, _: OperatorUser
) -> DryRunPublic:
    from controller.dryrun import dry_run
    from controller.protocol import compile_protocol

    p = crud.get_protocol(session=session, protocol_id=str(protocol_id))
    clinical = sessions_crud.get_session(session=session, session_id=str(body.session_id))
    fit = _fit_of(session, clinical)
    patient = session.get(Patient, clinical.patient_id)
    inputs = dict(fit.inputs)
    if "body_mass_kg" not in inputs and patient is not None:
        inputs["body_mass_kg"] = patient.body_mass_kg
    limits = session_limits(fit.result)
    c = check(ProtocolBody.model_validate(p.body), limits)
    if not c.valid or c.protocol is None:
        raise ProtocolInvalidError(c.problems, prefix=("protocol", "body"))
    try:
        arm = session_arm(inputs, fit.result)
    except (KeyError, ValueError) as exc:
        raise ConflictError(f"the session's fit cannot give an arm model: {exc}") from exc
    program = compile_protocol(c.protocol, limits)
    report = dry_run(
        program,
        upper_arm_m=arm.upper_arm_m,
        forearm_m=arm.forearm_m,
        load=arm.load,
        limits=limits,
        seed=body.seed,
    )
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
