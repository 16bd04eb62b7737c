"""Read latencies of a ten-year database (benchmarks/seed_ten_year.py) through the real API.

The API runs in this process (``create_app`` and Starlette's ``TestClient``: routing,
authentication, validation, the queries and the JSON, without a network hop) on the seeded
PostgreSQL database. Each list is asked ``--requests`` times (after 10 warm-up requests) at
places spread over the whole ten years, through keyset cursors made from random rows, so a
page deep in the past costs what the first page costs:

* patient search: ``GET /patients?q=`` a code prefix (``P-0123``) or a diagnosis word;
* session list: the first page, a deep cursor page, and one patient's sessions;
* trial list: a random session's trials;
* audit listing: the first page, a deep cursor page, and ``action=trial.start`` from a deep
  cursor.

Then ``verify`` of the newest day: :func:`server.domain.anchor.verify_anchored` with
``since_anchor`` (from the anchor the seed wrote at the start of the newest day), and the time
of a full verify when ``--full-verify`` is given. Targets: p99 <= 50 ms, verify of the newest
day <= 5 s. One run; the machine is shared (2 cores), so figures are of that run only; the
CPU time this process spent per request is printed beside each, as a figure the other loads of
the machine change less (the database server's CPU is not in it).

Usage::

    LIMPACT_SECRET_KEY=<key> .venv/bin/python benchmarks/bench_ten_year.py \\
        --database-url postgresql+psycopg://... --anchor /tmp/anchor.jsonl [--requests 200]
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy import func, select

from server.app import create_app
from server.core.config import Settings
from server.core.cursor import encode_cursor
from server.crud import auth as auth_crud
from server.crud import users as users_crud
from server.db.models import AuditHead, ClinicalSession, Patient
from server.domain.anchor import verify_anchored


def _percentiles(samples_s: list[float]) -> tuple[float, float, float]:
    ordered = sorted(samples_s)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return statistics.median(ordered) * 1e3, p99 * 1e3, ordered[-1] * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--database-url", required=True)
    ap.add_argument("--anchor", type=Path, required=True, help="the seed's anchor file")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--full-verify", action="store_true", help="also time a full verify")
    args = ap.parse_args(argv)
    secret = os.environ.get("LIMPACT_SECRET_KEY", "")
    rng = random.Random(16)
    work = Path(tempfile.mkdtemp(prefix="bench-10y-"))
    settings = Settings(
        data_dir=work,
        database_url=args.database_url,
        secret_key=SecretStr(secret),
        argon2_time_cost=1,
        argon2_memory_kib=8,
        argon2_parallelism=1,
        audit_anchor=work / "server_anchor.jsonl",  # the server's own start/stop anchors
    )
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        services = app.state.services
        with services.db.writer() as s:
            admin = users_crud.create_user(
                session=s,
                passwords=services.passwords,
                key=services.audit_key,
                actor=None,
                username=f"bench-{os.getpid()}",
                role="admin",
                password="bench-password-0123456789",
            )
            raw, _ = auth_crud.open_auth_session(
                session=s, keys=services.keys, user=admin, kind="bearer", lifetime_s=3600
            )
            s.commit()
        headers = {"Authorization": f"Bearer {raw}"}
        with services.db.reader() as s:
            n_patients = s.execute(select(func.count()).select_from(Patient)).scalar_one()
            n_sessions = s.execute(select(func.count()).select_from(ClinicalSession)).scalar_one()
            head = s.execute(select(AuditHead.last_seq)).scalar_one()
            sessions = s.execute(
                select(ClinicalSession.id, ClinicalSession.created_at, ClinicalSession.patient_id)
            ).all()
        print(
            f"database: {n_patients} patients, {n_sessions} sessions, {head} audit rows; "
            f"{args.requests} requests per list, API in-process (TestClient)"
        )

        def session_cursor() -> str:
            sid, created, _ = rng.choice(sessions)
            return encode_cursor("sessions", created.isoformat(), sid)

        cases: dict[str, Callable[[], str]] = {
            "patient search (code)": lambda: (
                f"/api/v1/patients?q=P-{rng.randrange(max(1, n_patients // 100)):04d}&limit=50"
            ),
            "patient search (diagnosis)": lambda: (
                f"/api/v1/patients?q={rng.choice(['stroke', 'injury', 'palsy'])}&limit=50"
            ),
            "session list (first page)": lambda: "/api/v1/sessions?limit=50",
            "session list (deep cursor)": lambda: (
                f"/api/v1/sessions?limit=50&cursor={session_cursor()}"
            ),
            "session list (one patient)": lambda: (
                f"/api/v1/sessions?limit=50&patient_id={rng.choice(sessions)[2]}"
            ),
            "trial list (one session)": lambda: (
                f"/api/v1/sessions/{rng.choice(sessions)[0]}/trials?limit=50"
            ),
            "audit listing (first page)": lambda: "/api/v1/audit?limit=50",
            "audit listing (deep cursor)": lambda: (
                f"/api/v1/audit?limit=50&cursor={encode_cursor('audit', rng.randrange(2, head))}"
            ),
            "audit listing (action, deep)": lambda: (
                "/api/v1/audit?limit=50&action=trial.start&cursor="
                + encode_cursor("audit", rng.randrange(2, head))
            ),
        }
        worst = 0.0
        for name, url_of in cases.items():
            for _ in range(10):
                assert client.get(url_of(), headers=headers).status_code == 200
            samples, cpu = [], []
            for _ in range(args.requests):
                url = url_of()
                t0, c0 = time.perf_counter(), time.process_time()
                r = client.get(url, headers=headers)
                samples.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                if r.status_code != 200:
                    raise SystemExit(f"{url}: {r.status_code} {r.text[:200]}")
            p50, p99, top = _percentiles(samples)
            worst = max(worst, p99)
            print(
                f"  {name:30s} p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  max {top:6.1f} ms  "
                f"(this process's CPU per request: p50 {statistics.median(cpu) * 1e3:5.1f} ms)"
            )
        print(f"worst p99 {worst:.1f} ms (target <= 50 ms): {'ok' if worst <= 50 else 'MISSED'}")

        anchor_key = services.anchor.key
        t0 = time.perf_counter()
        with services.db.reader() as s:
            day = verify_anchored(
                session=s,
                key=services.audit_key,
                anchor_path=args.anchor,
                anchor_key=anchor_key,
                since_anchor=True,
            )
        took = time.perf_counter() - t0
        print(
            f"verify of the newest day (--since-anchor): {day.rows} rows in {took:.2f} s, "
            f"ok={day.ok} (target <= 5 s): {'ok' if took <= 5 and day.ok else 'MISSED'}"
        )
        if args.full_verify:
            t0 = time.perf_counter()
            with services.db.reader() as s:
                full = verify_anchored(
                    session=s,
                    key=services.audit_key,
                    anchor_path=args.anchor,
                    anchor_key=anchor_key,
                )
            took = time.perf_counter() - t0
            print(
                f"full verify: {full.rows} rows in {took:.1f} s "
                f"({full.rows / took:,.0f} rows/s), ok={full.ok}"
            )
        for p in day.problems[:5]:
            print(f"  problem: {p.message}", file=sys.stderr)
    services.db.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
