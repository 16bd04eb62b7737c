"""Seed a ten-year LIMPACT database on PostgreSQL, for benchmarks/bench_ten_year.py.

What a clinic with 10 stations writes in ten years, at ``--scale 1``: 20 000 patients,
200 000 sessions (spread evenly over ``--days``, each at one of 10 stations, run by that
station's operator), 1 000 000 trials (5 per session, of the built-in protocols) and
10 000 000 audit rows (50 per session: the session's, its checklists', fits' and trials'
writes, a second apart from the session's start) forming a VALID chain under the installation
key. ``--scale 0.01`` makes 1 % of it.

Fast: the tables are written with COPY (``psycopg`` ``cursor.copy``), the secondary indexes of
the big tables are dropped before and rebuilt after (their definitions are read from
``pg_indexes``, so they stay exactly the migration's). Progress goes to stderr.

It also writes the anchor file ``--anchor`` (the signed head, server/domain/anchor.py) the way
a server does once a day: one anchor at the last row before the newest day, so that
``limpact audit verify --since-anchor`` reads the newest day only.

Usage::

    LIMPACT_SECRET_KEY=<installation key> .venv/bin/python benchmarks/seed_ten_year.py \\
        --database-url postgresql+psycopg://user@host/limpact_10y --anchor /tmp/anchor.jsonl \\
        [--scale 0.1] [--days 3650]

The database must be empty (a new one); it is migrated here. The key is read from
``LIMPACT_SECRET_KEY`` or ``--secret-key-file`` and is never stored.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import random
import sys
import time
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import psycopg
from sqlalchemy import create_engine, select
from sqlalchemy.orm import Session

from server.crud.protocols import seed_builtins
from server.db.migrate import upgrade
from server.db.models import AuditHead, Protocol
from server.domain.anchor import AnchorWriter, anchor_key
from server.domain.audit import audit_key, canonical_json, row_hash

STATIONS = 10
PATIENTS = 20_000
SESSIONS = 200_000
TRIALS_PER_SESSION = 5
AUDIT_PER_SESSION = 50
_ACTIONS = (
    ["session.create", "checklist.start"]
    + ["checklist.step"] * 12
    + ["checklist.complete", "fit.create", "session.update"]
    + ["trial.start", "trial.running", "trial.end", "trial.recorded"] * TRIALS_PER_SESSION
    + ["session.event"] * 9
    + ["checklist.start", "checklist.step", "checklist.complete", "session.close"]
)
assert len(_ACTIONS) == AUDIT_PER_SESSION
_DIAGNOSES = (
    "ischaemic stroke",
    "haemorrhagic stroke",
    "spinal cord injury C6",
    "traumatic brain injury",
    "cerebral palsy",
    "multiple sclerosis",
)


class Progress:
    """``seed: <what> N of M (P %), R rows/s`` on stderr at most every 2 s."""

    def __init__(self, what: str, total: int) -> None:
        self.what, self.total = what, total
        self.t0 = self.last = time.monotonic()

    def __call__(self, done: int, final: bool = False) -> None:
        now = time.monotonic()
        if not final and now - self.last < 2.0:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        sys.stderr.write(
            f"seed: {self.what} {done} of {self.total} "
            f"({100.0 * done / max(self.total, 1):.1f} %), {rate:,.0f} rows/s\n"
        )


def _conninfo(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://", 1)


def _drop_indexes(cur: psycopg.Cursor[Any], tables: list[str]) -> list[str]:
    """Drop the secondary (non-constraint) indexes of ``tables``; their definitions."""
    cur.execute(
        "SELECT indexname, indexdef FROM pg_indexes WHERE tablename = ANY(%s) AND indexname NOT IN "
        "(SELECT conname FROM pg_constraint)",
        (tables,),
    )
    defs = cur.fetchall()
    for name, _ in defs:
        cur.execute(f'DROP INDEX "{name}"')
    return [d for _, d in defs]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--database-url", required=True, help="postgresql+psycopg://... (empty)")
    ap.add_argument("--secret-key-file", type=Path, help="the installation key (else env)")
    ap.add_argument("--anchor", type=Path, required=True, help="the anchor file to write")
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the full size")
    ap.add_argument("--days", type=int, default=3650, help="the span of the data (days)")
    ap.add_argument("--seed", type=int, default=16)
    args = ap.parse_args(argv)
    if not 0 < args.scale <= 1:
        ap.error(f"--scale {args.scale} is out of range; allowed: 0 < scale <= 1")
    secret = (
        args.secret_key_file.read_text().strip()
        if args.secret_key_file
        else os.environ.get("LIMPACT_SECRET_KEY", "")
    )
    if len(secret) < 32:
        ap.error("the installation key is missing or short: set LIMPACT_SECRET_KEY")
    key = audit_key(secret)
    rng = random.Random(args.seed)
    n_patients = max(10, round(PATIENTS * args.scale))
    n_sessions = max(10, round(SESSIONS * args.scale))
    t_start = time.monotonic()

    engine = create_engine(args.database_url)
    upgrade(engine)
    with Session(engine) as s:
        if s.execute(select(AuditHead.last_seq)).scalar_one() != 0:
            ap.error(f"{args.database_url} is not empty; allowed: a new database")
        seed_builtins(session=s, key=key)  # through the chain, as a server does
        s.commit()
        protocol_ids = list(s.execute(select(Protocol.id)).scalars())
    engine.dispose()

    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    begin = now - dt.timedelta(days=args.days)
    span_s = (now - begin).total_seconds()
    with psycopg.connect(_conninfo(args.database_url)) as conn, conn.cursor() as cur:
        cur.execute("SELECT last_seq, last_hash FROM audit_head WHERE id = 1")
        seq, prev = cur.fetchone() or (0, "")
        dropped = _drop_indexes(cur, ["audit_log", "clinical_sessions", "trials", "patients"])

        stations = [f"station-{i + 1:02d}" for i in range(STATIONS)]
        operators = [(str(uuid.uuid4()), f"op-{st}") for st in stations]
        with cur.copy(
            "COPY users (id, username, role, password_hash, is_active, must_change_password, "
            "created_at, updated_at) FROM STDIN"
        ) as copy:
            for uid, name in operators:
                copy.write_row((uid, name, "operator", "!seeded", True, False, begin, begin))

        patients = []
        prog = Progress("patients", n_patients)
        with cur.copy(
            "COPY patients (id, code, birth_year, sex, body_mass_kg, height_m, affected_side, "
            "diagnosis, diagnosis_date, fugl_meyer_ue, modified_ashworth, passive_rom_rad, "
            "notes, created_at, updated_at) FROM STDIN"
        ) as copy:
            for i in range(n_patients):
                pid = str(uuid.uuid4())
                created = begin + dt.timedelta(seconds=span_s * i / n_patients)
                patients.append((pid, created))
                copy.write_row(
                    (
                        pid,
                        f"P-{i:06d}",
                        rng.randint(1940, 2010),
                        rng.choice(("female", "male")),
                        round(rng.uniform(45, 110), 1),
                        round(rng.uniform(1.5, 1.95), 2),
                        rng.choice(("left", "right")),
                        rng.choice(_DIAGNOSES),
                        None,
                        rng.randint(10, 60),
                        None,
                        None,
                        "",
                        created,
                        created,
                    )
                )
                prog(i + 1)
        prog(n_patients, final=True)

        sessions = []
        prog = Progress("sessions", n_sessions)
        with cur.copy(
            "COPY clinical_sessions (id, patient_id, operator_id, station, status, notes, "
            "created_at, updated_at, closed_at) FROM STDIN"
        ) as copy:
            for i in range(n_sessions):
                created = begin + dt.timedelta(seconds=span_s * (i + 0.5) / n_sessions)
                # a patient who exists by then
                limit = max(1, int(n_patients * (i + 1) / n_sessions))
                pid = patients[rng.randrange(limit)][0]
                k = rng.randrange(STATIONS)
                sid = str(uuid.uuid4())
                closed = created + dt.timedelta(hours=1)
                last = i >= n_sessions - STATIONS  # the newest ones are open
                sessions.append((sid, created, k, pid))
                copy.write_row(
                    (
                        sid,
                        pid,
                        operators[k][0],
                        stations[k],
                        "open" if last else "closed",
                        "",
                        created,
                        created if last else closed,
                        None if last else closed,
                    )
                )
                prog(i + 1)
        prog(n_sessions, final=True)

        n_trials = n_sessions * TRIALS_PER_SESSION
        prog = Progress("trials", n_trials)
        trial_ids: list[list[str]] = []
        with cur.copy(
            "COPY trials (id, session_id, protocol_id, run, status, reason, faults, started_by, "
            "started_at, ended_at, seed, mode, limits, events, n_samples, samples_played, "
            "recording_path, recording_format, samples_recorded, lost_samples, "
            "recording_complete, recording_bytes) FROM STDIN"
        ) as copy:
            n = 0
            for sid, created, k, _pid in sessions:
                ids = []
                for run in range(1, TRIALS_PER_SESSION + 1):
                    tid = str(uuid.uuid4())
                    ids.append(tid)
                    start = created + dt.timedelta(minutes=5 + 8 * run)
                    copy.write_row(
                        (
                            tid,
                            sid,
                            rng.choice(protocol_ids),
                            run,
                            "completed",
                            "",
                            "[]",
                            operators[k][0],
                            start,
                            start + dt.timedelta(seconds=30),
                            run,
                            "torque",
                            "{}",
                            "[]",
                            30_000,
                            30_000,
                            f"recordings/{sid}/run-{run:02d}.arrows",
                            "arrow-ipc-stream+zstd",
                            30_000,
                            0,
                            True,
                            2_100_000,
                        )
                    )
                    n += 1
                    prog(n)
                trial_ids.append(ids)
        prog(n_trials, final=True)

        n_audit = n_sessions * AUDIT_PER_SESSION
        prog = Progress("audit rows (chained)", n_audit)
        newest_day = now - dt.timedelta(days=1)
        anchor_seq: tuple[int, str, dt.datetime] | None = None
        row = SimpleNamespace()
        with cur.copy(
            "COPY audit_log (seq, ts, user_id, username, action, target_type, target_id, "
            "before_json, after_json, reason, prev_hash, row_hash) FROM STDIN"
        ) as copy:
            n = 0
            for (sid, created, k, pid), tids in zip(sessions, trial_ids, strict=True):
                uid, uname = operators[k]
                for j, action in enumerate(_ACTIONS):
                    ts = created + dt.timedelta(seconds=j)
                    if ts >= newest_day and anchor_seq is None:
                        anchor_seq = (seq, prev, ts)
                    kind = action.split(".")[0]
                    target = tids[min(j // 4, TRIALS_PER_SESSION - 1)] if kind == "trial" else sid
                    after = canonical_json(
                        {"session_id": sid, "patient_id": pid, "station": k + 1, "step": j}
                    )
                    seq += 1
                    row.ts = ts.isoformat(timespec="microseconds")
                    row.user_id, row.username = uid, uname
                    row.action, row.target_type = action, kind
                    row.target_id, row.before_json, row.after_json = target, None, after
                    row.reason, row.prev_hash = None, prev
                    prev = row_hash(key, row)
                    copy.write_row(
                        (seq, row.ts, uid, uname, action, kind, target, None, after, None,
                         row.prev_hash, prev)
                    )  # fmt: skip
                    n += 1
                    prog(n)
        prog(n_audit, final=True)
        cur.execute("UPDATE audit_head SET last_seq = %s, last_hash = %s WHERE id = 1", (seq, prev))
        t_idx = time.monotonic()
        for i, definition in enumerate(dropped):
            cur.execute(definition)
            sys.stderr.write(f"seed: index {i + 1} of {len(dropped)} rebuilt\n")
        sys.stderr.write(f"seed: indexes rebuilt in {time.monotonic() - t_idx:.0f} s\n")
        conn.commit()
        conn.autocommit = True
        cur.execute("VACUUM ANALYZE")
    writer = AnchorWriter(args.anchor, anchor_key(secret))
    if anchor_seq is not None:
        a_seq, a_hash, a_at = anchor_seq
        writer.write(seq=a_seq, head_hash=a_hash, why="daily", at=a_at)
    elapsed = time.monotonic() - t_start
    print(
        f"seeded {n_patients} patients, {n_sessions} sessions, {n_trials} trials, {seq} audit "
        f"rows (head seq {seq}) in {elapsed:.0f} s; anchor at seq "
        f"{anchor_seq[0] if anchor_seq else '-'} in {args.anchor}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
