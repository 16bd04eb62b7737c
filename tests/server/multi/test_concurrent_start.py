"""Safe concurrent starts (issue 16, defect 6): three servers started at the same instant on an
empty PostgreSQL database all start.

The migrations run under a PostgreSQL advisory lock and the seeding (the installation's key
fingerprint, the built-in protocols, the first admin) inside it, re-checked: so the database is
migrated once, there is exactly one first admin, each built-in protocol is stored once, and no
server's log holds a traceback. Repeated on fresh databases (before the fix, 5 of 12 tries
crashed a server).
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from controller.protocols.library import builtin_protocols
from server.db.engine import Database
from server.domain import audit
from tests.server.live import ROOT, free_port

ROUNDS = 4
SERVERS = 3
#: How long a start may take: what is tested is that none crashes, not its speed (on a shared
#: 2-core machine the imports alone took up to 3 minutes with three at once).
START_S = 600.0


def empty_database(server: str) -> str:
    """A new database on ``server`` with nothing in it (not migrated)."""
    name = f"limpact_test_{secrets.token_hex(4)}_concurrent"
    admin = create_engine(server, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    finally:
        admin.dispose()
    return make_url(server).set(database=name).render_as_string(hide_password=False)


def drop_database(server: str, url: str) -> None:
    admin = create_engine(server, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    finally:
        admin.dispose()


class Started:
    """``limpact serve`` without a controller on ``url`` (``key``: LIMPACT_SECRET_KEY, None:
    none), started at once, its stdout and stderr in ``work``."""

    def __init__(self, work: Path, url: str, key: str | None) -> None:
        self.work = work
        work.mkdir(parents=True)
        self.data = work / "data"
        self.port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("LIMPACT_")}
        env["LIMPACT_DATABASE_URL"] = url
        if key is not None:
            env["LIMPACT_SECRET_KEY"] = key
        self.out = open(work / "stdout.log", "wb")  # noqa: SIM115 - closed in stop
        self.err = open(work / "stderr.log", "wb")  # noqa: SIM115 - closed in stop
        cmd = [
            sys.executable, "-m", "server", "serve", "--data-dir", str(work / "data"),
            "--port", str(self.port), "--station", f"cc{secrets.token_hex(4)}",
            "--no-controller", "--no-viewer",
        ]  # fmt: skip
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self.out, stderr=self.err)

    def healthy(self) -> bool:
        try:
            r = httpx.get(f"http://127.0.0.1:{self.port}/api/v1/health", timeout=1.0)
        except httpx.HTTPError:
            return False
        return r.status_code == 200

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self.out.close()
        self.err.close()

    def logs(self) -> tuple[str, str]:
        return (
            (self.work / "stdout.log").read_text(errors="replace"),
            (self.work / "stderr.log").read_text(errors="replace"),
        )


def _one_round(tmp: Path, server_url: str) -> list[str]:
    """Start :data:`SERVERS` servers at once on a fresh database; return what went wrong."""
    url = empty_database(server_url)
    key = secrets.token_urlsafe(32)
    started = [Started(tmp / f"s{i}", url, key) for i in range(SERVERS)]
    wrong: list[str] = []
    try:
        end = time.monotonic() + START_S
        pending = set(range(SERVERS))
        while pending and time.monotonic() < end:
            for i in sorted(pending):
                if started[i].proc.poll() is not None:
                    pending.discard(i)
                    wrong.append(f"server {i} exited with code {started[i].proc.returncode}")
                elif started[i].healthy():
                    pending.discard(i)
            time.sleep(0.2)
        wrong += [f"server {i} did not answer within {START_S:g} s" for i in sorted(pending)]
    finally:
        for s in started:
            s.stop()
    admins = 0
    for i, s in enumerate(started):
        out, err = s.logs()
        if "Traceback" in out + err:
            wrong.append(f"server {i} logged a traceback: {err[-1500:]}")
        admins += out.count("created user 'admin'")
    if admins != 1:
        wrong.append(f"{admins} servers announced a first admin; expected 1")
    db = Database.open(url)
    try:
        with db.reader() as session:
            users = session.execute(text("SELECT username FROM users")).scalars().all()
            if list(users) != ["admin"]:
                wrong.append(f"users {users}; expected ['admin']")
            names = session.execute(
                text("SELECT name FROM protocols WHERE builtin ORDER BY name")
            ).scalars()
            if list(names) != sorted(builtin_protocols()):
                wrong.append(f"built-in protocols {list(names)}; expected each once")
            report = audit.verify(session=session, key=audit.audit_key(key))
            if not report.ok:
                wrong.append(f"the audit chain does not verify: {report.problems[:3]}")
    finally:
        db.close()
        drop_database(server_url, url)
    return wrong


def test_three_servers_started_at_once_on_an_empty_database_all_start(
    tmp_path: Path, postgres_server: str
) -> None:
    failures = {}
    for n in range(ROUNDS):
        wrong = _one_round(tmp_path / f"round{n}", postgres_server)
        if wrong:
            failures[n] = wrong
    assert not failures, f"{len(failures)} of {ROUNDS} rounds went wrong: {failures}"
