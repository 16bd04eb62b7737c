"""User accounts (admin only)."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import Query

from server.api.deps import AdminUser, ServicesDep, SessionDep
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router
from server.crud import users as users_crud
from server.schemas.user import UserCreate, UserPublic, UsersPublic, UserUpdate

__all__ = ["router"]

router = api_router(prefix="/users", tags=["users"], responses=responses(AUTH, UNAVAILABLE))


@router.get("", response_model=UsersPublic, summary="List users")
def list_users(
    session: SessionDep,
    _: AdminUser,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 100,
) -> UsersPublic:
    users, count = users_crud.list_users(session=session, skip=skip, limit=limit)
    return UsersPublic(data=[UserPublic.model_validate(u) for u in users], count=count)


@router.post(
    "",
    response_model=UserPublic,
    status_code=201,
    responses=CONFLICT,
    summary="Create a user (who must change the password at the first login)",
)
def create_user(
    body: UserCreate, session: SessionDep, admin: AdminUser, services: ServicesDep
) -> UserPublic:
    user = users_crud.create_user(
        session=session,
        passwords=services.passwords,
        key=services.audit_key,
        actor=admin,
        username=body.username,
        role=body.role,
        password=body.password,
        must_change_password=True,  # the admin chose it: the user changes it at first login
    )
    session.commit()
    return UserPublic.model_validate(user)


@router.get("/{user_id}", response_model=UserPublic, responses=NOT_FOUND, summary="One user")
def get_user(user_id: uuid.UUID, session: SessionDep, _: AdminUser) -> UserPublic:
    return UserPublic.model_validate(users_crud.get_user(session=session, user_id=str(user_id)))


@router.patch(
    "/{user_id}",
    response_model=UserPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Change a user's role, activity or password",
)
def update_user(
    user_id: uuid.UUID,
    body: UserUpdate,
    session: SessionDep,
    admin: AdminUser,
    services: ServicesDep,
) -> UserPublic:
    user = users_crud.get_user(session=session, user_id=str(user_id))
    users_crud.update_user(
        session=session,
        passwords=services.passwords,
        key=services.audit_key,
        actor=admin,
        user=user,
        role=body.role,
        is_active=body.is_active,
        password=body.password,
    )
    session.commit()
    services.auth_cache.clear()
    return UserPublic.model_validate(user)
