"""The database: migrations are the schema, pragmas, the append-only audit table, concurrency."""

from __future__ import annotations

import shutil
import threading
from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from server.db.engine import Database
from server.db.migrate import current_revision, head_revision
from server.db.models import Base
from server.domain import audit


def test_migrated_schema_matches_the_models(db_url: str) -> None:
    db = Database.open(db_url)
    try:
        assert current_revision(db.engine) == head_revision()
        with db.engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
    finally:
        db.close()


def test_sqlite_runs_wal_with_full_sync_and_foreign_keys(
    tmp_path: Path, sqlite_template: Path
) -> None:
    shutil.copy(sqlite_template, tmp_path / "x.db")
    db = Database.open(f"sqlite:///{tmp_path / 'x.db'}")
    try:
        with db.reader() as s:
            assert s.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert s.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL
            assert s.execute(text("PRAGMA foreign_keys")).scalar() == 1
    finally:
        db.close()


def test_the_database_refuses_to_change_or_delete_audit_rows(db_url: str) -> None:
    db = Database.open(db_url)
    key = b"k" * 32
    try:
        with db.writer() as s:
            audit.append(session=s, key=key, user=None, action="test.one", target_type="test")
            s.commit()
        for sql in ("UPDATE audit_log SET action = 'forged'", "DELETE FROM audit_log"):
            with db.writer() as s, pytest.raises(DBAPIError, match="append-only"):
                s.execute(text(sql))
                s.commit()
        with db.reader() as s:
            assert s.execute(text("SELECT action FROM audit_log")).scalars().all() == ["test.one"]
    finally:
        db.close()


def test_concurrent_appends_form_one_valid_chain(db_url: str) -> None:
    db = Database.open(db_url)
    key = b"k" * 32
    errors: list[BaseException] = []

    def writer(n: int) -> None:
        try:
            for i in range(10):
                with db.writer() as s:
                    audit.append(
                        session=s, key=key, user=None, action=f"t.{n}.{i}", target_type="test"
                    )
                    s.commit()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert errors == []
        with db.reader() as s:
            report = audit.verify(session=s, key=key)
        assert report.ok, report.problems
        assert report.rows == 40 and report.head_seq == 40
    finally:
        db.close()


def test_the_pool_keeps_a_connection_per_worker_thread(db_url: str) -> None:
    """32 readers at once, twice: the second round reuses the first round's connections. With
    the old pool of 10, 22 of them were closed and opened again every round, and a new SQLite
    connection with its pragmas costs more than the read it serves."""
    from sqlalchemy import event

    db = Database.open(db_url)
    opened: list[int] = []
    event.listen(db.engine, "connect", lambda *_: opened.append(1))
    try:

        def round_of(n: int) -> int:
            before = len(opened)
            barrier = threading.Barrier(n)

            def read() -> None:
                with db.reader() as s:
                    s.execute(text("SELECT 1")).all()
                    barrier.wait(timeout=30)  # all n hold a connection at once

            threads = [threading.Thread(target=read) for _ in range(n)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(timeout=60)
            return len(opened) - before

        assert round_of(32) == 32
        assert round_of(32) == 0
    finally:
        db.close()
