"""Protocols: create, list, read, edit (in place, or as a new version once run), validate.

A version that has been run (``locked``) is immutable: an edit of it stores version + 1 under
the same name and leaves the run version as it was. Built-in protocols
(:mod:`controller.protocols.library`) are stored at first start as version 1 of their names, marked
``builtin``; they are locked from the start (edit them to make your own version).
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.control.safety import SafetyLimits
from controller.protocols.protocol import compile_protocol
from server.core.errors import InvalidError, NotFoundError, ProblemsError
from server.crud.fits import fit_to_check_against
from server.crud.sessions import get_session
from server.db.models import Protocol, User, utcnow
from server.domain import audit
from server.domain.protocols import Checked, check, session_limits, to_body
from server.schemas.protocol import ProtocolBody, ProtocolProblem, ProtocolPublic, ValidationPublic

__all__ = [
    "ProtocolInvalidError",
    "create_protocol",
    "get_protocol",
    "list_protocols",
    "lock",
    "protocol_public",
    "seed_builtins",
    "update_protocol",
    "validate_protocol",
]


class ProtocolInvalidError(ProblemsError):
    """A protocol with problems; the API answers 422 with every problem."""

    def __init__(
        self, problems: list[ProtocolProblem], prefix: tuple[str, ...] = ("body",)
    ) -> None:
        super().__init__(problems, "protocol_invalid", prefix)


def protocol_public(p: Protocol) -> ProtocolPublic:
    """The API view of a stored protocol version."""
    return ProtocolPublic.model_validate(p)


def _checked(body: ProtocolBody) -> Checked:
    c = check(body)
    if not c.valid:
        raise ProtocolInvalidError(c.problems)
    return c


def _duration(c: Checked) -> float:
    """How long the checked protocol plays (its compiled program; the one place it is worked
    out: stored with each version, answered by a validation)."""
    assert c.protocol is not None
    return compile_protocol(c.protocol).duration_s


def _limits_of_session(session: Session, session_id: str | None) -> tuple[SafetyLimits | None, str]:
    """The limits to check against, and what they are (``device``, or ``session <id>``)."""
    if session_id is None:
        return None, "device"
    clinical = get_session(session=session, session_id=session_id)
    fit = fit_to_check_against(session=session, clinical=clinical)
    return session_limits(fit.result), f"session {clinical.id}"


def validate_protocol(
    *, session: Session, body: ProtocolBody, session_id: str | None = None
) -> ValidationPublic:
    """Check ``body`` against the device, or the fitted limits of session ``session_id``:
    404 without the session, 409 without its fit, :class:`ProtocolInvalidError` (422, every
    problem) if it breaks them."""
    limits, against = _limits_of_session(session, session_id)
    c = check(body, limits)
    if not c.valid:
        raise ProtocolInvalidError(c.problems)
    return ValidationPublic(
        valid=True,
        against=against,
        duration_s=_duration(c),
        kind=c.kind,  # type: ignore[arg-type]
        problems=[],
    )


def get_protocol(*, session: Session, protocol_id: str) -> Protocol:
    """The protocol version with ``protocol_id``; :class:`NotFoundError` otherwise."""
    p = session.get(Protocol, protocol_id)
    if p is None:
        raise NotFoundError(f"protocol {protocol_id} not found")
    return p


def list_protocols(
    *, session: Session, name: str | None, latest_only: bool, skip: int, limit: int
) -> tuple[list[Protocol], int]:
    """Protocol versions by name then version (newest first); ``latest_only``: one per name."""
    q = select(Protocol)
    if name is not None:
        q = q.where(Protocol.name == name)
    if latest_only:
        newest = (
            select(Protocol.name, func.max(Protocol.version).label("v"))
            .group_by(Protocol.name)
            .subquery()
        )
        q = q.join(newest, (Protocol.name == newest.c.name) & (Protocol.version == newest.c.v))
    count = session.execute(select(func.count()).select_from(q.subquery())).scalar_one()
    rows = session.execute(
        q.order_by(Protocol.name, Protocol.version.desc()).offset(skip).limit(limit)
    ).scalars()
    return list(rows), int(count)


def _next_version(session: Session, name: str) -> int:
    v = session.execute(select(func.max(Protocol.version)).where(Protocol.name == name)).scalar()
    return int(v or 0) + 1


def _snapshot(p: Protocol) -> dict[str, Any]:
    return {
        "id": p.id,
        "name": p.name,
        "version": p.version,
        "kind": p.kind,
        "locked": p.locked,
        "body": p.body,
    }


def _store_new(
    session: Session,
    key: bytes,
    actor: User | None,
    body: ProtocolBody,
    *,
    builtin: bool,
    action: str,
    before: dict[str, Any] | None = None,
) -> Protocol:
    """Store ``body`` as the next version of its name (checked first) and audit it."""
    c = _checked(body)
    p = Protocol(
        name=body.name,
        version=_next_version(session, body.name),
        description=body.description,
        kind=c.kind or "torque",
        body=body.model_dump(mode="json"),
        duration_s=_duration(c),
        builtin=builtin,
        locked=builtin,
        created_at=utcnow(),
        created_by=actor.id if actor else None,
    )
    session.add(p)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action=action,
        target_type="protocol",
        target_id=p.id,
        before=before,
        after=_snapshot(p),
    )
    return p


def create_protocol(*, session: Session, key: bytes, actor: User, body: ProtocolBody) -> Protocol:
    """Store a new protocol (version 1, or the next version of an existing name)."""
    return _store_new(session, key, actor, body, builtin=False, action="protocol.create")


def update_protocol(
    *, session: Session, key: bytes, actor: User, protocol: Protocol, body: ProtocolBody
) -> tuple[Protocol, bool]:
    """Edit a protocol version: in place if it has not been run, else as a new version.

    Returns the stored version and whether it is a new one. The name may not change (a new
    name is a new protocol).
    """
    if body.name != protocol.name:
        raise InvalidError(
            ("body", "name"),
            f"name {body.name!r} differs from the protocol's {protocol.name!r}; allowed: the "
            "same name (create a new protocol for a new name)",
        )
    if protocol.locked:
        new = _store_new(
            session,
            key,
            actor,
            body,
            builtin=False,
            action="protocol.new_version",
            before=_snapshot(protocol),
        )
        return new, True
    c = _checked(body)
    before = _snapshot(protocol)
    protocol.description = body.description
    protocol.kind = c.kind or "torque"
    protocol.body = body.model_dump(mode="json")
    protocol.duration_s = _duration(c)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="protocol.update",
        target_type="protocol",
        target_id=protocol.id,
        before=before,
        after=_snapshot(protocol),
    )
    return protocol, False


def lock(protocol: Protocol) -> None:
    """Mark a version as run: from now on it never changes."""
    protocol.locked = True


def seed_builtins(*, session: Session, key: bytes) -> int:
    """Store the built-in protocols that are not stored yet; return how many were added."""
    from controller.protocols.library import builtin_protocols

    added = 0
    for protocol in builtin_protocols().values():
        body = to_body(protocol)
        exists = session.execute(
            select(Protocol.id).where(Protocol.name == body["name"], Protocol.builtin.is_(True))
        ).first()
        if exists:
            continue
        _store_new(
            session,
            key,
            None,
            ProtocolBody.model_validate(body),
            builtin=True,
            action="protocol.builtin",
        )
        added += 1
    return added
