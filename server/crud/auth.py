"""Logins: check a password, open a browser session or a bearer token, find it, end it; the
recent logins and failures of the audit trail, from which the login throttle is rebuilt."""

from __future__ import annotations

import datetime as dt
import json

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.core.ratelimit import LoginEvent
from server.core.security import Passwords, TokenKeys, new_token
from server.crud.users import get_user_by_username
from server.db.models import AuditEntry, AuthSession, User, utcnow

__all__ = [
    "authenticate",
    "find_auth_session",
    "open_auth_session",
    "recent_login_events",
    "revoke",
    "touch",
]


def authenticate(
    *, session: Session, passwords: Passwords, username: str, password: str
) -> User | None:
    """The active user with this name and password, or None (same time either way)."""
    user = get_user_by_username(session=session, username=username)
    ok = passwords.verify(user.password_hash if user is not None else None, password)
    if user is None or not ok or not user.is_active:
        return None
    if passwords.needs_rehash(user.password_hash):
        user.password_hash = passwords.hash(password)
        session.flush()
    return user


def open_auth_session(
    *, session: Session, keys: TokenKeys, user: User, kind: str, lifetime_s: float
) -> tuple[str, AuthSession]:
    """A new session (``kind`` cookie or bearer) of ``lifetime_s``; returns the raw token."""
    token = new_token()
    now = utcnow()
    auth = AuthSession(
        user_id=user.id,
        kind=kind,
        token_hash=keys.token_hash(token),
        created_at=now,
        last_seen_at=now,
        expires_at=now + dt.timedelta(seconds=lifetime_s),
    )
    session.add(auth)
    session.flush()
    return token, auth


def find_auth_session(
    *, session: Session, keys: TokenKeys, token: str
) -> tuple[AuthSession, User] | None:
    """The session and user of ``token``, or None if the token is unknown."""
    row = session.execute(
        select(AuthSession, User)
        .join(User, User.id == AuthSession.user_id)
        .where(AuthSession.token_hash == keys.token_hash(token))
    ).one_or_none()
    return None if row is None else (row[0], row[1])


def touch(*, session: Session, auth_id: str) -> None:
    """Record activity on a session (for the idle timeout)."""
    auth = session.get(AuthSession, auth_id)
    if auth is not None:
        auth.last_seen_at = utcnow()
        session.flush()


def revoke(*, session: Session, auth_id: str) -> None:
    """End a session now."""
    auth = session.get(AuthSession, auth_id)
    if auth is not None and auth.revoked_at is None:
        auth.revoked_at = utcnow()
        session.flush()


def recent_login_events(
    *, session: Session, within_s: float, limit: int = 100_000
) -> list[LoginEvent]:
    """The logins (``auth.login``) and failed logins (``auth.login_failed``) of the audit trail
    of the last ``within_s`` seconds, oldest first (at most the newest ``limit``), as the
    login throttle's events (account name, client address, device nonce)."""
    now = utcnow()
    since = (now - dt.timedelta(seconds=within_s)).isoformat(timespec="microseconds")
    rows = session.execute(
        select(
            AuditEntry.ts,
            AuditEntry.action,
            AuditEntry.target_id,
            AuditEntry.username,
            AuditEntry.after_json,
        )
        .where(
            AuditEntry.action.in_(("auth.login", "auth.login_failed")),
            AuditEntry.ts >= since,
        )
        .order_by(AuditEntry.seq.desc())
        .limit(limit)
    ).all()
    events = []
    for ts, action, target_id, username, after_json in reversed(rows):
        try:
            after = json.loads(after_json) if after_json else {}
            age_s = (now - dt.datetime.fromisoformat(ts)).total_seconds()
        except ValueError:
            continue
        ok = action == "auth.login"
        account = (username if ok else target_id) or ""
        device = after.get("device") if isinstance(after, dict) else None
        events.append(
            LoginEvent(
                age_s=max(0.0, age_s),
                ok=ok,
                account=account.strip().lower(),
                source=str(after.get("client", "unknown")) if isinstance(after, dict) else "",
                device=device if isinstance(device, str) else None,
            )
        )
    return events
