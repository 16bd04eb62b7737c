"""The append-only, hash-chained audit trail: append, list, verify.

Every row carries ``prev_hash`` (the ``row_hash`` of the row before it; 64 zeros for the first)
and ``row_hash = HMAC-SHA256(key, canonical JSON of the row's content and prev_hash)``, where the
key is derived from the server secret. Without the key nobody can make a row that verifies, so:

* a **changed** row no longer matches its own hash, while the next row still points at it;
* a **removed** row leaves a valid row whose ``prev_hash`` points at nothing before it (and a
  gap in ``seq``); removing the newest rows is seen against the head row (``audit_head``);
* an **inserted** row does not match its own hash, and the chain skips it (the next row
  points at the row before it).

:func:`verify` walks the chain in ``seq`` order and names each such row. The database also
refuses UPDATE and DELETE of ``audit_log`` (triggers from the migration), and the head row is
locked while appending (``SELECT ... FOR UPDATE`` on PostgreSQL; SQLite writers hold the write
lock from ``BEGIN IMMEDIATE``), so appends from concurrent requests form one chain.
``seq`` is not part of the hashed content: it is the position, which the chain itself checks.

The head row sits in the same database as the rows, so someone who deletes the newest rows can
set the head to the new last row and the shortened chain verifies. :func:`verify` can therefore
also take *anchors*, heads recorded outside the database (server/domain/anchor.py, export
manifests): an anchored seq beyond the chain's end is a **cut** tail, an anchored row whose
hash differs was **rewritten** (changed and signed again with the key).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.db.models import AuditEntry, AuditHead, User, utcnow

if TYPE_CHECKING:
    from server.domain.anchor import Anchor

__all__ = [
    "GENESIS_HASH",
    "AuditProblem",
    "VerifyReport",
    "append",
    "audit_key",
    "canonical_json",
    "list_entries",
    "row_hash",
    "verify",
]

GENESIS_HASH = "0" * 64


def audit_key(secret: str) -> bytes:
    """The chain's HMAC key, derived from the server secret."""
    return hmac.new(secret.encode(), b"limpact audit chain v1", hashlib.sha256).digest()


def _default(value: Any) -> Any:
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no spaces (the bytes that are hashed)."""
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=_default
    )


def row_hash(key: bytes, entry: AuditEntry) -> str:
    """The HMAC of a row's content and its ``prev_hash`` (hex)."""
    content = canonical_json(
        {
            "ts": entry.ts,
            "user_id": entry.user_id,
            "username": entry.username,
            "action": entry.action,
            "target_type": entry.target_type,
            "target_id": entry.target_id,
            "before": entry.before_json,
            "after": entry.after_json,
            "reason": entry.reason,
            "prev": entry.prev_hash,
        }
    )
    return hmac.new(key, content.encode(), hashlib.sha256).hexdigest()


def append(
    *,
    session: Session,
    key: bytes,
    user: User | None,
    action: str,
    target_type: str,
    target_id: str | None = None,
    before: Any = None,
    after: Any = None,
    reason: str | None = None,
) -> AuditEntry:
    """Append one row to the chain inside the caller's transaction (committed with it).

    ``user`` None means the system (the supervisor, the CLI). ``before``/``after`` are JSON
    values (the object's public state before and after the change).
    """
    head = session.execute(
        select(AuditHead).where(AuditHead.id == 1).with_for_update()
    ).scalar_one()
    entry = AuditEntry(
        seq=head.last_seq + 1,
        ts=utcnow().isoformat(timespec="microseconds"),
        user_id=user.id if user is not None else None,
        username=user.username if user is not None else None,
        action=action,
        target_type=target_type,
        target_id=target_id,
        before_json=None if before is None else canonical_json(before),
        after_json=None if after is None else canonical_json(after),
        reason=reason,
        prev_hash=head.last_hash,
    )
    entry.row_hash = row_hash(key, entry)
    session.add(entry)
    head.last_seq = entry.seq
    head.last_hash = entry.row_hash
    session.flush()
    return entry


def list_entries(
    *,
    session: Session,
    action: str | None = None,
    username: str | None = None,
    target_type: str | None = None,
    target_id: str | None = None,
    since: dt.datetime | None = None,
    until: dt.datetime | None = None,
    skip: int = 0,
    limit: int = 100,
) -> tuple[list[AuditEntry], int]:
    """Rows matching every given filter, newest first, and how many match in all.

    ``action`` matches exactly or as a prefix ending in ``.`` (``"patient."``); ``since`` and
    ``until`` bound the UTC time (inclusive).
    """
    conds = []
    if action:
        conds.append(
            AuditEntry.action.startswith(action)
            if action.endswith(".")
            else AuditEntry.action == action
        )
    if username:
        conds.append(AuditEntry.username == username)
    if target_type:
        conds.append(AuditEntry.target_type == target_type)
    if target_id:
        conds.append(AuditEntry.target_id == target_id)
    if since is not None:
        conds.append(AuditEntry.ts >= since.astimezone(dt.UTC).isoformat(timespec="microseconds"))
    if until is not None:
        conds.append(AuditEntry.ts <= until.astimezone(dt.UTC).isoformat(timespec="microseconds"))
    count = session.execute(select(func.count()).select_from(AuditEntry).where(*conds)).scalar_one()
    rows = session.execute(
        select(AuditEntry).where(*conds).order_by(AuditEntry.seq.desc()).offset(skip).limit(limit)
    ).scalars()
    return list(rows), int(count)


@dataclass(frozen=True)
class AuditProblem:
    """One row that does not verify: ``kind`` is changed, removed, inserted, renumbered or head;
    against anchors also cut, rewritten, or anchor (an anchor line that does not verify)."""

    seq: int
    kind: str
    message: str


@dataclass
class VerifyReport:
    """The result of :func:`verify`."""

    rows: int = 0
    head_seq: int = 0
    head_hash: str = GENESIS_HASH
    problems: list[AuditProblem] = field(default_factory=list)
    anchors: int = 0  # how many anchors were checked
    newest_anchor: Anchor | None = None  # the one with the highest seq
    warnings: list[str] = field(default_factory=list)  # e.g. no anchor to check against

    @property
    def ok(self) -> bool:
        """True when every row verifies, the head names the newest row and every anchor
        agrees (warnings do not count)."""
        return not self.problems


def _describe(e: AuditEntry) -> str:
    return f"seq {e.seq} ({e.ts}, {e.action} {e.target_type} {e.target_id or '-'})"


def verify(
    *, session: Session, key: bytes, batch: int = 1000, anchors: Sequence[Anchor] = ()
) -> VerifyReport:
    """Walk the whole chain and report every changed, removed or inserted row; with
    ``anchors``, also a cut tail and rewritten rows (:func:`_check_anchors`)."""
    report = VerifyReport()
    anchored: dict[int, list[Anchor]] = {}
    for a in anchors:
        if a.seq > 0:  # an anchor of the empty chain says nothing
            anchored.setdefault(a.seq, []).append(a)
    stored: dict[int, AuditEntry] = {}  # the anchored rows as they are
    last_row: AuditEntry | None = None
    head = session.execute(select(AuditHead).where(AuditHead.id == 1)).scalar_one_or_none()
    rows = session.execute(select(AuditEntry).order_by(AuditEntry.seq)).scalars().yield_per(batch)
    prev_hash = GENESIS_HASH  # row_hash of the last row that belongs to the chain
    prev_seq = 0
    pending: AuditEntry | None = None  # a row that did not match its own hash

    def settle(bad: AuditEntry, next_prev_hash: str | None) -> None:
        nonlocal prev_hash, prev_seq
        if next_prev_hash is not None and next_prev_hash == prev_hash:
            # The chain goes around this row: it was put in afterwards.
            report.problems.append(
                AuditProblem(bad.seq, "inserted", f"row {_describe(bad)} was inserted")
            )
            prev_seq = bad.seq  # the position is taken; the hash link goes around it
            return
        report.problems.append(
            AuditProblem(bad.seq, "changed", f"row {_describe(bad)} was changed")
        )
        prev_hash, prev_seq = bad.row_hash, bad.seq

    for row in rows:
        report.rows += 1
        last_row = row
        if row.seq in anchored:
            stored[row.seq] = row
        if pending is not None:
            settle(pending, row.prev_hash)
            pending = None
        if row_hash(key, row) != row.row_hash:
            pending = row
            continue
        if row.prev_hash != prev_hash:
            first_missing = prev_seq + 1
            span = (
                f"seq {first_missing}"
                if row.seq - 1 <= first_missing
                else f"seq {first_missing}-{row.seq - 1}"
            )
            report.problems.append(
                AuditProblem(
                    first_missing,
                    "removed",
                    f"row(s) before {_describe(row)} were removed ({span})",
                )
            )
        elif row.seq != prev_seq + 1:
            report.problems.append(
                AuditProblem(row.seq, "renumbered", f"row {_describe(row)} has a seq out of order")
            )
        prev_hash, prev_seq = row.row_hash, row.seq
    if pending is not None:
        settle(pending, head.last_hash if head is not None else None)
    if anchored:
        _check_anchors(report, anchored, stored, last_row)
    if head is None:
        report.problems.append(AuditProblem(0, "head", "the audit head row is missing"))
        return report
    report.head_seq, report.head_hash = head.last_seq, head.last_hash
    if head.last_seq != prev_seq or head.last_hash != prev_hash:
        if head.last_seq > prev_seq:
            msg = (
                f"the newest row(s) were removed: the head names seq {head.last_seq}, the last "
                f"row in the chain is seq {prev_seq}"
            )
            report.problems.append(AuditProblem(prev_seq + 1, "removed", msg))
        else:
            msg = (
                f"the head names seq {head.last_seq} but the chain ends at seq {prev_seq}; the "
                "head was changed or rows were added behind it"
            )
            report.problems.append(AuditProblem(head.last_seq, "head", msg))
    return report


def _check_anchors(
    report: VerifyReport,
    anchored: dict[int, list[Anchor]],
    stored: dict[int, AuditEntry],
    last_row: AuditEntry | None,
) -> None:
    """Compare each anchor with the row it names.

    An anchored seq beyond the last row means the tail was cut (the anchor proves that row
    existed); an anchored row that is there with another hash means the chain was rewritten at
    or before it. An anchored row missing inside the chain is reported by the walk (removed).
    """
    everyone = [a for group in anchored.values() for a in group]
    report.anchors = len(everyone)
    report.newest_anchor = max(everyone, key=lambda a: (a.seq, a.at))
    end = last_row.seq if last_row is not None else 0
    beyond = [a for a in everyone if a.seq > end]
    if beyond:
        newest = max(beyond, key=lambda a: (a.seq, a.at))
        missing = newest.seq - end
        span = f"seq {end + 1}" if missing == 1 else f"seq {end + 1}-{newest.seq}"
        tail = f"seq {end} ({last_row.ts})" if last_row is not None else "nothing (no rows)"
        report.problems.append(
            AuditProblem(
                end + 1,
                "cut",
                f"the tail of the chain was cut: {missing} anchored row(s) are missing ({span}; "
                f"rows after seq {newest.seq}, if any, cannot be counted); the last anchor names "
                f"seq {newest.seq} with hash {newest.head_hash}, anchored {newest.at} "
                f"({newest.why}; {newest.source}); the chain now ends at {tail}",
            )
        )
    differ = sorted(
        seq
        for seq, row in stored.items()
        if any(a.head_hash != row.row_hash for a in anchored[seq])
    )
    agree = [seq for seq in stored if seq not in differ]
    if differ:
        first = differ[0]
        row = stored[first]
        a = next(a for a in anchored[first] if a.head_hash != row.row_hash)
        after = max((seq for seq in agree if seq < first), default=0)
        report.problems.append(
            AuditProblem(
                first,
                "rewritten",
                f"the chain was rewritten: row {_describe(row)} has hash {row.row_hash}, but the "
                f"anchor of {a.at} ({a.why}; {a.source}) names hash {a.head_hash}; rows between "
                f"seq {after + 1} and {first} were replaced and signed again with the key "
                f"({len(differ)} anchored row(s) disagree)",
            )
        )
