"""The CI's PostgreSQL starter (`tests/server/postgres_ci.sh`) against a cluster of its own.

CI runs on a clean clone but not always on a fresh machine: the cluster directory can survive
from an earlier run, with a `postmaster.pid` whose PID now belongs to another process. The
starter must then start a server rather than trust the file, or the whole CI run fails before
the first test. These tests make such clusters for real (initdb, pg_ctl) in a directory of
their own and connect to the URL the script prints.
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa

SCRIPT = Path(__file__).with_name("postgres_ci.sh")
PG_BINS = sorted(glob.glob("/usr/lib/postgresql/*/bin"))

pytestmark = [
    pytest.mark.skipif(not PG_BINS, reason="PostgreSQL binaries are not installed"),
    pytest.mark.skipif(os.geteuid() != 0, reason="the script runs the server as user postgres"),
]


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


def test_a_running_cluster_is_reused_on_the_same_port(pgdir: Path) -> None:
    first = _run_script(pgdir)
    second = _run_script(pgdir)
    port = first.rsplit(":", 1)[1]
    assert second.rsplit(":", 1)[1] == port
    # A new password each run: the first URL no longer logs in, the second does.
    assert first != second
    assert _answers(second) == 42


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


def test_a_left_over_cluster_that_does_not_start_is_made_anew(pgdir: Path) -> None:
    _run_script(pgdir)
    _stop(pgdir)
    # A cluster the server refuses to start from: its control file is gone.
    (pgdir / "global" / "pg_control").unlink()

    url = _run_script(pgdir)

    assert _answers(url) == 42
    assert (pgdir / "global" / "pg_control").is_file()
