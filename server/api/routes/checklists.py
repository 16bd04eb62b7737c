"""Don/doff checklists: operators confirm steps in order; clinicians may skip one with a reason."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import Path

from server.api.deps import ClinicianUser, OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router, light_read
from server.crud import checklists as crud
from server.crud import sessions as sessions_crud
from server.domain.checklists import TEMPLATES
from server.schemas.checklist import (
    ChecklistCreate,
    ChecklistPublic,
    ChecklistsPublic,
    StepConfirm,
    StepSkip,
    TemplatePublic,
)
from server.schemas.common import in_words

__all__ = ["router"]

router = api_router(tags=["checklists"], responses=responses(AUTH, UNAVAILABLE))
StepKey = Annotated[
    str,
    Path(
        pattern=in_words(r"^[a-z_]{1,40}$", "1-40 characters: lower-case letters a-z or '_'"),
        description="the step's key",
    ),
]


@router.get(
    "/checklists/templates",
    response_model=list[TemplatePublic],
    summary="The don and doff templates",
)
async def templates(_: ViewerUser) -> list[TemplatePublic]:
    return [TemplatePublic.model_validate(t) for t in TEMPLATES.values()]


@router.get(
    "/sessions/{session_id}/checklists",
    response_model=ChecklistsPublic,
    responses=NOT_FOUND,
    summary="The checklists of a session",
)
@light_read
def list_checklists(session_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> ChecklistsPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    rows = crud.list_checklists(session=session, clinical=s)
    return ChecklistsPublic(
        data=[crud.checklist_public(session=session, checklist=c) for c in rows], count=len(rows)
    )


@router.post(
    "/sessions/{session_id}/checklists",
    response_model=ChecklistPublic,
    status_code=201,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Start a don or doff checklist",
)
def start_checklist(
    session_id: uuid.UUID,
    body: ChecklistCreate,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> ChecklistPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    cl = crud.start_checklist(
        session=session, key=services.audit_key, actor=user, clinical=s, kind=body.kind
    )
    session.commit()
    return crud.checklist_public(session=session, checklist=cl)


@router.get(
    "/sessions/{session_id}/checklists/{checklist_id}",
    response_model=ChecklistPublic,
    responses=NOT_FOUND,
    summary="One checklist with its steps and times",
)
@light_read
def get_checklist(
    session_id: uuid.UUID, checklist_id: uuid.UUID, session: SessionDep, _: ViewerUser
) -> ChecklistPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    cl = crud.get_checklist(session=session, clinical=s, checklist_id=str(checklist_id))
    return crud.checklist_public(session=session, checklist=cl)


@router.post(
    "/sessions/{session_id}/checklists/{checklist_id}/steps/{step_key}/confirm",
    response_model=ChecklistPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Confirm the next step",
)
def confirm_step(
    session_id: uuid.UUID,
    checklist_id: uuid.UUID,
    step_key: StepKey,
    body: StepConfirm,
    session: SessionDep,
    user: OperatorUser,
    services: ServicesDep,
) -> ChecklistPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    cl = crud.get_checklist(session=session, clinical=s, checklist_id=str(checklist_id))
    crud.confirm_step(
        session=session,
        key=services.audit_key,
        actor=user,
        clinical=s,
        checklist=cl,
        step_key=step_key,
        note=body.note,
    )
    session.commit()
    return crud.checklist_public(session=session, checklist=cl)


@router.post(
    "/sessions/{session_id}/checklists/{checklist_id}/steps/{step_key}/skip",
    response_model=ChecklistPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Skip the next step (clinician; the reason is audited as an override)",
)
def skip_step(
    session_id: uuid.UUID,
    checklist_id: uuid.UUID,
    step_key: StepKey,
    body: StepSkip,
    session: SessionDep,
    user: ClinicianUser,
    services: ServicesDep,
) -> ChecklistPublic:
    s = sessions_crud.get_session(session=session, session_id=str(session_id))
    cl = crud.get_checklist(session=session, clinical=s, checklist_id=str(checklist_id))
    crud.skip_step(
        session=session,
        key=services.audit_key,
        actor=user,
        clinical=s,
        checklist=cl,
        step_key=step_key,
        reason=body.reason,
    )
    session.commit()
    return crud.checklist_public(session=session, checklist=cl)
