"""The audit trail: list and filter (clinician and admin), verify the chain."""

from __future__ import annotations

import datetime as dt
import json
import re
from typing import Annotated

from fastapi import Query
from pydantic import BeforeValidator, StringConstraints

from server.api.deps import ClinicianUser, ServicesDep, SessionDep
from server.api.responses import AUTH, UNAVAILABLE, responses
from server.api.routing import api_router, light_read
from server.core.cursor import decode_cursor, encode_cursor
from server.core.errors import InvalidError
from server.domain import audit
from server.domain.anchor import verify_anchored
from server.schemas.audit import (
    AuditEntryPublic,
    AuditLockPublic,
    AuditPage,
    AuditProblemPublic,
    AuditVerifyPublic,
)
from server.schemas.common import in_words

__all__ = ["router"]

router = api_router(prefix="/audit", tags=["audit"], responses=responses(AUTH, UNAVAILABLE))


def _iso_only(value: object) -> object:
    if isinstance(value, str) and re.fullmatch(r"\s*[-+]?[0-9.eE+-]+\s*", value):
        raise ValueError(
            f"{value!r} is not an ISO 8601 date-time; allowed e.g. 2026-01-31T12:00:00Z"
        )
    return value


IsoDateTime = Annotated[dt.datetime, BeforeValidator(_iso_only)]
Filter = Annotated[
    str,
    StringConstraints(
        max_length=64,
        pattern=in_words(
            r"^[A-Za-z0-9_.:-]*$", "only letters A-Z or a-z, digits, '.', '_', ':' or '-'"
        ),
    ),
]


@router.get(
    "", response_model=AuditPage, summary="List the audit trail, newest first, with filters"
)
@light_read
def list_audit(
    session: SessionDep,
    _: ClinicianUser,
    action: Annotated[
        Filter | None, Query(description="exact action, or a prefix ending in '.' (patient.)")
    ] = None,
    username: Annotated[Filter | None, Query()] = None,
    target_type: Annotated[Filter | None, Query()] = None,
    target_id: Annotated[Filter | None, Query()] = None,
    since: Annotated[IsoDateTime | None, Query(description="UTC, inclusive")] = None,
    until: Annotated[IsoDateTime | None, Query(description="UTC, inclusive")] = None,
    skip: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    cursor: Annotated[
        str | None,
        Query(max_length=400, description="the next_cursor of the previous page (keyset)"),
    ] = None,
) -> AuditPage:
    if skip and cursor is not None:
        raise InvalidError(
            ("query", "skip"),
            f"skip {skip} cannot be combined with a cursor; allowed: skip (offset pages) or "
            "cursor (keyset pages)",
        )
    before = None if cursor is None else decode_cursor(cursor, "audit", (int,))[0]

    def utc(t: dt.datetime | None) -> dt.datetime | None:
        if t is None:
            return None
        return t.replace(tzinfo=dt.UTC) if t.tzinfo is None else t

    rows, count = audit.list_entries(
        session=session,
        action=action,
        username=username,
        target_type=target_type,
        target_id=target_id,
        since=utc(since),
        until=utc(until),
        skip=skip,
        limit=limit + 1,
        before_seq=before,
        with_count=cursor is None,
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return AuditPage(
        data=[
            AuditEntryPublic(
                seq=r.seq,
                ts=r.ts,
                user_id=r.user_id,
                username=r.username,
                action=r.action,
                target_type=r.target_type,
                target_id=r.target_id,
                before=None if r.before_json is None else json.loads(r.before_json),
                after=None if r.after_json is None else json.loads(r.after_json),
                reason=r.reason,
                row_hash=r.row_hash,
            )
            for r in rows
        ],
        count=count,
        next_cursor=encode_cursor("audit", rows[-1].seq) if more else None,
    )


@router.get(
    "/verify",
    response_model=AuditVerifyPublic,
    summary="Walk the hash chain, check it against the anchor file, report every bad row",
)
def verify_audit(session: SessionDep, services: ServicesDep, _: ClinicianUser) -> AuditVerifyPublic:
    report = verify_anchored(
        session=session,
        key=services.audit_key,
        anchor_path=services.anchor.path,
        anchor_key=services.anchor.key,
    )
    return AuditVerifyPublic(
        ok=report.ok,
        rows=report.rows,
        head_seq=report.head_seq,
        head_hash=report.head_hash,
        problems=[AuditProblemPublic.model_validate(p) for p in report.problems],
        anchors=report.anchors,
        warnings=report.warnings,
    )


@router.get(
    "/lock",
    response_model=AuditLockPublic,
    summary="How long this server held the chain's head lock per commit (p50, p99, max)",
)
def audit_lock(_: ClinicianUser) -> AuditLockPublic:
    stats = audit.lock_hold_stats()
    return AuditLockPublic.model_validate({**stats, "n": int(stats["n"])})
