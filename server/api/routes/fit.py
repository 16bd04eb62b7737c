"""The fit: compute and record the exoskeleton settings of a session (operator and up)."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import Query

from server.api.deps import OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router, light_read
from server.crud import fits as crud
from server.crud import patients as patients_crud
from server.crud import sessions as sessions_crud
from server.schemas.fit import FitCreate, FitPublic, FitsPublic

__all__ = ["router"]

router = api_router(tags=["fit"], responses=responses(AUTH, UNAVAILABLE))


@router.post(
    "/fit/preview",
    response_model=FitPublic,
    responses=NOT_FOUND,
    summary="Compute the settings for a patient without recording them",
)
def preview_fit(
    body: FitCreate,
    session: SessionDep,
    _: OperatorUser,
    patient_id: Annotated[uuid.UUID, Query(description="whose body mass and ROM to use")],
) -> FitPublic:
    patient = patients_crud.get_patient(session=session, patient_id=str(patient_id))
    return crud.fit_preview(session=session, patient=patient, data=body)


@router.post(
    "/sessions/{session_id}/fit",
    response_model=FitPublic,
    status_code=201,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Compute and record the fit of a session",
)
def record_fit(
    session_id: uuid.UUID,
    body: FitCreate,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> FitPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    fit = crud.record_fit(
        session=session, key=services.audit_key, actor=user, clinical=s, data=body
    )
    session.commit()
    return crud.fit_public(fit)


@router.get(
    "/sessions/{session_id}/fit",
    response_model=FitPublic,
    responses=NOT_FOUND,
    summary="The newest fit of a session",
)
@light_read
def get_fit(session_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> FitPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    return crud.fit_public(crud.latest_fit(session=session, clinical=s))


@router.get(
    "/sessions/{session_id}/fits",
    response_model=FitsPublic,
    responses=NOT_FOUND,
    summary="Every fit of a session, newest first",
)
@light_read
def list_fits(session_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> FitsPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    fits = [crud.fit_public(f) for f in crud.list_fits(session=session, clinical=s)]
    return FitsPublic(data=fits, count=len(fits))
