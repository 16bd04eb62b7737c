"""``limpact serve|user|audit`` (through ``server.cli.main``, the ``limpact`` dispatcher and as a
real uvicorn process): the one-line refusals, the admin bootstrap, the busy port, readiness and
the ready line."""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import httpx
import pytest

from controller.protocols.library import builtin_protocols
from server.cli import main

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _cheap_hashing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LIMPACT_ARGON2_TIME_COST", "1")
    monkeypatch.setenv("LIMPACT_ARGON2_MEMORY_KIB", "8")
    monkeypatch.setenv("LIMPACT_ARGON2_PARALLELISM", "1")
    monkeypatch.delenv("LIMPACT_DATABASE_URL", raising=False)


def test_user_add_and_passwd_read_the_password_from_stdin_or_a_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "d"
    monkeypatch.setattr(sys, "stdin", io.StringIO("operator-pass-1\n"))
    assert main(["user", "add", "Olga", "--role", "operator", "--data-dir", str(data)]) == 0
    pw = tmp_path / "pw"
    pw.write_text("clinician-pass-2\n")
    monkeypatch.setenv("LIMPACT_DATA_DIR", str(data))  # the same directory through the environment
    assert main(["user", "add", "carl", "--role", "clinician", "--password-file", str(pw)]) == 0
    assert main(["user", "list"]) == 0
    out = capsys.readouterr().out
    assert "olga\toperator\tactive" in out and "carl\tclinician\tactive" in out
    monkeypatch.setattr(sys, "stdin", io.StringIO("short\n"))
    assert main(["user", "passwd", "olga"]) == 2
    assert "allowed 10-256" in capsys.readouterr().err
    monkeypatch.setattr(sys, "stdin", io.StringIO("a-longer-password\n"))
    assert main(["user", "passwd", "olga"]) == 0
    assert main(["user", "add", "carl", "--role", "viewer", "--password-file", str(pw)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["audit", "verify"]) == 0
    seeded = len(builtin_protocols())  # the built-in protocols are audited at the first start
    assert f"audit trail ok: {seeded + 3} rows" in capsys.readouterr().out
    from controller.cli import main as limpact  # finds `audit` through its entry point

    assert limpact(["audit", "verify"]) == 0
    seeded = len(builtin_protocols())  # the built-in protocols are audited at the first start
    assert f"audit trail ok: {seeded + 3} rows" in capsys.readouterr().out


def test_bad_arguments_give_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["user", "add", "x1", "--role", "chef", "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert (
        err.count("\n") == 1
        and "role 'chef' is unknown; allowed: viewer, operator, clinician, admin" in err
    )
    assert main(["serve", "--port", "70000", "--data-dir", str(tmp_path)]) == 2
    assert "port 70000" in capsys.readouterr().err
    assert main(["serve", "--station", "Bad Name", "--data-dir", str(tmp_path)]) == 2
    assert "station 'Bad Name'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["serve", "--backend", "fpga"])
    assert info.value.code == 2


def test_python_m_server_lists_and_runs_the_server_commands_only() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "server", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    names = {line.split()[0] for line in proc.stdout.splitlines() if line.startswith("  ")}
    assert {"serve", "user", "audit", "export", "import"} <= names
    assert not names & {"controller", "doctor", "sim"}
    proc = subprocess.run(
        [sys.executable, "-m", "server", "doctor"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "invalid choice: 'doctor'" in proc.stderr and "'serve'" in proc.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve(
    data: Path, port: int, *extra: str, stderr: int = subprocess.DEVNULL
) -> subprocess.Popen[str]:
    """``limpact serve`` on ``data``; on a station of its own unless ``extra`` names one (one
    server per station: a console or another test on 'default' would refuse it, exit 2)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if "--station" not in extra:
        extra = (*extra, "--station", f"cli{uuid.uuid4().hex[:12]}")
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server",
            "serve",
            "--data-dir",
            str(data),
            "--port",
            str(port),
            *extra,
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
    )


def _wait_health(base: str, proc: subprocess.Popen[str], timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        assert proc.poll() is None, "the server exited"
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError("no health answer in time")


def test_serve_bootstraps_an_admin_with_a_one_time_password_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    proc = _serve(tmp_path / "data", port, "--no-controller")
    try:
        _wait_health(base, proc)
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "one-time password" in line
        password = line.split("one-time password ")[1].split()[0]
        r = httpx.post(
            f"{base}/api/v1/auth/token", data={"username": "admin", "password": password}
        )
        assert r.status_code == 200
        token = r.json()["access_token"]
        assert httpx.get(f"{base}/api/v1/patients").status_code == 401
        me = httpx.get(f"{base}/api/v1/auth/me", headers={"Authorization": f"Bearer {token}"})
        assert me.json()["role"] == "admin"
        ready = httpx.get(f"{base}/api/v1/health/ready")  # no controller to wait for
        assert ready.status_code == 200 and ready.json()["controller"] == "none configured"
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal
    # A second start finds the admin and prints no password.
    proc = _serve(tmp_path / "data", port, "--no-controller")
    try:
        _wait_health(base, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert "one-time password" not in out
    ready_lines = [line for line in out.splitlines() if line.startswith("LIMPACT console ready")]
    assert len(ready_lines) == 1 and ready_lines[0].startswith(
        f"LIMPACT console ready: {base}/ (station cli"
    )
    assert ready_lines[0].endswith(", no controller configured)")
    assert (tmp_path / "data" / "limpact.db").exists() and (
        tmp_path / "data" / "recordings"
    ).is_dir()


def test_serve_starts_supervises_and_stops_the_controller(tmp_path: Path) -> None:
    port, station = _free_port(), f"cli{uuid.uuid4().hex[:8]}"
    base = f"http://127.0.0.1:{port}"
    pw = tmp_path / "pw"
    pw.write_text("admin-password-1\n")
    data = tmp_path / "data"
    assert (
        main(
            [
                "user",
                "add",
                "root",
                "--role",
                "admin",
                "--password-file",
                str(pw),
                "--data-dir",
                str(data),
            ]
        )
        == 0
    )
    cmd = "{python} -m tests.server.fake_controller --station {station} --backend {backend}"
    proc = _serve(data, port, "--station", station, "--controller-command", cmd)
    try:
        _wait_health(base, proc)
        token = httpx.post(
            f"{base}/api/v1/auth/token", data={"username": "root", "password": "admin-password-1"}
        ).json()["access_token"]
        headers = {"Authorization": f"Bearer {token}"}
        end = time.monotonic() + 15
        c: dict[str, object] = {}
        while time.monotonic() < end:
            c = httpx.get(f"{base}/api/v1/status", headers=headers).json()["controller"]
            if c["alive"]:
                break
            time.sleep(0.1)
        assert c["alive"] and c["supervised"] and c["supervisor"]["running"]  # type: ignore[index]
        child = c["supervisor"]["pid"]  # type: ignore[index]
        assert c["pid"] == child
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal
    with pytest.raises(ProcessLookupError):
        os.kill(child, 0)


def test_serve_refuses_a_busy_port_in_one_line_before_anything_starts(tmp_path: Path) -> None:
    """Before, the migrations ran and the controller started and attached, and only then did
    uvicorn fail ([Errno 98], exit 3)."""
    data = tmp_path / "data"
    with socket.socket() as other:  # another program listening on the port
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = int(other.getsockname()[1])
        t0 = time.monotonic()
        proc = _serve(data, port, stderr=subprocess.PIPE)
        out, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    assert proc.returncode == 2, (proc.returncode, err)
    assert err.count("\n") == 1, err
    assert f"port {port} on 127.0.0.1 is in use" in err and "choose another with --port" in err
    assert out == ""
    assert took < 10.0, took  # without the app's imports: ~0.5 s
    assert not (data / "limpact.db").exists() and not data.exists()  # nothing started


def test_readiness_answers_503_until_the_controller_is_attached_then_200_and_one_ready_line(
    tmp_path: Path,
) -> None:
    """``/health`` answers while the real controller process is still starting (3-8 s);
    ``/health/ready`` answers 503 until the station monitor is attached to it and its loop
    beats, then 200, and ``limpact serve`` prints the ready line once, after the 503s."""
    port, station = _free_port(), f"cli{uuid.uuid4().hex[:8]}"
    base = f"http://127.0.0.1:{port}"
    proc = _serve(tmp_path / "data", port, "--station", station)  # the real sim controller
    assert proc.stdout is not None
    lines: list[tuple[float, str]] = []
    reader = threading.Thread(
        target=lambda: lines.extend((time.monotonic(), line) for line in proc.stdout or ()),
        daemon=True,
    )
    reader.start()
    try:
        _wait_health(base, proc, timeout_s=60.0)
        last_503 = time.monotonic()
        first = httpx.get(f"{base}/api/v1/health/ready", timeout=5.0)
        assert first.status_code == 503, first.text
        body = first.json()
        assert body["status"] == "starting" and body["station"] == station
        assert body["controller"] in ("not attached", "not alive") and body["detail"]
        assert first.headers["retry-after"] == "1"
        starting_pid = body["controller_pid"]
        end = time.monotonic() + 90
        while True:
            assert proc.poll() is None, "the server exited"
            asked = time.monotonic()
            r = httpx.get(f"{base}/api/v1/health/ready", timeout=5.0)
            if r.status_code == 200:
                break
            assert r.status_code == 503 and r.json()["status"] == "starting", r.text
            last_503 = asked
            assert asked < end, f"not ready in time: {r.text}"
            time.sleep(0.1)
        ready = r.json()
        assert ready["status"] == "ready" and ready["controller"] == "attached"
        assert ready["controller_pid"] == starting_pid and ready["detail"] is None
        time.sleep(1.0)  # ten more ticks of the server: the line is not printed again
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)
        reader.join(timeout=5)
    said = [(t, line.rstrip("\n")) for t, line in lines if "console ready" in line]
    assert [line for _, line in said] == [
        f"LIMPACT console ready: {base}/ (station {station}, controller pid {starting_pid})"
    ]
    assert said[0][0] > last_503  # not before the console was ready


def test_serve_raises_its_open_file_limit_from_a_low_soft_limit() -> None:
    """Each connection is a file descriptor: at a soft limit of 256 a burst of connections
    would leave the server none for the operator's e-stop."""
    code = (
        "import resource\n"
        "soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))\n"
        "from server.cli import OPEN_FILES_WANTED, _raise_open_file_limit\n"
        "got = _raise_open_file_limit()\n"
        "now = resource.getrlimit(resource.RLIMIT_NOFILE)[0]\n"
        "want = OPEN_FILES_WANTED if hard == resource.RLIM_INFINITY else "
        "min(OPEN_FILES_WANTED, hard)\n"
        "print(got, now, want)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout.split()
    got, now, want = (int(v) for v in out)
    assert got == now == want
    assert want > 256
