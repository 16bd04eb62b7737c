"""Where the PostgreSQL cases run: the CI's starter and the test session's own cluster.

The CI's starter (`tests/server/postgres_ci.sh`) against a cluster of its own. CI runs on a
clean clone but not always on a fresh machine: the cluster directory can survive from an
earlier run, with a `postmaster.pid` whose PID now belongs to another process. The starter must
then start a server rather than trust the file, or the whole CI run fails before the first
test. These tests make such clusters for real (initdb, pg_ctl) in a directory of their own and
connect to the URL the script prints.

Without `LIMPACT_TEST_POSTGRES_URL` (a local run), tests/server/conftest.py starts a throwaway
cluster where the server binaries are, and reports the `[postgresql]` cases as skipped, with
the reason, where they are not: both checked here in a pytest subprocess, and the cluster
itself (a real query, its removal, a killed session's cluster cleaned up).
"""

from __future__ import annotations

import glob
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import pytest
import sqlalchemy as sa

from tests.server import conftest as pg_conftest
from tests.server.conftest import (
    PG_BIN_ENV,
    PG_URL_ENV,
    ThrowawayPostgres,
    find_postgres_bin,
    postgres_search_path,
    postgres_source,
)

SCRIPT = Path(__file__).with_name("postgres_ci.sh")
PG_BINS = sorted(glob.glob("/usr/lib/postgresql/*/bin"))
REPO = Path(__file__).resolve().parents[2]
BINDIR = find_postgres_bin(postgres_search_path(os.environ))
needs_binaries = pytest.mark.skipif(
    BINDIR is None, reason="PostgreSQL server binaries (initdb, pg_ctl, postgres) not found"
)

F = TypeVar("F", bound=Callable[..., object])


def _script_test(f: F) -> F:
    """The script installs PostgreSQL under /usr/lib/postgresql and runs it as user postgres."""
    f = pytest.mark.skipif(not PG_BINS, reason="PostgreSQL binaries are not installed")(f)
    return pytest.mark.skipif(
        os.geteuid() != 0, reason="the script runs the server as user postgres"
    )(f)


def _run_script(pgdir: Path) -> str:
    proc = subprocess.run(
        ["bash", str(SCRIPT)],
        env={**os.environ, "LIMPACT_PG_DIR": str(pgdir)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    url = proc.stdout.strip()
    assert url.startswith("postgresql://limpact:"), proc.stdout
    return url


def _answers(url: str) -> int:
    engine = sa.create_engine(url.replace("postgresql://", "postgresql+psycopg://", 1))
    try:
        with engine.connect() as conn:
            return int(conn.execute(sa.text("SELECT 41 + 1")).scalar_one())
    finally:
        engine.dispose()


def _stop(pgdir: Path) -> None:
    pg_ctl = f"{PG_BINS[-1]}/pg_ctl"
    subprocess.run(
        ["runuser", "-u", "postgres", "--", pg_ctl, "-D", str(pgdir), "-m", "immediate", "stop"],
        capture_output=True,
        timeout=60,
    )


@pytest.fixture
def pgdir() -> Iterator[Path]:
    # Not under pytest's tmp_path: user postgres must be able to reach the directory.
    parent = Path(tempfile.mkdtemp(prefix="limpact-pgci-", dir="/var/tmp"))
    parent.chmod(0o755)
    path = parent / "cluster"
    yield path
    _stop(path)
    shutil.rmtree(parent, ignore_errors=True)


@_script_test
def test_a_running_cluster_is_reused_on_the_same_port(pgdir: Path) -> None:
    first = _run_script(pgdir)
    second = _run_script(pgdir)
    port = first.rsplit(":", 1)[1]
    assert second.rsplit(":", 1)[1] == port
    # A new password each run: the first URL no longer logs in, the second does.
    assert first != second
    assert _answers(second) == 42


@_script_test
def test_a_stale_pid_file_naming_another_live_process_does_not_stop_ci(pgdir: Path) -> None:
    _run_script(pgdir)
    _stop(pgdir)
    # What a restored machine image leaves behind: the file of a server that no longer runs,
    # whose PID is now a live process of user postgres (so `pg_ctl status` says "running").
    impostor = subprocess.Popen(["runuser", "-u", "postgres", "--", "sleep", "120"])
    try:
        # runuser forks; the sleep is its child, owned by postgres.
        sleeper = ""
        for _ in range(50):
            out = subprocess.run(
                ["pgrep", "-u", "postgres", "-P", str(impostor.pid), "sleep"],
                capture_output=True,
                text=True,
            ).stdout.split()
            if out:
                sleeper = out[0]
                break
            time.sleep(0.1)
        assert sleeper, "the stand-in process did not start"
        stale = [
            sleeper,
            str(pgdir),
            "1797550215",
            "53697",
            str(pgdir),
            "127.0.0.1",
            "0 0",
            "ready",
        ]
        pid_file = pgdir / "postmaster.pid"
        pid_file.write_text("\n".join(stale) + "\n")
        shutil.chown(pid_file, "postgres", "postgres")

        url = _run_script(pgdir)

        assert _answers(url) == 42
        assert url.rsplit(":", 1)[1].split("/")[0] != "53697"
        assert pid_file.read_text().splitlines()[0] != sleeper
    finally:
        if sleeper:
            os.kill(int(sleeper), signal.SIGKILL)
        impostor.kill()
        impostor.wait(timeout=10)


@_script_test
def test_a_left_over_cluster_that_does_not_start_is_made_anew(pgdir: Path) -> None:
    _run_script(pgdir)
    _stop(pgdir)
    # A cluster the server refuses to start from: its control file is gone.
    (pgdir / "global" / "pg_control").unlink()

    url = _run_script(pgdir)

    assert _answers(url) == 42
    assert (pgdir / "global" / "pg_control").is_file()


# -- the test session's own PostgreSQL (tests/server/conftest.py) -------------------------------

ONE_CASE = "tests/server/test_db.py::test_migrated_schema_matches_the_models"


def _pytest(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    """pytest in a subprocess, at the repository's root, without the CI's URL."""
    env = {k: v for k, v in env.items() if k != PG_URL_ENV}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-v", "-rs", "-p", "no:cacheprovider", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _executables(d: Path, *names: str) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for n in names:
        (d / n).write_text("#!/bin/sh\nexit 1\n")
        (d / n).chmod(0o755)
    return d


def test_the_url_is_used_when_it_is_set_whatever_binaries_there_are(tmp_path: Path) -> None:
    bindir = _executables(tmp_path / "bin", "initdb", "pg_ctl", "postgres")
    source = postgres_source({PG_URL_ENV: "postgresql://u:p@h:1/postgres", "PATH": str(bindir)})
    assert (source.kind, source.url) == ("url", "postgresql://u:p@h:1/postgres")


@pytest.fixture
def no_system_postgres(monkeypatch: pytest.MonkeyPatch) -> None:
    """Search PATH only, not /usr/lib/postgresql/*/bin (where this machine may have them)."""
    monkeypatch.setattr(pg_conftest, "PG_BIN_GLOBS", ())


@pytest.mark.usefixtures("no_system_postgres")
def test_the_binaries_are_found_in_one_directory_even_through_symlinks(tmp_path: Path) -> None:
    real = _executables(tmp_path / "lib" / "15" / "bin", "initdb", "pg_ctl", "postgres")
    links = tmp_path / "local-bin"  # what /usr/local/bin holds on some machines
    links.mkdir()
    for n in ("initdb", "pg_ctl", "postgres"):
        (links / n).symlink_to(real / n)
    source = postgres_source({"PATH": f"{tmp_path / 'empty'}{os.pathsep}{links}"})
    assert (source.kind, source.bindir) == ("throwaway", real)
    assert postgres_source({PG_BIN_ENV: str(real), "PATH": ""}).bindir == real


@pytest.mark.usefixtures("no_system_postgres")
def test_the_reason_names_what_is_missing_and_where_it_was_looked_for(tmp_path: Path) -> None:
    partial = _executables(tmp_path / "bin", "initdb", "pg_ctl")
    source = postgres_source({PG_BIN_ENV: str(partial)})
    assert source.kind == "none"
    assert source.reason == (
        f"PostgreSQL: set {PG_URL_ENV} or install postgres (in {PG_BIN_ENV}={str(partial)!r})"
    )
    # All three, but not side by side: pg_ctl looks for postgres next to itself.
    _executables(tmp_path / "other", "postgres")
    split = postgres_source({"PATH": f"{partial}:{tmp_path / 'other'}"})
    assert split.kind == "none" and "in one directory" in split.reason


def test_without_url_or_binaries_the_postgresql_cases_are_reported_skipped(
    tmp_path: Path,
) -> None:
    empty = tmp_path / "no-postgres"
    empty.mkdir()
    r = _pytest({**os.environ, PG_BIN_ENV: str(empty)}, ONE_CASE)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "test_migrated_schema_matches_the_models[sqlite] PASSED" in r.stdout
    assert "test_migrated_schema_matches_the_models[postgresql] SKIPPED" in r.stdout
    reason = (
        f"PostgreSQL: set {PG_URL_ENV} or install initdb, pg_ctl, postgres "
        f"(in {PG_BIN_ENV}={str(empty)!r})"
    )
    assert f"SKIPPED [1] tests/server/test_db.py: {reason}" in r.stdout, r.stdout
    assert "1 passed, 1 skipped" in r.stdout


@needs_binaries
def test_without_url_the_postgresql_cases_run_on_a_throwaway_cluster() -> None:
    r = _pytest(dict(os.environ), ONE_CASE)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "test_migrated_schema_matches_the_models[postgresql] PASSED" in r.stdout
    assert "2 passed" in r.stdout
    m = re.search(r"throwaway cluster \((.+), started in ([\d.]+) s, removed\)", r.stdout)
    assert m and Path(m[1]) == BINDIR, r.stdout


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie: exited, not yet reaped by its parent


@needs_binaries
def test_a_throwaway_cluster_answers_as_a_role_that_may_create_databases_and_is_removed() -> None:
    assert BINDIR is not None
    with ThrowawayPostgres(BINDIR) as cluster:
        postmaster = int((cluster.data / "postmaster.pid").read_text().split()[0])
        engine = sa.create_engine(cluster.url, isolation_level="AUTOCOMMIT")
        try:
            with engine.connect() as c:
                row = c.execute(
                    sa.text(
                        "SELECT current_user, rolsuper, rolcreatedb, 41 + 1, "
                        "current_setting('listen_addresses') "
                        "FROM pg_roles WHERE rolname = current_user"
                    )
                ).one()
                c.execute(sa.text("CREATE DATABASE limpact_probe"))
        finally:
            engine.dispose()
        assert tuple(row) == ("limpact", False, True, 42, "")  # as on CI: not a superuser
        assert 0 < cluster.started_in_s < 60
        root = cluster.root
    assert not root.exists()
    assert not _running(postmaster)


@needs_binaries
def test_a_cluster_left_by_a_killed_session_is_cleaned_up_by_the_next() -> None:
    assert BINDIR is not None
    left = ThrowawayPostgres(BINDIR)
    try:
        left.start()
        postmaster = int((left.data / "postmaster.pid").read_text().split()[0])
        gone = subprocess.Popen(["true"])
        gone.wait()
        (left.root / "owner.pid").write_text(f"{gone.pid}\n")  # its session was killed
        alive = ThrowawayPostgres(BINDIR)  # another run's, still going: left alone
        with alive, ThrowawayPostgres(BINDIR):
            assert not left.root.exists()
            assert not _running(postmaster)
            assert alive.root.exists()
    finally:
        left.close()
