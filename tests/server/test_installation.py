"""The installation key's check (server/domain/installation.py) and the start-up lock
(server/db/migrate.py), in process, on SQLite and PostgreSQL: who may make a key, what
refuses, the fingerprint, an earlier version's database, the lock serializing two starts."""

from __future__ import annotations

import hashlib
import hmac
import io
import secrets
import sys
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select, text

from server.cli import main
from server.core.config import InsecureSecretError
from server.db.engine import Database
from server.db.migrate import (
    INSTALLATION_LOCK_KEY,
    InstallationLockTimeoutError,
    installation_lock,
)
from server.db.models import AuditEntry, Installation
from server.domain import audit
from server.domain.installation import (
    InstallationRefusedError,
    check_installation,
    key_fingerprint,
    open_installation,
)
from tests.server.conftest import make_settings


def _rows(db: Database) -> int:
    with db.reader() as s:
        return int(s.execute(select(func.count()).select_from(AuditEntry)).scalar_one())


def test_the_fingerprint_is_the_documented_hmac_and_never_the_key() -> None:
    key = secrets.token_urlsafe(32)
    fp = key_fingerprint(key)
    assert (
        fp == hmac.new(key.encode(), b"limpact installation key fingerprint", "sha256").hexdigest()
    )
    assert len(fp) == 64 and key not in fp and fp != hashlib.sha256(key.encode()).hexdigest()


def test_own_database_is_the_data_directorys_sqlite_file_only(tmp_path: Path) -> None:
    data = tmp_path / "d"
    assert make_settings(data, None).own_database
    assert make_settings(data, f"sqlite:///{data / 'limpact.db'}").own_database
    assert not make_settings(data, f"sqlite:///{tmp_path / 'other.db'}").own_database
    assert not make_settings(data, "postgresql://u:p@127.0.0.1/x").own_database


def test_secret_without_create_names_what_is_missing_and_makes_nothing(tmp_path: Path) -> None:
    s = make_settings(tmp_path / "d", "postgresql://u:p@127.0.0.1/x")
    with pytest.raises(InsecureSecretError, match="LIMPACT_SECRET_KEY is not set") as info:
        s.secret(create=False)
    assert str(tmp_path / "d" / "secret_key") in str(info.value)
    assert not (tmp_path / "d" / "secret_key").exists()


def test_first_start_records_the_key_then_another_key_or_none_is_refused(
    tmp_path: Path, db_url: str
) -> None:
    key = secrets.token_urlsafe(32)
    first = make_settings(tmp_path / "a", db_url, secret_key=key)
    db = Database.open(db_url)
    try:
        got = open_installation(db, first, what="server")
        assert got.recorded and not got.created_key and got.source == "LIMPACT_SECRET_KEY"
        with db.reader() as s:
            row = s.get(Installation, 1)
            assert row is not None and row.key_fingerprint == key_fingerprint(key)
            assert "server on" in row.created_by
        again = open_installation(db, make_settings(tmp_path / "b", db_url, secret_key=key))
        assert not again.recorded and again.fingerprint == got.fingerprint

        other = secrets.token_urlsafe(32)
        with pytest.raises(InstallationRefusedError) as info:
            open_installation(db, make_settings(tmp_path / "c", db_url, secret_key=other))
        msg = str(info.value)
        assert "\n" not in msg
        assert key_fingerprint(other)[:16] in msg and key_fingerprint(key)[:16] in msg
        assert "LIMPACT_SECRET_KEY" in msg and "docs/installation.md" in msg

        with pytest.raises(InstallationRefusedError, match="has no installation key") as info:
            open_installation(db, make_settings(tmp_path / "d", db_url), create_key=True)
        assert key_fingerprint(key)[:16] in str(info.value)
        assert not (tmp_path / "d" / "secret_key").exists()  # not even limpact serve makes one
    finally:
        db.close()


def test_only_serve_makes_the_key_of_an_empty_shared_database(tmp_path: Path, db_url: str) -> None:
    db = Database.open(db_url)
    try:
        command = make_settings(tmp_path / "cmd", db_url)
        if command.own_database:  # pragma: no cover - db_url is never the data dir's own file
            pytest.fail("expected a shared database")
        with pytest.raises(InstallationRefusedError, match="only the first limpact serve"):
            open_installation(db, command, what="command")
        assert not (tmp_path / "cmd" / "secret_key").exists()
        with db.reader() as s:
            assert s.get(Installation, 1) is None
        serve = make_settings(tmp_path / "srv", db_url)
        got = open_installation(db, serve, create_key=True, what="server")
        assert got.created_key and got.recorded
        assert got.source == str(tmp_path / "srv" / "secret_key")
        assert key_fingerprint((tmp_path / "srv" / "secret_key").read_text().strip()) == (
            got.fingerprint
        )
    finally:
        db.close()


def test_the_own_sqlite_database_makes_its_key_on_first_start_only(tmp_path: Path) -> None:
    data = tmp_path / "d"
    data.mkdir()
    settings = make_settings(data, None)
    db = Database.open(settings.sqlalchemy_url)
    try:
        got = open_installation(db, settings)  # a command on a fresh data directory
        assert got.created_key and got.recorded
        (data / "secret_key").unlink()  # the key lost: never replaced by a new one
        with pytest.raises(InstallationRefusedError, match=got.shown):
            open_installation(db, settings)
        assert not (data / "secret_key").exists()
    finally:
        db.close()


def test_a_database_of_an_earlier_version_takes_only_the_key_that_signed_it(
    tmp_path: Path, db_url: str
) -> None:
    key = secrets.token_urlsafe(32)
    db = Database.open(db_url)
    try:
        with db.writer() as s:  # rows of a version before the fingerprint
            for i in range(3):
                audit.append(
                    session=s, key=audit.audit_key(key), user=None, action=f"x.{i}", target_type="t"
                )
            s.commit()
        wrong = make_settings(tmp_path / "w", db_url, secret_key=secrets.token_urlsafe(32))
        with pytest.raises(InstallationRefusedError, match="did not sign"):
            open_installation(db, wrong)
        with pytest.raises(InstallationRefusedError, match="earlier version"):
            open_installation(db, make_settings(tmp_path / "n", db_url), create_key=True)
        with db.reader() as s:
            assert s.get(Installation, 1) is None
        got = open_installation(db, make_settings(tmp_path / "r", db_url, secret_key=key))
        assert got.recorded
    finally:
        db.close()


def test_check_installation_writes_nothing_when_it_refuses(tmp_path: Path, db_url: str) -> None:
    db = Database.open(db_url)
    try:
        open_installation(db, make_settings(tmp_path / "a", db_url, secret_key="k" * 40))
        before = _rows(db)
        with db.writer() as s, pytest.raises(InstallationRefusedError):
            check_installation(
                session=s, settings=make_settings(tmp_path / "b", db_url, secret_key="j" * 40)
            )
        assert _rows(db) == before
    finally:
        db.close()


def test_the_start_up_lock_serializes_two_starts(db_url: str) -> None:
    db = Database.open(db_url)
    inside: list[float] = []
    try:

        def start() -> None:
            with installation_lock(db.engine):
                inside.append(time.monotonic())
                time.sleep(0.3)
                inside.append(time.monotonic())

        threads = [threading.Thread(target=start) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
    finally:
        db.close()
    assert len(inside) == 4
    if db_url.startswith("postgresql"):  # SQLite needs no lock (one server per data directory)
        # One after the other: the second entered after the first left.
        assert inside[2] >= inside[1]
    again = Database.open(db_url)
    try:
        t0 = time.monotonic()
        with installation_lock(again.engine, wait_s=1.0):
            pass  # released: taken again at once
        assert time.monotonic() - t0 < 1.0
    finally:
        again.close()


def test_cli_commands_given_a_database_url_refuse_in_one_line(
    tmp_path: Path,
    db_url: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    for name in ("LIMPACT_DATABASE_URL", "LIMPACT_SECRET_KEY", "LIMPACT_DATA_DIR"):
        monkeypatch.delenv(name, raising=False)
    for name, value in (("TIME_COST", "1"), ("MEMORY_KIB", "8"), ("PARALLELISM", "1")):
        monkeypatch.setenv(f"LIMPACT_ARGON2_{name}", value)
    data = tmp_path / "d"
    where = ["--data-dir", str(data), "--database-url", db_url]
    monkeypatch.setattr(sys, "stdin", io.StringIO("a-long-password-1\n"))
    assert main(["user", "add", "ann", "--role", "viewer", *where]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("limpact: refused: ")
    assert str(data / "secret_key") in err and not (data / "secret_key").exists()
    assert main(["audit", "verify", *where]) == 2
    assert capsys.readouterr().err.startswith("limpact: refused: ")
    key = secrets.token_urlsafe(32)
    monkeypatch.setenv("LIMPACT_SECRET_KEY", key)
    monkeypatch.setattr(sys, "stdin", io.StringIO("a-long-password-1\n"))
    assert main(["user", "add", "ann", "--role", "viewer", *where]) == 0
    monkeypatch.setenv("LIMPACT_SECRET_KEY", secrets.token_urlsafe(32))
    capsys.readouterr()
    assert main(["user", "list", *where]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and key_fingerprint(key)[:16] in err
    assert "not the one the database was created with" in err


def test_an_unreachable_database_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LIMPACT_SECRET_KEY", secrets.token_urlsafe(32))
    url = "postgresql://nobody:x@127.0.0.1:1/none?connect_timeout=2"
    assert main(["user", "list", "--data-dir", str(tmp_path), "--database-url", url]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("limpact: error: the database: ")
    assert "Traceback" not in err


def test_a_start_that_waits_too_long_for_the_lock_gives_up_naming_the_holder(
    db_url: str,
) -> None:
    if not db_url.startswith("postgresql"):
        pytest.skip("SQLite takes no start-up lock")
    db = Database.open(db_url)
    try:
        with db.engine.connect() as holder:
            holder.execute(
                text("SELECT pg_advisory_lock(:k)"), {"k": INSTALLATION_LOCK_KEY}
            ).scalar_one()
            pid = holder.execute(text("SELECT pg_backend_pid()")).scalar_one()
            t0 = time.monotonic()
            with (
                pytest.raises(InstallationLockTimeoutError, match=f"pid {pid}\\)"),
                installation_lock(db.engine, wait_s=0.5),
            ):
                pytest.fail("the lock was taken while another connection held it")
            assert 0.4 < time.monotonic() - t0 < 5.0
            holder.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": INSTALLATION_LOCK_KEY})
    finally:
        db.close()
