"""``limpact serve --tls-cert FILE --tls-key FILE`` (issue 13 item 9): a real server over HTTPS
with a self-signed certificate made here (``openssl req``), its cookies ``Secure``, HSTS, the
origin rule with the https origin; and a SIGKILL restart of that server that forgives no failed
login (item 7: the throttle is rebuilt from the audit trail).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import ssl
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.server.live import PATIENT, ROOT, free_port, wait_for

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def _certificate(work: Path) -> tuple[Path, Path]:
    cert, key = work / "cert.pem", work / "key.pem"
    subprocess.run(
        [
            "openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
            "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2",
            "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
        ],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    os.chmod(key, 0o600)
    return cert, key


class TlsServer:
    """``python -m server serve --no-controller`` over HTTPS in ``work``."""

    def __init__(self, work: Path) -> None:
        self.work = work
        self.data = work / "data"
        self.cert, self.key = _certificate(work)
        self.port = free_port()
        self.origin = f"https://127.0.0.1:{self.port}"
        self.password = secrets.token_urlsafe(15)
        (work / "pw").write_text(self.password + "\n")
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("LIMPACT_")}
        self.env["LIMPACT_ARGON2_TIME_COST"] = "1"  # a loaded test machine
        self.env["LIMPACT_ARGON2_MEMORY_KIB"] = "8"
        self.env["LIMPACT_ARGON2_PARALLELISM"] = "1"
        self.env["LIMPACT_LOGIN_DELAY_BASE_S"] = "600"
        self.station = f"tls{secrets.token_hex(4)}"
        subprocess.run(
            [sys.executable, "-m", "server", "user", "add", "live", "--role", "clinician",
             "--password-file", str(work / "pw"), "--data-dir", str(self.data)],
            cwd=ROOT, env=self.env, check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        self.proc: subprocess.Popen[bytes] | None = None
        self.tls = ssl.create_default_context(cafile=str(self.cert))

    def start(self) -> TlsServer:
        log = open(self.work / "server.log", "ab")  # noqa: SIM115 - the child keeps it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server", "serve", "--data-dir", str(self.data),
             "--port", str(self.port), "--station", self.station, "--no-controller",
             "--tls-cert", str(self.cert), "--tls-key", str(self.key)],
            cwd=ROOT, env=self.env, stdout=log, stderr=log,
        )  # fmt: skip
        log.close()
        wait_for(
            lambda: self.client().get("/api/v1/health", timeout=2.0).status_code == 200,
            90.0,
            f"the https server (log: {self.work / 'server.log'})",
        )
        return self

    def client(self, address_cookies: httpx.Cookies | None = None) -> httpx.Client:
        return httpx.Client(
            base_url=self.origin, verify=self.tls, timeout=30.0, cookies=address_cookies
        )

    def kill(self) -> None:
        assert self.proc is not None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsServer]:
    """One server for the module (a start takes ~20 s on a loaded machine); the restart test
    kills and starts it again."""
    s = TlsServer(tmp_path_factory.mktemp("tls")).start()
    try:
        yield s
    finally:
        s.stop()


def test_serve_over_https_with_secure_cookies(server: TlsServer) -> None:
    with server.client() as c:
        r = c.post("/api/v1/auth/login", json={"username": "live", "password": server.password})
        assert r.status_code == 200, r.text
        cookies = r.headers.get_list("set-cookie")
        assert len(cookies) == 2  # the session and the known-client cookie
        for cookie in cookies:
            assert "; secure" in cookie.lower(), cookie
        assert r.headers["strict-transport-security"].startswith("max-age=")
        assert r.headers["cache-control"] == "no-store"
        assert "wss://127.0.0.1:" in r.headers["content-security-policy"]
        csrf = r.json()["csrf_token"]
        assert c.get("/api/v1/auth/me").json()["username"] == "live"  # the cookie came back
        # The origin rule knows the server is reached over https.
        body = {**PATIENT, "code": "TLS-1"}
        r = c.post(
            "/api/v1/patients", json=body, headers={"X-CSRF-Token": csrf, "Origin": server.origin}
        )
        assert r.status_code == 201, r.text
        insecure = server.origin.replace("https://", "http://")
        r = c.post(
            "/api/v1/patients",
            json={**body, "code": "TLS-2"},
            headers={"X-CSRF-Token": csrf, "Origin": insecure},
        )
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    # Plain HTTP on the port gets no answer.
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{server.port}/api/v1/health", timeout=5.0)


def test_a_killed_server_restarts_with_its_login_throttle(server: TlsServer) -> None:
    with server.client() as known:
        login = {"username": "live", "password": server.password}
        assert known.post("/api/v1/auth/login", json=login).status_code == 200
        device = httpx.Cookies(
            {k: v for k, v in known.cookies.items() if k.startswith("limpact_device_")}
        )
    with server.client() as attacker:
        wrong = {"username": "live", "password": "wrong-password-x"}
        codes = [attacker.post("/api/v1/auth/login", json=wrong).status_code for _ in range(5)]
        assert codes == [401] * 4 + [429]
    server.kill()  # SIGKILL: nothing is saved on the way out
    server.start()
    with server.client() as attacker:
        r = attacker.post("/api/v1/auth/login", json=login)  # the right password, too late
        assert r.status_code == 429, r.text
        assert 0 < int(r.headers["retry-after"]) <= 600
    with server.client(device) as known:  # same address (127.0.0.1), a known browser
        assert known.post("/api/v1/auth/login", json=login).status_code == 200
