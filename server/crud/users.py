"""Users: create, change, list; the first-start admin account."""

from __future__ import annotations

import secrets
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.core.errors import ConflictError, InvalidError, NotFoundError
from server.core.roles import Role
from server.core.security import Passwords, check_password_policy
from server.db.models import AuthSession, User, utcnow
from server.domain import audit

__all__ = [
    "bootstrap_admin",
    "count_users",
    "create_user",
    "get_user",
    "get_user_by_username",
    "list_users",
    "set_password",
    "update_user",
    "user_snapshot",
]


def user_snapshot(user: User) -> dict[str, Any]:
    """The audited state of a user (never the hash)."""
    return {
        "id": user.id,
        "username": user.username,
        "role": user.role,
        "is_active": user.is_active,
    }


def get_user(*, session: Session, user_id: str) -> User:
    """The user with ``user_id``; :class:`NotFoundError` otherwise."""
    user = session.get(User, user_id)
    if user is None:
        raise NotFoundError(f"user {user_id} not found")
    return user


def get_user_by_username(*, session: Session, username: str) -> User | None:
    """The user named ``username`` (case-insensitive), or None."""
    return session.execute(
        select(User).where(User.username == username.strip().lower())
    ).scalar_one_or_none()


def count_users(*, session: Session) -> int:
    """How many accounts exist."""
    return int(session.execute(select(func.count()).select_from(User)).scalar_one())


def list_users(*, session: Session, skip: int = 0, limit: int = 100) -> tuple[list[User], int]:
    """A page of users by name, and the total."""
    rows = session.execute(select(User).order_by(User.username).offset(skip).limit(limit)).scalars()
    return list(rows), count_users(session=session)


def create_user(
    *,
    session: Session,
    passwords: Passwords,
    key: bytes,
    actor: User | None,
    username: str,
    role: str,
    password: str,
    must_change_password: bool = False,
) -> User:
    """Create an account (audited as ``user.create``). ``must_change_password``: the password
    is a one-time one (the first start's admin, an account an admin made through the API);
    every route but the password change refuses until its user has changed it."""
    name = username.strip().lower()
    Role.parse(role)
    try:
        check_password_policy(password)
    except ValueError as exc:
        raise InvalidError(("body", "password"), str(exc)) from None
    if get_user_by_username(session=session, username=name) is not None:
        raise ConflictError(f"user {name!r} already exists")
    user = User(
        username=name,
        role=Role.parse(role).label,
        password_hash=passwords.hash(password),
        must_change_password=must_change_password,
    )
    session.add(user)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="user.create",
        target_type="user",
        target_id=user.id,
        after=user_snapshot(user),
    )
    return user


def _active_admins(session: Session) -> int:
    q = select(func.count()).select_from(User).where(User.role == "admin", User.is_active.is_(True))
    return int(session.execute(q).scalar_one())


def set_password(
    *,
    session: Session,
    passwords: Passwords,
    key: bytes,
    actor: User | None,
    user: User,
    password: str,
) -> None:
    """Set a new password and end the user's sessions (audited as ``user.password``). A user
    who sets their own password (``actor`` is ``user``) no longer must change it; one an admin
    set for them through the API is a one-time password they must change at their next login
    (``limpact user passwd``, with no actor, leaves the flag as it is)."""
    try:
        check_password_policy(password)
    except ValueError as exc:
        raise InvalidError(("body", "password"), str(exc)) from None
    user.password_hash = passwords.hash(password)
    if actor is not None:
        user.must_change_password = actor.id != user.id
    user.updated_at = utcnow()
    now = utcnow()
    for auth in session.execute(
        select(AuthSession).where(AuthSession.user_id == user.id, AuthSession.revoked_at.is_(None))
    ).scalars():
        auth.revoked_at = now
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="user.password",
        target_type="user",
        target_id=user.id,
        after={"password_changed": True},
    )


def update_user(
    *,
    session: Session,
    passwords: Passwords,
    key: bytes,
    actor: User | None,
    user: User,
    role: str | None = None,
    is_active: bool | None = None,
    password: str | None = None,
) -> User:
    """Change role, activity and/or password (audited). The last active admin stays admin."""
    before = user_snapshot(user)
    new_role = Role.parse(role).label if role is not None else user.role
    new_active = user.is_active if is_active is None else is_active
    demoted = new_role != "admin" or not new_active
    if user.role == "admin" and user.is_active and demoted and _active_admins(session) <= 1:
        raise ConflictError(
            f"user {user.username!r} is the last active admin; make another admin first"
        )
    user.role, user.is_active = new_role, new_active
    if (new_role, new_active) != (before["role"], before["is_active"]):
        user.updated_at = utcnow()
        if not new_active:
            now = utcnow()
            for auth in session.execute(
                select(AuthSession).where(
                    AuthSession.user_id == user.id, AuthSession.revoked_at.is_(None)
                )
            ).scalars():
                auth.revoked_at = now
        session.flush()
        audit.append(
            session=session,
            key=key,
            user=actor,
            action="user.update",
            target_type="user",
            target_id=user.id,
            before=before,
            after=user_snapshot(user),
        )
    if password is not None:
        set_password(
            session=session, passwords=passwords, key=key, actor=actor, user=user, password=password
        )
    return user


def bootstrap_admin(*, session: Session, passwords: Passwords, key: bytes) -> str | None:
    """On first start (no users at all) create ``admin`` and return its one-time password."""
    if count_users(session=session) > 0:
        return None
    password = secrets.token_urlsafe(15)
    create_user(
        session=session,
        passwords=passwords,
        key=key,
        actor=None,
        username="admin",
        role="admin",
        password=password,
        must_change_password=True,
    )
    return password
