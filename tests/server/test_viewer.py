"""The 3D view with real processes: the viewer binds loopback only, and the server's proxy at
/viewer/ admits logged-in users only (HTTP and WebSocket), and switches to a replay and back.

One ``limpact serve`` (simulated controller, no real-time scheduling) serves the whole module.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.asyncio.client as ws_client
from websockets.exceptions import ConnectionClosed

from tests.server.live import ROOT, LiveServer, free_port, prbs_protocol, wait_for

VIEWER_PASSWORD = "viewer-password-1"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    srv = LiveServer(tmp_path_factory.mktemp("viewer"), realtime=False)
    srv.add_user("watcher", "viewer", VIEWER_PASSWORD)
    srv.start()
    yield srv
    srv.stop()


def _root(live: LiveServer) -> str:
    return f"http://127.0.0.1:{live.port}"


def _cookie_client(live: LiveServer) -> tuple[httpx.Client, str]:
    c = httpx.Client(base_url=_root(live), timeout=30.0)
    r = httpx.post(
        f"{_root(live)}/api/v1/auth/login",
        json={"username": "watcher", "password": VIEWER_PASSWORD},
        timeout=30.0,
    )
    assert r.status_code == 200, r.text
    c.cookies = r.cookies
    return c, str(r.json()["csrf_token"])


def _viewer_pid_and_port(live: LiveServer) -> tuple[int, int]:
    pid = wait_for(lambda: live.api().get("/viewer").json()["viewer_pid"], 20.0, "the viewer")
    argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    return int(pid), int(argv[argv.index(b"--port") + 1])


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} writes them) listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            addr, port_hex = cols[1].rsplit(":", 1)
            if int(port_hex, 16) == port and cols[3] == "0A":  # TCP_LISTEN
                found.append(addr)
    return found


def test_the_viewer_refuses_any_host_but_loopback() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "controller.view", "--port", str(free_port()), "--host", "0.0.0.0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "--host '0.0.0.0' is not allowed; allowed: 127.0.0.1" in r.stderr


def test_the_servers_viewer_listens_on_loopback_only(live: LiveServer) -> None:
    _, port = _viewer_pid_and_port(live)
    addrs = wait_for(lambda: _listening(port), 20.0, "the viewer's socket")
    assert addrs == ["0100007F"], addrs  # 127.0.0.1 and nothing else (no 0.0.0.0, no ::)
    assert httpx.get(f"http://127.0.0.1:{port}/", timeout=10).status_code == 200


def test_the_proxy_answers_401_without_a_login_and_the_page_with_one(live: LiveServer) -> None:
    r = httpx.get(f"{_root(live)}/viewer/", timeout=30)
    assert r.status_code == 401
    assert "Viser" not in r.text
    c, _ = _cookie_client(live)
    try:
        r = c.get("/viewer/")
        assert r.status_code == 200
        assert "<title>Viser</title>" in r.text
        csp = r.headers.get_list("content-security-policy")
        assert len(csp) == 1 and "frame-ancestors 'self'" in csp[0]
        assert r.headers["x-frame-options"] == "SAMEORIGIN"
        # the console's own pages keep theirs
        api = c.get("/api/v1/viewer")
        assert "frame-ancestors 'none'" in api.headers["content-security-policy"]
        assert api.headers["x-frame-options"] == "DENY"
    finally:
        c.close()


async def _first_message(url: str, headers: dict[str, str]) -> Any:
    async with ws_client.connect(
        url,
        additional_headers=headers,
        subprotocols=["viser-v1.1.1"],
        max_size=2**26,  # type: ignore[list-item]
    ) as ws:
        return await asyncio.wait_for(ws.recv(), timeout=20)


def test_the_websocket_needs_a_login_and_the_own_origin(live: LiveServer) -> None:
    url = f"ws://127.0.0.1:{live.port}/viewer/"
    with pytest.raises(ConnectionClosed) as closed:
        asyncio.run(_first_message(url, {}))
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401
    c, _ = _cookie_client(live)
    cookie = "; ".join(f"{k}={v}" for k, v in c.cookies.items())
    c.close()
    with pytest.raises(ConnectionClosed) as closed:
        asyncio.run(_first_message(url, {"Cookie": cookie, "Origin": "http://evil.example"}))
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4403
    own = {"Cookie": cookie, "Origin": f"http://127.0.0.1:{live.port}"}
    msg = asyncio.run(_first_message(url, own))
    assert isinstance(msg, bytes) and len(msg) > 0  # viser's msgpack scene messages


def test_replay_a_trial_and_back_to_live(live: LiveServer) -> None:
    sid = live.ready_session("VIEW-1")
    proto = live.post("/protocols", json=prbs_protocol("view short", 2.0))
    trial = live.start_trial(sid, proto["id"])  # the fit narrows the range: return first
    done = wait_for(
        lambda: (
            (t := live.api().get(f"/trials/{trial['id']}").json())["status"] != "running"
            and t["status"] != "starting"
            and t
        ),
        60.0,
        "the trial",
    )
    assert done["status"] in ("completed", "tripped"), done  # a loaded machine may trip it
    assert done["samples_recorded"], done
    c, csrf = _cookie_client(live)
    try:
        h = {"X-CSRF-Token": csrf}
        assert c.post("/api/v1/trials/nope/replay", headers=h).status_code == 404
        r = c.post(f"/api/v1/trials/{trial['id']}/replay", headers=h)
        assert r.status_code == 200, r.text
        assert r.json()["mode"] == "replay" and "run" in r.json()["title"]
        scene = json.loads((live.data / "viewer" / "scene.json").read_text())
        assert scene["mode"] == "replay"
        assert scene["recording"].endswith(f"{trial['id']}.arrows")
        assert c.get("/api/v1/viewer").json()["mode"] == "replay"
        r = c.post("/api/v1/viewer/live", headers=h)
        assert r.status_code == 200 and r.json()["mode"] == "live"
        # the watcher fills in the session's fit within a second or two
        fit = live.api().get(f"/sessions/{sid}/fit").json()
        lu = fit["settings"]["upper_arm_setting_mm"] / 1000.0
        wait_for(
            lambda: abs(c.get("/api/v1/viewer").json()["upper_arm_m"] - lu) < 1e-6,
            10.0,
            "the fitted length",
        )
    finally:
        c.close()
    log = (live.data / "viewer" / "viewer.log").read_text()
    assert "limpact view: station" in log
