"""One audit chain for three stations writing at once on one PostgreSQL: every write lands in
the chain, the chain verifies, and each server records how long it held the chain's head lock
(``GET /audit/lock``; the bound on it is asserted by benchmarks/bench_stations.py, not here)."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable

from sqlalchemy import func, select

from server.db.engine import Database
from server.db.models import AuditEntry
from server.domain.audit import audit_key, verify
from tests.server.live import LiveServer


def test_three_stations_write_one_chain_that_verifies(
    stations: Callable[..., list[LiveServer]], pg_database: str, installation_key: str
) -> None:
    servers = stations(3, controllers=0)
    db = Database.open(pg_database, read_cache_rows=0)
    try:
        with db.reader() as s:
            before = s.execute(select(func.count()).select_from(AuditEntry)).scalar_one()
        errors: list[BaseException] = []
        sessions: list[str] = []

        def load(i: int, server: LiveServer) -> None:
            try:
                for j in range(4):
                    sessions.append(server.ready_session(f"CHAIN-{i}-{j}"))
            except BaseException as exc:  # reported below
                errors.append(exc)

        threads = [threading.Thread(target=load, args=(i, s)) for i, s in enumerate(servers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        assert not errors, errors
        assert len(sessions) == 12
        with db.reader() as s:
            report = verify(session=s, key=audit_key(installation_key))
            after = s.execute(select(func.count()).select_from(AuditEntry)).scalar_one()
            creates = s.execute(
                select(func.count())
                .select_from(AuditEntry)
                .where(AuditEntry.action == "session.create")
            ).scalar_one()
        assert report.ok, [p.message for p in report.problems]
        assert report.rows == after and after > before + 12 * 3  # patient, session, fit, ...
        assert creates >= 12
        for server in servers:
            r = server.api().get("/audit/lock")
            assert r.status_code == 200, r.text
            held = r.json()
            assert held["n"] > 0 and 0 < held["p50_ms"] <= held["p99_ms"] <= held["max_ms"]
            print(f"head lock held by {server.station}: {json.dumps(held)}")
    finally:
        db.close()
