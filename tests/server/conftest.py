"""Fixtures of the server tests: a migrated database (SQLite and PostgreSQL), an app, a
TestClient and small factories.

Every database test runs on SQLite and on PostgreSQL. The PostgreSQL server is, in order:

1. the one ``LIMPACT_TEST_POSTGRES_URL`` names (what ``.ci/run`` sets from
   ``tests/server/postgres_ci.sh``): the role needs CREATEDB;
2. else a throwaway cluster this session starts itself (:class:`ThrowawayPostgres`) when
   ``initdb``, ``pg_ctl`` and ``postgres`` are found in one directory (``PATH``, then
   ``/usr/lib/postgresql/*/bin`` and ``/usr/pgsql-*/bin``, newest first; or only
   ``LIMPACT_TEST_POSTGRES_BIN`` when that is set): a temporary directory, a Unix socket there
   and no TCP port, run as user ``postgres`` (else ``nobody``) when the tests run as root;
   stopped and removed at the end of the session;
3. else none: the ``[postgresql]`` cases are still collected and reported as skipped, with the
   reason naming what is missing (``pytest -ra``).

PostgreSQL: one fresh database per test session (``limpact_test_<random>``, migrations
applied), emptied between tests with TRUNCATE; it is dropped at the end. SQLite: one migrated
file per session, copied for every test.
"""

from __future__ import annotations

import glob
import os
import pwd
import re
import secrets
import shlex
import shutil
import subprocess
import tempfile
import time
import uuid
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

warnings.filterwarnings("ignore", message=".*httpx2.*")

from fastapi.testclient import TestClient  # noqa: E402

from server.app import create_app  # noqa: E402
from server.core.config import Settings  # noqa: E402
from server.crud import auth as auth_crud  # noqa: E402
from server.crud import users as users_crud  # noqa: E402
from server.db.engine import make_engine  # noqa: E402
from server.db.migrate import upgrade  # noqa: E402
from server.db.models import Base, User  # noqa: E402
from server.services import AppServices  # noqa: E402

PG_URL_ENV = "LIMPACT_TEST_POSTGRES_URL"
PG_BIN_ENV = "LIMPACT_TEST_POSTGRES_BIN"
PG_TOOLS = ("initdb", "pg_ctl", "postgres")
PG_BIN_GLOBS = ("/usr/lib/postgresql/*/bin", "/usr/pgsql-*/bin")
PG_SERVER_USERS = ("postgres", "nobody")  # who runs the throwaway cluster when we are root
ROLES = ("viewer", "operator", "clinician", "admin")
PASSWORD = "test-password-123"
PATIENT: dict[str, Any] = {
    "code": "LMP-0001",
    "birth_year": 1960,
    "sex": "male",
    "body_mass_kg": 75.0,
    "height_m": 1.78,
    "affected_side": "right",
    "diagnosis": "ischaemic stroke",
    "passive_rom_deg": [
        {"min_deg": -5, "max_deg": 100},
        {"min_deg": -25, "max_deg": 85},
        {"min_deg": -50, "max_deg": 55},
        {"min_deg": 2, "max_deg": 130},
    ],
}
FIT: dict[str, Any] = {
    "upper_arm_length_mm": 300,
    "forearm_length_mm": 240,
    "upper_arm_circumference_mm": 100,
    "forearm_circumference_mm": 80,
    "weight_support_fraction": 0.5,
    "elbow_axis_offset_mm": 15,
}


def _pg(url: str) -> str:
    return url.replace("postgresql://", "postgresql+psycopg://", 1)


# -- where the PostgreSQL cases run --------------------------------------------------------------


def _version_key(path: str) -> list[int]:
    return [int(n) for n in re.findall(r"\d+", path)]


def postgres_search_path(env: Mapping[str, str]) -> list[str]:
    """The directories searched for the server binaries, in order."""
    if PG_BIN_ENV in env:
        return [env[PG_BIN_ENV]] if env[PG_BIN_ENV] else []
    found = [d for d in env.get("PATH", "").split(os.pathsep) if d]
    for pattern in PG_BIN_GLOBS:
        found += sorted(glob.glob(pattern), key=_version_key, reverse=True)
    return found


def _executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def find_postgres_bin(search: Sequence[str]) -> Path | None:
    """The first directory holding all of :data:`PG_TOOLS`. A directory of symlinks (such as
    ``/usr/local/bin``) counts as the directory they point to: pg_ctl and initdb look for
    ``postgres`` next to their real selves."""
    for d in search:
        initdb = Path(d) / "initdb"
        if not _executable(initdb):
            continue
        for bindir in (initdb.resolve().parent, Path(d)):
            if all(_executable(bindir / t) for t in PG_TOOLS):
                return bindir
    return None


def _server_user() -> pwd.struct_passwd | None:
    """The unprivileged user that runs the throwaway cluster when we are root (initdb refuses
    root); ``None`` when the tests do not run as root (the cluster runs as us)."""
    if os.geteuid() != 0:
        return None
    for name in PG_SERVER_USERS:
        try:
            return pwd.getpwnam(name)
        except KeyError:
            continue
    raise LookupError(f"no user {' or '.join(PG_SERVER_USERS)}")


@dataclass(frozen=True)
class PgSource:
    """Where this run's PostgreSQL cases run: ``url`` (``LIMPACT_TEST_POSTGRES_URL``),
    ``throwaway`` (a cluster started from ``bindir``) or ``none`` (skipped for ``reason``)."""

    kind: Literal["url", "throwaway", "none"]
    url: str | None = None
    bindir: Path | None = None
    reason: str = ""


def postgres_source(env: Mapping[str, str]) -> PgSource:
    """Decide, from the environment, where the PostgreSQL cases run (see the module's doc)."""
    url = env.get(PG_URL_ENV)
    if url:
        return PgSource("url", url=url)
    search = postgres_search_path(env)
    bindir = find_postgres_bin(search)
    if bindir is None:
        missing = [t for t in PG_TOOLS if not any(_executable(Path(d) / t) for d in search)]
        what = ", ".join(missing) if missing else f"{', '.join(PG_TOOLS)} in one directory"
        where = (
            f"in {PG_BIN_ENV}={env[PG_BIN_ENV]!r}"
            if PG_BIN_ENV in env
            else f"on PATH or in {' or '.join(PG_BIN_GLOBS)}"
        )
        return PgSource("none", reason=f"PostgreSQL: set {PG_URL_ENV} or install {what} ({where})")
    try:
        _server_user()
    except LookupError as e:
        return PgSource(
            "none",
            reason=f"PostgreSQL: set {PG_URL_ENV}; the tests run as root and initdb refuses "
            f"root, but there is {e} to run it as",
        )
    return PgSource("throwaway", bindir=bindir)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class ThrowawayPostgres:
    """A PostgreSQL cluster of its own in a temporary directory, for one test session.

    ``initdb`` (no locale, trust authentication, no fsync), then ``pg_ctl start`` listening on a
    Unix socket in that directory only (no TCP port to collide with anything on the machine),
    run as :func:`_server_user` when we are root. The tests connect as role ``limpact`` with
    CREATEDB and no superuser, as on CI's server. :meth:`close` stops the server and removes
    the directory; a directory left by a session that was killed (its ``owner.pid`` names no
    live process) is cleaned up by the next one's start. ``started_in_s``: initdb to a first
    query."""

    PREFIX = "limpact-pgtmp-"
    PORT = 5432  # only names the socket file, in a directory of our own
    INITDB = ("-U", "postgres", "-E", "UTF8", "--no-locale", "--auth=trust", "--no-sync")
    START = ("-w", "-t", "60", "-s", "start")

    def __init__(self, bindir: Path) -> None:
        self.bindir = bindir
        self.user = _server_user()
        # As root, /tmp: the server's user must reach the directory (TMPDIR may be private).
        self.base = Path("/tmp") if self.user is not None else Path(tempfile.gettempdir())
        self.root = Path(tempfile.mkdtemp(prefix=self.PREFIX, dir=self.base))
        self.data = self.root / "data"
        self.url = f"postgresql+psycopg://limpact@/postgres?host={self.root}&port={self.PORT}"
        self.started_in_s = float("nan")
        self._started = False

    def _run(self, *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
        kw: dict[str, Any] = {}
        if self.user is not None:
            env["HOME"] = str(self.root)
            kw = {"user": self.user.pw_uid, "group": self.user.pw_gid, "extra_groups": []}
        return subprocess.run(
            [str(self.bindir / args[0]), *args[1:]],
            cwd=self.root,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
            **kw,
        )

    def start(self) -> str:
        """Start the cluster and return the URL of its ``postgres`` database (role limpact)."""
        t0 = time.monotonic()
        self._reap_left_overs()
        (self.root / "owner.pid").write_text(f"{os.getpid()}\n")
        if self.user is not None:
            os.chown(self.root, self.user.pw_uid, self.user.pw_gid)
        init = self._run("initdb", "-D", str(self.data), *self.INITDB)
        if init.returncode != 0:
            raise RuntimeError(f"initdb failed in {self.data}:\n{init.stdout}{init.stderr}")
        options = (
            f"-k {shlex.quote(str(self.root))} -p {self.PORT} -c listen_addresses='' "
            "-c fsync=off -c full_page_writes=off -c synchronous_commit=off"
        )
        log = self.root / "server.log"
        self._started = True  # from here on close() stops whatever may have started
        up = self._run("pg_ctl", "-D", str(self.data), "-l", str(log), "-o", options, *self.START)
        if up.returncode != 0:
            tail = log.read_text(errors="replace")[-2000:] if log.exists() else ""
            raise RuntimeError(f"pg_ctl start failed in {self.data}:\n{up.stderr}{tail}")
        superuser = self.url.replace("limpact@", "postgres@", 1)
        engine = create_engine(superuser, isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as c:
                c.execute(text("CREATE ROLE limpact LOGIN CREATEDB"))
        finally:
            engine.dispose()
        self.started_in_s = time.monotonic() - t0
        return self.url

    def close(self) -> None:
        """Stop the server (immediate: nothing in it is kept) and remove the directory."""
        if self._started and (self.data / "postmaster.pid").exists():
            self._stop(self.data)
        shutil.rmtree(self.root, ignore_errors=True)

    def _stop(self, data: Path) -> None:
        self._run("pg_ctl", "-D", str(data), "-m", "immediate", "-w", "-s", "stop", timeout=60)

    def __enter__(self) -> ThrowawayPostgres:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reap_left_overs(self) -> None:
        """Stop and remove the clusters of sessions that died without cleaning up (killed,
        say); those of live sessions (other runs on the machine) are left alone."""
        for old in self.base.glob(f"{self.PREFIX}*"):
            if old == self.root:
                continue
            try:
                owner = int((old / "owner.pid").read_text().split()[0])
            except (OSError, ValueError, IndexError):
                continue  # not started yet by its session, or not ours
            if _alive(owner):
                continue
            if (old / "data" / "postmaster.pid").exists():
                self._stop(old / "data")
            shutil.rmtree(old, ignore_errors=True)


PG = postgres_source(os.environ)
BACKENDS: list[Any] = [
    "sqlite",
    pytest.param("postgresql", marks=pytest.mark.skip(reason=PG.reason))
    if PG.kind == "none"
    else "postgresql",
]
_THROWAWAY: list[ThrowawayPostgres] = []  # the one this session started, for the summary


def pytest_terminal_summary(terminalreporter: Any) -> None:
    for cluster in _THROWAWAY:
        terminalreporter.write_line(
            f"PostgreSQL cases ran on a throwaway cluster ({cluster.bindir}, started in "
            f"{cluster.started_in_s:.2f} s, removed)"
        )


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("template") / "limpact.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[str]:
    """The URL of a PostgreSQL server's maintenance database, as a role that may create
    databases: ``LIMPACT_TEST_POSTGRES_URL``, else a throwaway cluster for the session."""
    if PG.kind == "none":
        pytest.skip(PG.reason)
    if PG.kind == "url":
        assert PG.url
        yield _pg(PG.url)
        return
    assert PG.bindir
    with ThrowawayPostgres(PG.bindir) as cluster:
        _THROWAWAY.append(cluster)
        yield cluster.url


def new_postgres_database(server: str, suffix: str = "") -> str:
    """A new migrated database on ``server`` (its URL); drop it with
    :func:`drop_postgres_database`."""
    admin = create_engine(server, isolation_level="AUTOCOMMIT")
    name = f"limpact_test_{secrets.token_hex(4)}{suffix}"
    try:
        with admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{name}"'))
    finally:
        admin.dispose()
    url = make_url(server).set(database=name).render_as_string(hide_password=False)
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    return url


def drop_postgres_database(server: str, url: str) -> None:
    admin = create_engine(server, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{make_url(url).database}" WITH (FORCE)'))
    finally:
        admin.dispose()


@pytest.fixture(scope="session")
def postgres_url(postgres_server: str) -> Iterator[str]:
    url = new_postgres_database(postgres_server)
    yield url
    drop_postgres_database(postgres_server, url)


def _empty_postgres(url: str) -> None:
    engine = create_engine(url)
    tables = ", ".join(t.name for t in Base.metadata.sorted_tables)
    with engine.begin() as c:
        c.execute(text(f"TRUNCATE {tables} CASCADE"))
        # A test may have disabled the append-only trigger to play an attacker.
        c.execute(text("ALTER TABLE audit_log ENABLE TRIGGER audit_log_append_only"))
        c.execute(
            text("INSERT INTO audit_head (id, last_seq, last_hash) VALUES (1, 0, :h)"),
            {"h": "0" * 64},
        )
    engine.dispose()


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path, sqlite_template: Path) -> str:
    if request.param == "sqlite":
        path = tmp_path / "limpact.db"
        shutil.copy(sqlite_template, path)
        return f"sqlite:///{path}"
    url: str = request.getfixturevalue("postgres_url")
    _empty_postgres(url)
    return url


def make_settings(data_dir: Path, db_url: str | None = None, **over: Any) -> Settings:
    """Settings for a test: cheap hashing, generous login limit."""
    values: dict[str, Any] = {
        "data_dir": data_dir,
        "database_url": db_url,
        "argon2_time_cost": 1,
        "argon2_memory_kib": 8,
        "argon2_parallelism": 1,
        "login_failures_per_source": 1000,
        "station": f"t{uuid.uuid4().hex[:12]}",
    }
    values.update(over)
    return Settings(**values)


@pytest.fixture
def settings(tmp_path: Path, db_url: str) -> Settings:
    return make_settings(tmp_path / "data", db_url)


@dataclass
class Api:
    """A TestClient with factories for users, tokens, patients and sessions."""

    client: TestClient
    services: AppServices
    users: dict[str, User] = field(default_factory=dict)

    def user(self, role: str, name: str | None = None) -> User:
        name = name or f"{role}-{uuid.uuid4().hex[:6]}"
        with self.services.db.writer() as s:
            u = users_crud.create_user(
                session=s,
                passwords=self.services.passwords,
                key=self.services.audit_key,
                actor=None,
                username=name,
                role=role,
                password=PASSWORD,
            )
            s.commit()
        return u

    def token(self, user: User) -> dict[str, str]:
        with self.services.db.writer() as s:
            raw, _ = auth_crud.open_auth_session(
                session=s, keys=self.services.keys, user=user, kind="bearer", lifetime_s=3600
            )
            s.commit()
        return {"Authorization": f"Bearer {raw}"}

    def as_role(self, role: str) -> dict[str, str]:
        """Headers of a (cached) user of ``role``."""
        if role not in self.users:
            self.users[role] = self.user(role)
        return self.token(self.users[role])

    def patient(self, **over: Any) -> dict[str, Any]:
        body = {**PATIENT, "code": f"P-{uuid.uuid4().hex[:8]}", **over}
        r = self.client.post("/api/v1/patients", json=body, headers=self.as_role("clinician"))
        assert r.status_code == 201, r.text
        return dict(r.json())

    def session(self, patient_id: str | None = None) -> dict[str, Any]:
        pid = patient_id or self.patient()["id"]
        r = self.client.post(
            "/api/v1/sessions", json={"patient_id": pid}, headers=self.as_role("operator")
        )
        assert r.status_code == 201, r.text
        return dict(r.json())

    def audit_actions(self) -> list[str]:
        r = self.client.get("/api/v1/audit?limit=500", headers=self.as_role("admin"))
        assert r.status_code == 200, r.text
        return [e["action"] for e in r.json()["data"]]


@pytest.fixture
def api(settings: Settings) -> Iterator[Api]:
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        yield Api(client=client, services=app.state.services)
    app.state.services.db.close()
