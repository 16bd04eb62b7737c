"""One installation key (issue 16, defects 4 and 5): stations of one database share one key.

The database stores a fingerprint of the key it was created with (docs/installation.md:
HMAC-SHA256 of a fixed label under the key, shown as its first 16 hex digits). A server whose
key differs refuses to start, in one line naming both fingerprints; with the same key, a token
from one station works on another and one station's audit rows verify on the other. Commands
given only the database URL never invent a key: they refuse, and write nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import os
import secrets
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.server.live import ROOT, LiveServer, ServerExitedError, wait_for

#: The label of the fingerprint, as docs/installation.md gives it (an operator can work the
#: fingerprint of a key out by hand with it).
LABEL = b"limpact installation key fingerprint"


#: How long a start may take (a shared 2-core machine under load; what is tested is not speed).
START_S = 300.0


@pytest.fixture
def station(
    tmp_path: Path, pg_database: str, installation_key: str
) -> Iterator[Callable[[str], LiveServer]]:
    """Start a station (no controller) with the installation's key; all stopped at the end."""
    started: list[LiveServer] = []

    def start(name: str) -> LiveServer:
        s = LiveServer(
            tmp_path / name, database_url=pg_database, secret_key=installation_key,
            controller=False,
        )  # fmt: skip
        started.append(s)
        return s.start(timeout_s=START_S)

    yield start
    for s in reversed(started):
        with contextlib.suppress(Exception):
            s.stop()


def fingerprint(key: str) -> str:
    return hmac.new(key.encode(), LABEL, hashlib.sha256).hexdigest()[:16]


def _limpact(env: dict[str, str], *args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        cwd=ROOT,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _bare_env(database_url: str, key: str | None = None) -> dict[str, str]:
    """The environment of a command run on another host: the database URL, maybe the key."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIMPACT_")}
    env["LIMPACT_DATABASE_URL"] = database_url
    if key is not None:
        env["LIMPACT_SECRET_KEY"] = key
    return env


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}: {stderr[-2000:]}"
    assert "Traceback" not in stderr
    return lines[0]


def _audit_rows(database_url: str) -> int:
    engine = create_engine(database_url.replace("postgresql://", "postgresql+psycopg://", 1))
    try:
        with engine.connect() as c:
            return int(c.execute(text("SELECT count(*) FROM audit_log")).scalar_one())
    finally:
        engine.dispose()


def _refusal_line(log: str) -> str:
    refusals = [line for line in log.splitlines() if "refused" in line]
    assert len(refusals) == 1, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    return refusals[0]


def test_a_server_with_another_key_refuses_to_start_naming_both_fingerprints(
    station: Callable[[str], LiveServer],
    tmp_path: Path,
    pg_database: str,
    installation_key: str,
) -> None:
    a = station("a")
    # B's account is made with the installation's key; then B is started with another one.
    b = LiveServer(
        tmp_path / "b", database_url=pg_database, secret_key=installation_key, controller=False
    )
    other = secrets.token_urlsafe(32)
    b.env["LIMPACT_SECRET_KEY"] = other
    try:
        with pytest.raises(ServerExitedError) as exited:
            b.start(timeout_s=START_S)
    finally:
        b.stop()
    assert exited.value.code != 0
    line = _refusal_line(exited.value.log)
    assert fingerprint(other) in line and fingerprint(installation_key) in line, line
    assert "LIMPACT_SECRET_KEY" in line and "docs/installation.md" in line, line

    # The default set-up (each data directory its own secret): no key at all. It refuses too,
    # and makes no key file of its own.
    c = LiveServer(
        tmp_path / "c", database_url=pg_database, secret_key=installation_key, controller=False
    )
    del c.env["LIMPACT_SECRET_KEY"]
    try:
        with pytest.raises(ServerExitedError) as exited:
            c.start(timeout_s=START_S)
    finally:
        c.stop()
    line = _refusal_line(exited.value.log)
    assert "LIMPACT_SECRET_KEY" in line and str(c.data / "secret_key") in line, line
    assert fingerprint(installation_key) in line, line
    assert not (c.data / "secret_key").exists()
    assert a.api().get("/patients").status_code == 200  # A is unharmed


def test_with_the_same_key_a_token_and_the_audit_rows_cross_stations(
    station: Callable[[str], LiveServer],
) -> None:
    a, b = station("a"), station("b")
    a.post("/patients", json={**_patient(), "code": "KEY-A1"})
    token = a.api().headers["Authorization"]
    r = httpx.get(f"{b.base}/patients", headers={"Authorization": token}, timeout=30)
    assert r.status_code == 200, r.text
    assert "KEY-A1" in r.text
    done = _limpact(b.env, "audit", "verify", "--data-dir", str(b.data))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "audit trail ok" in done.stdout and "changed" not in done.stdout


def _patient() -> dict[str, object]:
    from tests.server.live import PATIENT

    return dict(PATIENT)


def test_commands_given_only_the_database_url_refuse_and_write_nothing(
    station: Callable[[str], LiveServer],
    tmp_path: Path,
    pg_database: str,
    installation_key: str,
) -> None:
    a = station("a")
    a.post("/patients", json={**_patient(), "code": "KEY-B1"})
    rows = _audit_rows(pg_database)
    elsewhere = tmp_path / "elsewhere"  # another host's data directory: no key file

    done = _limpact(_bare_env(pg_database), "audit", "verify", "--data-dir", str(elsewhere))
    assert done.returncode != 0
    line = _one_line(done.stderr)
    assert "LIMPACT_SECRET_KEY" in line and str(elsewhere / "secret_key") in line, line
    assert "changed" not in done.stdout

    pw = tmp_path / "pw"
    pw.write_text("a-long-enough-password-1\n")
    done = _limpact(
        _bare_env(pg_database),
        "user", "add", "intruder", "--role", "admin", "--password-file", str(pw),
        "--data-dir", str(elsewhere),
    )  # fmt: skip
    assert done.returncode != 0
    line = _one_line(done.stderr)
    assert "LIMPACT_SECRET_KEY" in line, line
    assert not (elsewhere / "secret_key").exists()

    # A wrong key: a mismatch, not every row "changed"; nothing written.
    wrong = _bare_env(pg_database, secrets.token_urlsafe(32))
    done = _limpact(wrong, "audit", "verify", "--data-dir", str(elsewhere))
    assert done.returncode != 0
    line = _one_line(done.stderr)
    assert fingerprint(installation_key) in line and "changed" not in done.stdout, line
    done = _limpact(
        wrong,
        "user", "add", "intruder", "--role", "admin", "--password-file", str(pw),
        "--data-dir", str(elsewhere),
    )  # fmt: skip
    assert done.returncode != 0
    _one_line(done.stderr)

    assert _audit_rows(pg_database) == rows
    right = _bare_env(pg_database, installation_key)
    done = _limpact(right, "audit", "verify", "--data-dir", str(elsewhere))
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"audit trail ok: {rows} rows" in done.stdout
    done = _limpact(right, "user", "list", "--data-dir", str(elsewhere))
    assert done.returncode == 0 and "intruder" not in done.stdout, done.stdout + done.stderr


def test_the_first_server_of_an_empty_installation_makes_the_key_and_says_where(
    tmp_path: Path, postgres_server: str
) -> None:
    from tests.server.multi.test_concurrent_start import Started, drop_database, empty_database

    url = empty_database(postgres_server)
    first = Started(tmp_path / "first", url, key=None)
    try:
        wait_for(lambda: first.proc.poll() is not None or first.healthy(), START_S, "the server")
        assert first.proc.poll() is None, first.logs()
    finally:
        first.stop()
    try:
        out, err = first.logs()
        key_file = first.data / "secret_key"
        key = key_file.read_text().strip()
        made = [line for line in out.splitlines() if "made its key" in line]
        assert len(made) == 1 and str(key_file) in made[0] and fingerprint(key) in made[0], out
        assert "Traceback" not in out + err
        # Another station without the key refuses; with it, it is let in.
        pw = tmp_path / "pw"
        pw.write_text("a-long-enough-password-1\n")
        add = ("user", "add", "ben", "--role", "viewer", "--password-file", str(pw))
        done = _limpact(_bare_env(url), *add, "--data-dir", str(tmp_path / "second"))
        assert done.returncode != 0 and fingerprint(key) in _one_line(done.stderr)
        done = _limpact(_bare_env(url, key), *add, "--data-dir", str(tmp_path / "second"))
        assert done.returncode == 0, done.stderr
    finally:
        drop_database(postgres_server, url)
