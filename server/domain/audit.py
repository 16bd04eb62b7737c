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
locked while appending (its row lock on PostgreSQL; SQLite writers hold the write lock from
``BEGIN IMMEDIATE``), so appends from concurrent requests and servers form one chain.

One chain for every station means every audited write of the installation takes that one lock,
so it is taken as late and held as briefly as possible: :func:`append` only queues the row on
the session, and the session's ``before_commit`` event (:func:`write_pending`) flushes the
transaction's own changes, then locks and advances the head in one statement
(``UPDATE audit_head SET last_seq = last_seq + n ... RETURNING``), computes the HMACs, inserts
the rows and stores the head hash (one statement on PostgreSQL); the commit follows. The lock
is held for two short statements and the commit (docs/scale.md has the measured hold times;
:func:`lock_hold_stats` reports this process's).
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
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import event, func, insert, select, update
from sqlalchemy.orm import Session

from server.db.models import AuditEntry, AuditHead, User, utcnow

if TYPE_CHECKING:
    from server.domain.anchor import Anchor

__all__ = [
    "GENESIS_HASH",
    "AuditProblem",
    "ProgressFn",
    "VerifyReport",
    "append",
    "audit_key",
    "canonical_json",
    "list_entries",
    "lock_hold_stats",
    "row_hash",
    "verify",
    "write_pending",
]

GENESIS_HASH = "0" * 64
_PENDING = "limpact.audit_pending"  # Session.info: rows append() queued, with their keys
_LOCKED_AT = "limpact.audit_locked_at"  # Session.info: perf_counter() when the head was locked
_COLUMNS = (
    "seq",
    "ts",
    "user_id",
    "username",
    "action",
    "target_type",
    "target_id",
    "before_json",
    "after_json",
    "reason",
    "prev_hash",
    "row_hash",
)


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


def row_hash(key: bytes, entry: Any) -> str:
    """The HMAC of a row's content and its ``prev_hash`` (hex); ``entry`` is an
    :class:`AuditEntry` or a row of the ``audit_log`` table."""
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
    defer: bool = True,
) -> AuditEntry:
    """Append one row to the chain inside the caller's transaction (committed with it).

    ``user`` None means the system (the supervisor, the CLI). ``before``/``after`` are JSON
    values (the object's public state before and after the change).

    With ``defer`` (the default) the row is only queued on the session: it is chained and
    written by :func:`write_pending` when the session commits (its ``before_commit`` event), as
    the transaction's last statements, so the chain's head stays locked only for that and the
    commit. ``seq``, ``ts``, ``prev_hash`` and ``row_hash`` of the returned row are set then.
    ``defer=False`` chains it now (a caller that needs ``seq`` before it commits); the head is
    then locked from here to the commit.
    """
    entry = AuditEntry(
        user_id=user.id if user is not None else None,
        username=user.username if user is not None else None,
        action=action,
        target_type=target_type,
        target_id=target_id,
        before_json=None if before is None else canonical_json(before),
        after_json=None if after is None else canonical_json(after),
        reason=reason,
    )
    pending: list[tuple[bytes, AuditEntry]] = session.info.setdefault(_PENDING, [])
    pending.append((key, entry))
    if not defer:
        write_pending(session)
    return entry


def write_pending(session: Session) -> int:
    """Chain and write the rows :func:`append` queued on ``session``; how many.

    Flushes the session's other changes first, then takes the head's row lock with the one
    statement that also advances it (``UPDATE audit_head ... RETURNING``; SQLite already holds
    its write lock from ``BEGIN IMMEDIATE``), computes the HMACs, inserts the rows and stores
    the new head hash. The lock is released by the commit or rollback that follows; the time
    from the lock to then is recorded (:func:`lock_hold_stats`).
    """
    pending: list[tuple[bytes, AuditEntry]] = session.info.pop(_PENDING, [])
    if not pending:
        return 0
    session.flush()  # the caller's own rows go first, before the head is locked
    n = len(pending)
    asked = time.perf_counter()
    last_seq, prev = session.execute(
        update(AuditHead)
        .where(AuditHead.id == 1)
        .values(last_seq=AuditHead.last_seq + n)
        .returning(AuditHead.last_seq, AuditHead.last_hash)
        .execution_options(synchronize_session=False)
    ).one()
    locked = time.perf_counter()  # the statement's answer: the lock is ours
    if session.info.get(_LOCKED_AT) is None:
        session.info[_LOCKED_AT] = locked
        LOCK_STATS.add_wait(locked - asked)
    seq = int(last_seq) - n
    rows = []
    for key, entry in pending:
        seq += 1
        entry.seq = seq
        entry.ts = utcnow().isoformat(timespec="microseconds")
        entry.prev_hash = prev
        entry.row_hash = prev = row_hash(key, entry)
        rows.append({c: getattr(entry, c) for c in _COLUMNS})
    head = (
        update(AuditHead)
        .where(AuditHead.id == 1)
        .values(last_hash=prev)
        .execution_options(synchronize_session=False)
    )
    if session.get_bind().dialect.name == "postgresql":
        # one round trip: the rows go in as a CTE of the head's update
        session.execute(head.add_cte(insert(AuditEntry).values(rows).cte("rows")))
    else:
        session.execute(insert(AuditEntry), rows)
        session.execute(head)
    return n


class _LockStats:
    """The last hold times of the chain's head lock in this process, and how long it waited
    for it (seconds). The hold is from the answer of the ``UPDATE`` that takes the lock to the
    end of the commit; the wait is that ``UPDATE``'s round trip (waiting for another writer's
    commit, and the statement itself)."""

    def __init__(self, keep: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._held: deque[float] = deque(maxlen=keep)
        self._wait: deque[float] = deque(maxlen=keep)

    def add(self, held_s: float) -> None:
        with self._lock:
            self._held.append(held_s)

    def add_wait(self, wait_s: float) -> None:
        with self._lock:
            self._wait.append(wait_s)

    def snapshot(self) -> tuple[list[float], list[float]]:
        with self._lock:
            return list(self._held), list(self._wait)

    def clear(self) -> None:
        with self._lock:
            self._held.clear()
            self._wait.clear()


LOCK_STATS = _LockStats()


def lock_hold_stats() -> dict[str, float]:
    """How long this process held the head lock per commit (n, p50_ms, p99_ms, max_ms) and
    waited for it (wait_p50_ms, wait_p99_ms, wait_max_ms)."""
    held, wait = (sorted(x) for x in LOCK_STATS.snapshot())

    def q(xs: list[float], f: float) -> float:
        return xs[min(len(xs) - 1, int(f * len(xs)))] * 1e3 if xs else 0.0

    return {
        "n": len(held),
        "p50_ms": q(held, 0.5),
        "p99_ms": q(held, 0.99),
        "max_ms": q(held, 1.0),
        "wait_p50_ms": q(wait, 0.5),
        "wait_p99_ms": q(wait, 0.99),
        "wait_max_ms": q(wait, 1.0),
    }


@event.listens_for(Session, "before_commit")
def _before_commit(session: Session) -> None:
    write_pending(session)


@event.listens_for(Session, "after_commit")
def _after_commit(session: Session) -> None:
    t0 = session.info.pop(_LOCKED_AT, None)
    if t0 is not None:
        LOCK_STATS.add(time.perf_counter() - t0)


@event.listens_for(Session, "after_soft_rollback")
def _after_rollback(session: Session, previous: Any) -> None:
    if previous.nested:  # a savepoint's rollback: the transaction's rows stay queued
        return
    session.info.pop(_LOCKED_AT, None)
    session.info.pop(_PENDING, None)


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
    before_seq: int | None = None,
    with_count: bool = True,
) -> tuple[list[AuditEntry], int]:
    """Rows matching every given filter, newest first, and how many match in all.

    ``action`` matches exactly or as a prefix ending in ``.`` (``"patient."``); ``since`` and
    ``until`` bound the UTC time (inclusive). ``before_seq`` (keyset pagination) keeps the rows
    older than that seq; the count is of every row matching the filters (-1 without
    ``with_count``: a cursor page does not count again). Without any filter it is the head's
    seq (every seq from 1 to it is a row of an intact chain), not a count of ten million rows.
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
    counted = (
        select(func.count()).select_from(AuditEntry).where(*conds)
        if conds
        else select(AuditHead.last_seq).where(AuditHead.id == 1)
    )
    count = session.execute(counted).scalar() if with_count else -1
    if before_seq is not None:
        conds.append(AuditEntry.seq < before_seq)
    rows = session.execute(
        select(AuditEntry).where(*conds).order_by(AuditEntry.seq.desc()).offset(skip).limit(limit)
    ).scalars()
    return list(rows), int(count or 0)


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
    rows_skipped: int = 0  # rows up to the starting anchor, verified before
    anchors: int = 0  # how many anchors were checked
    newest_anchor: Anchor | None = None  # the one with the highest seq
    warnings: list[str] = field(default_factory=list)  # e.g. no anchor to check against

    @property
    def ok(self) -> bool:
        """True when every row verifies, the head names the newest row and every anchor
        agrees (warnings do not count)."""
        return not self.problems


def _describe(e: Any) -> str:
    return f"seq {e.seq} ({e.ts}, {e.action} {e.target_type} {e.target_id or '-'})"


ProgressFn = Callable[[int, int], None]  # (rows checked, rows to check)


def verify(
    *,
    session: Session,
    key: bytes,
    batch: int = 5000,
    anchors: Sequence[Anchor] = (),
    start: Anchor | None = None,
    progress: ProgressFn | None = None,
) -> VerifyReport:
    """Walk the chain and report every changed, removed or inserted row; with ``anchors``,
    also a cut tail and rewritten rows (:func:`_check_anchors`).

    The rows are streamed in batches of ``batch`` (a server-side cursor on PostgreSQL), so the
    memory does not grow with the chain. ``start``, an anchor that verified before (its line's
    signature holds), begins the walk after its row: that row must still have the anchored
    hash, and anchors older than it are not checked again. ``progress`` is called after every
    batch with the rows checked so far and the rows to check (from the head's seq).
    """
    report = VerifyReport()
    anchored: dict[int, list[Anchor]] = {}
    first_seq = 0 if start is None else start.seq
    for a in anchors:
        if a.seq > first_seq:  # an anchor of the empty chain says nothing
            anchored.setdefault(a.seq, []).append(a)
    stored: dict[int, Any] = {}  # the anchored rows as they are
    last_row: Any = None
    head = session.execute(select(AuditHead).where(AuditHead.id == 1)).scalar_one_or_none()
    prev_hash = GENESIS_HASH  # row_hash of the last row that belongs to the chain
    prev_seq = 0
    if start is not None and start.seq > 0:
        at = session.execute(
            select(AuditEntry.__table__).where(AuditEntry.seq == start.seq)
        ).one_or_none()
        if at is None:
            report.problems.append(
                AuditProblem(
                    start.seq,
                    "removed",
                    f"the row of the starting anchor {start.describe()} was removed",
                )
            )
        elif at.row_hash != start.head_hash or row_hash(key, at) != at.row_hash:
            report.problems.append(
                AuditProblem(
                    start.seq,
                    "rewritten",
                    f"row {_describe(at)} is not the row of the starting anchor "
                    f"{start.describe()}: it was changed or rewritten; verify the full chain",
                )
            )
        prev_hash, prev_seq = start.head_hash, start.seq
        report.rows_skipped = start.seq
    total = max(0, (head.last_seq if head is not None else 0) - first_seq)
    rows = session.execute(
        select(AuditEntry.__table__).where(AuditEntry.seq > first_seq).order_by(AuditEntry.seq),
        execution_options={"yield_per": batch},
    )
    pending: Any = None  # a row that did not match its own hash

    def settle(bad: Any, next_prev_hash: str | None) -> None:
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
        if progress is not None and report.rows % batch == 0:
            progress(report.rows, total)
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
    if progress is not None:
        progress(report.rows, total)
    if anchored:
        _check_anchors(report, anchored, stored, last_row, first_seq)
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
    stored: dict[int, Any],
    last_row: Any,
    first_seq: int = 0,
) -> None:
    """Compare each anchor with the row it names.

    An anchored seq beyond the last row means the tail was cut (the anchor proves that row
    existed); an anchored row that is there with another hash means the chain was rewritten at
    or before it. An anchored row missing inside the chain is reported by the walk (removed).
    """
    everyone = [a for group in anchored.values() for a in group]
    report.anchors = len(everyone)
    report.newest_anchor = max(everyone, key=lambda a: (a.seq, a.at))
    end = last_row.seq if last_row is not None else first_seq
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
