"""Patients: viewers read; clinicians create, change and delete."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import Query, Response, status
from pydantic import StringConstraints

from server.api.deps import ClinicianUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router, light_read
from server.core.cursor import MAX_LIMIT, decode_cursor, encode_cursor
from server.core.errors import InvalidError
from server.crud import patients as crud
from server.schemas.common import NO_CONTROL_CHARS
from server.schemas.patient import PatientCreate, PatientPublic, PatientsPublic, PatientUpdate

__all__ = ["router"]

router = api_router(prefix="/patients", tags=["patients"], responses=responses(AUTH, UNAVAILABLE))

SearchText = Annotated[str, StringConstraints(max_length=100, pattern=NO_CONTROL_CHARS)]


@router.get(
    "", response_model=PatientsPublic, summary="List and search patients (code or diagnosis)"
)
@light_read
def list_patients(
    session: SessionDep,
    _: ViewerUser,
    q: Annotated[
        SearchText | None, Query(description="text contained in the code or the diagnosis")
    ] = None,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = 50,
    cursor: Annotated[
        str | None,
        Query(max_length=400, description="the next_cursor of the previous page (keyset)"),
    ] = None,
) -> PatientsPublic:
    if skip and cursor is not None:
        raise InvalidError(
            ("query", "skip"),
            f"skip {skip} cannot be combined with a cursor; allowed: skip (offset pages) or "
            "cursor (keyset pages)",
        )
    after = None if cursor is None else decode_cursor(cursor, "patients", (str,))[0]
    rows, count = crud.list_patients(
        session=session,
        q=q,
        skip=skip,
        limit=limit + 1,
        after_code=after,
        with_count=cursor is None,
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return PatientsPublic(
        data=[crud.patient_public(p) for p in rows],
        count=count,
        next_cursor=encode_cursor("patients", rows[-1].code) if more else None,
    )


@router.post(
    "",
    response_model=PatientPublic,
    status_code=201,
    responses=CONFLICT,
    summary="Create a patient",
)
def create_patient(
    body: PatientCreate, session: SessionDep, user: ClinicianUser, services: ServicesDep
) -> PatientPublic:
    p = crud.create_patient(session=session, key=services.audit_key, actor=user, data=body)
    session.commit()
    return crud.patient_public(p)


@router.get(
    "/{patient_id}", response_model=PatientPublic, responses=NOT_FOUND, summary="One patient"
)
@light_read
def get_patient(patient_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> PatientPublic:
    return crud.patient_public(crud.get_patient(session=session, patient_id=str(patient_id)))


@router.patch(
    "/{patient_id}",
    response_model=PatientPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Change a patient",
)
def update_patient(
    patient_id: uuid.UUID,
    body: PatientUpdate,
    session: SessionDep,
    user: ClinicianUser,
    services: ServicesDep,
) -> PatientPublic:
    p = crud.get_patient(session=session, patient_id=str(patient_id))
    crud.update_patient(session=session, key=services.audit_key, actor=user, patient=p, data=body)
    session.commit()
    return crud.patient_public(p)


@router.delete(
    "/{patient_id}",
    status_code=204,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Delete a patient without sessions",
)
def delete_patient(
    patient_id: uuid.UUID,
    session: SessionDep,
    user: ClinicianUser,
    services: ServicesDep,
    reason: Annotated[SearchText | None, Query(description="why (audited)")] = None,
) -> Response:
    p = crud.get_patient(session=session, patient_id=str(patient_id))
    crud.delete_patient(
        session=session, key=services.audit_key, actor=user, patient=p, reason=reason
    )
    session.commit()
    return Response(status_code=status.HTTP_204_NO_CONTENT)
