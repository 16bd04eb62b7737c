"""The audit trail on the wire."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "AuditEntryPublic",
    "AuditLockPublic",
    "AuditPage",
    "AuditProblemPublic",
    "AuditVerifyPublic",
]


class AuditEntryPublic(BaseModel):
    """One audit row: who did what to which object, before/after, and why."""

    seq: int
    ts: str
    user_id: str | None
    username: str | None
    action: str
    target_type: str
    target_id: str | None
    before: Any
    after: Any
    reason: str | None
    row_hash: str


class AuditPage(BaseModel):
    """A page of audit rows (newest first)."""

    data: list[AuditEntryPublic]
    count: int = Field(
        description="how many match in all; -1 on a cursor page (not counted again: the first "
        "page has it)"
    )
    next_cursor: str | None = Field(
        default=None,
        description="pass as ?cursor= for the next page (keyset pagination); null on the last",
    )


class AuditProblemPublic(BaseModel):
    """A row that does not verify (kind changed, removed, inserted, renumbered, head), a cut
    tail or rewritten rows seen against an anchor (cut, rewritten), or an anchor line that does
    not verify (anchor)."""

    model_config = ConfigDict(from_attributes=True)

    seq: int
    kind: str
    message: str


class AuditVerifyPublic(BaseModel):
    """The result of walking the chain."""

    ok: bool
    rows: int
    head_seq: int
    head_hash: str
    problems: list[AuditProblemPublic]
    anchors: int = Field(description="anchors (heads kept outside the database) checked")
    warnings: list[str] = Field(
        description="e.g. 'no anchor; a cut tail cannot be detected' (not a problem: ok stays)"
    )


class AuditLockPublic(BaseModel):
    """How long this server held the audit chain's head lock per commit (its last 100 000
    commits with audit rows, since it started): the time every other station's audited write
    may wait for it."""

    n: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    wait_p50_ms: float = Field(description="waiting for the lock (another writer's commit)")
    wait_p99_ms: float
    wait_max_ms: float
