"""The telemetry WebSocket ``/api/v1/stream`` against a real ``limpact serve`` (its simulated
controller, real shared memory), with the ``websockets`` client library.

One server for the module (a start costs ~30 s of CPU). Figures the tests measure are printed
(``pytest -s``) for the record.
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.connection import Connection

from server.station.stream import FLAG_DECIMATED, QUEUE_FRAMES, decode_frame
from tests.server.live import ROOT, LiveServer, prbs_protocol

STATE_KEYS = {
    "type", "seq", "server_time_unix_s", "connected", "alive", "controller_heartbeat_age_s",
    "server_heartbeat_age_s", "state", "mode", "estop_active", "latched_fault", "faults",
    "timing", "supply_pressure_pa", "limits", "trial", "supervisor",
}  # fmt: skip


class Live:
    def __init__(self, srv: LiveServer, viewer_pw: str) -> None:
        self.srv = srv
        self.viewer_pw = viewer_pw
        self.http = srv.base.rsplit("/api/v1", 1)[0]
        self.ws_url = "ws" + self.http[len("http") :] + "/api/v1/stream"

    def token(self) -> str:
        r = httpx.post(
            f"{self.srv.base}/auth/token", data={"username": "viewer", "password": self.viewer_pw}
        )
        assert r.status_code == 200, r.text
        return str(r.json()["access_token"])

    def connect(self, token: str | None = None, **kw: Any) -> Connection:
        headers = {"Authorization": f"Bearer {token or self.token()}"}
        return connect(self.ws_url, additional_headers=headers, open_timeout=20, **kw)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    srv = LiveServer(tmp_path_factory.mktemp("stream"))  # real-time, as in production
    viewer_pw = srv.add_user("viewer", "viewer")
    srv.start()
    try:
        yield Live(srv, viewer_pw)
    finally:
        srv.stop()


def hello_of(ws: Connection) -> dict[str, Any]:
    """The hello of a connected station (a hub that has not attached yet says channels [])."""
    end = time.monotonic() + 10
    while time.monotonic() < end:
        msg = ws.recv(timeout=10)
        if isinstance(msg, str):
            m = json.loads(msg)
            if m["type"] == "hello" and m["channels"]:
                return dict(m)
    raise AssertionError("no hello with channels")


def collect(ws: Connection, seconds: float) -> tuple[list[dict[str, Any]], list[Any]]:
    """Frames (decoded) and text messages received for ``seconds``."""
    frames: list[dict[str, Any]] = []
    texts: list[Any] = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            msg = ws.recv(timeout=left)
        except TimeoutError:
            break
        if isinstance(msg, bytes):
            frames.append(decode_frame(msg))
        else:
            texts.append(json.loads(msg))
    return frames, texts


def gaps(frames: list[dict[str, Any]], rate_hz: float) -> tuple[int, int]:
    """Seq gaps and sample gaps (consecutive rows not 1 tick apart) over the frames."""
    t = np.concatenate([f["t_s"] for f in frames])
    steps = np.round(np.diff(t) * rate_hz).astype(int)
    seqs = np.array([f["seq"] for f in frames])
    return int(np.count_nonzero(np.diff(seqs) != 1)), int(np.count_nonzero(steps != 1))


def test_hello_then_contiguous_frames_and_state(live: Live) -> None:
    with live.connect() as ws:
        hello = hello_of(ws)
        assert hello["version"] == 1 and hello["rate_hz"] == 1000.0
        assert hello["station"] == live.srv.station and hello["max_fps"] == 60
        names = [c["name"] for c in hello["channels"]]
        assert "q_q4" in names and {"name": "supply_pressure", "unit": "Pa"} in hello["channels"]
        assert abs(hello["epoch_unix_s"] - time.time()) < 3600
        frames, texts = collect(ws, 2.0)
    rate = hello["rate_hz"]
    seq_gaps, sample_gaps = gaps(frames, rate)
    n = sum(f["t_s"].size for f in frames)
    print(f"\n{len(frames)} frames, {n} samples in 2 s; seq gaps {seq_gaps}, gaps {sample_gaps}")
    assert 60 <= len(frames) <= 125  # at most 60 fps
    assert n >= 1500  # 1 kHz
    assert seq_gaps == 0 and sample_gaps == 0
    assert all(f["seq"] == i + frames[0]["seq"] for i, f in enumerate(frames))
    assert frames[0]["seq"] == 1 and all(f["dropped"] == 0 for f in frames)
    assert all(f["flags"] == 0 and f["channels"].size == len(names) for f in frames)
    # The newest sample arrives within tens of milliseconds of its tick.
    lat = time.time() - (hello["epoch_unix_s"] + frames[-1]["t_s"][-1])
    assert -0.05 < lat < 2.0, lat
    states = [m for m in texts if m["type"] == "state"]
    assert 10 <= len(states) <= 40  # 10 Hz (plus changes)
    s = states[-1]
    print(json.dumps(s))
    assert set(s) == STATE_KEYS
    assert s["connected"] is True and s["alive"] is True
    assert s["state"] in ("OFF", "IDLE") and s["faults"] == [] and s["latched_fault"] is False
    assert s["supply_pressure_pa"] > 1e6
    assert s["supervisor"]["state"] == "running" and s["supervisor"]["restarts"] == 0
    assert set(s["timing"]) == {"missed_10s", "p99_lateness_us_10s", "max_lateness_us_10s"}
    assert s["server_heartbeat_age_s"] < 0.1 and s["trial"] is None
    assert [m["seq"] for m in states] == sorted(m["seq"] for m in states)


def test_subscription_and_decimation(live: Live) -> None:
    with live.connect() as ws:
        hello = hello_of(ws)
        names = [c["name"] for c in hello["channels"]]
        ws.send(json.dumps({"type": "subscribe", "channels": ["q_q4", "tau_meas_q4"],
                            "max_fps": 10, "max_rows": 20}))  # fmt: skip
        collect(ws, 0.3)  # frames of the old subscription still on their way
        frames, texts = collect(ws, 2.0)
    assert not [m for m in texts if m["type"] == "error"]
    assert 12 <= len(frames) <= 24, len(frames)  # 10 fps
    for f in frames:
        assert f["channels"].tolist() == [names.index("q_q4"), names.index("tau_meas_q4")]
        assert f["values"].shape == (2, f["t_s"].size)
        assert f["t_s"].size <= 20 and f["t_s"].size % 2 == 0
        assert f["flags"] & FLAG_DECIMATED
        lo, hi = f["values"][:, 0::2], f["values"][:, 1::2]
        assert np.all(lo <= hi)
        assert np.all(np.diff(f["t_s"]) >= 0)
    spans = [f["t_s"][-1] - f["t_s"][0] for f in frames]
    assert np.median(spans) > 0.05  # each frame covers ~0.1 s of samples


def test_bad_subscribe_names_the_value_and_keeps_the_old_one(live: Live) -> None:
    with live.connect() as ws:
        hello = hello_of(ws)
        for bad, needle in (
            ({"channels": ["no_such_channel"]}, "'no_such_channel'"),
            ({"max_fps": 0}, "max_fps 0"),
            ({"max_fps": 61}, "max_fps 61"),
            ({"max_rows": 1}, "max_rows 1"),
            ({"channels": "q_q1"}, "channels 'q_q1'"),
        ):
            ws.send(json.dumps({"type": "subscribe", **bad}))
            frames, texts = collect(ws, 0.4)
            errors = [m for m in texts if m["type"] == "error"]
            assert len(errors) == 1, texts
            assert needle in errors[0]["detail"] and "allowed" in errors[0]["detail"]
            assert frames and all(f["channels"].size == len(hello["channels"]) for f in frames)
        ws.send(json.dumps({"type": "ping", "t": 12.5}))
        _, texts = collect(ws, 0.3)
        pong = [m for m in texts if m["type"] == "pong"]
        assert (
            pong and pong[0]["t"] == 12.5 and abs(pong[0]["server_time_unix_s"] - time.time()) < 5
        )


def close_code(ws: Connection) -> tuple[int | None, str]:
    with pytest.raises(ConnectionClosed) as info:
        for _ in range(100):
            ws.recv(timeout=10)
    rcvd = info.value.rcvd
    return (rcvd.code, rcvd.reason) if rcvd is not None else (None, "")


def test_no_login_is_closed_4401(live: Live) -> None:
    with connect(live.ws_url, open_timeout=20) as ws:
        code, reason = close_code(ws)
    assert code == 4401 and "not logged in" in reason
    with connect(live.ws_url, additional_headers={"Authorization": "Bearer nonsense"}) as ws:
        code, _ = close_code(ws)
    assert code == 4401


def test_cookie_needs_the_servers_own_origin(live: Live) -> None:
    r = httpx.post(
        f"{live.srv.base}/auth/login", json={"username": "viewer", "password": live.viewer_pw}
    )
    assert r.status_code == 200, r.text
    cookie = f"limpact_session={r.cookies['limpact_session']}"
    for origin in ("http://evil.example", None):
        with connect(live.ws_url, additional_headers={"Cookie": cookie}, origin=origin) as ws:  # type: ignore[arg-type]
            code, reason = close_code(ws)
        assert code == 4403, (origin, code, reason)
        assert ("evil.example" in reason) if origin else ("Origin" in reason)
    with connect(live.ws_url, additional_headers={"Cookie": cookie}, origin=live.http) as ws:  # type: ignore[arg-type]
        assert hello_of(ws)["channels"]


def test_logout_while_connected_closes_4401(live: Live) -> None:
    tok = live.token()
    with live.connect(tok) as ws:
        hello_of(ws)
        r = httpx.post(f"{live.srv.base}/auth/logout", headers={"Authorization": f"Bearer {tok}"})
        assert r.status_code == 204
        t0 = time.monotonic()
        code, reason = close_code(ws)
        took = time.monotonic() - t0
    print(f"\nclosed {code} {reason!r} {took:.2f} s after the logout")
    assert code == 4401 and reason == "login expired" and took < 3.0


def _small_socket(url: str) -> socket.socket:
    """A connected socket with a small receive buffer, so that a client that stops reading
    fills it (and the server's send buffer) quickly."""
    host, port = re.match(r"ws://([^:/]+):(\d+)", url).groups()  # type: ignore[union-attr]
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, int(port)))
    return sock


def test_stalled_client_drops_only_its_own_frames(live: Live) -> None:
    before = live.srv.status()
    tok = live.token()
    good_result: dict[str, Any] = {}

    def good() -> None:
        with live.connect(tok) as ws:
            hello = hello_of(ws)
            ready.set()
            frames, texts = collect(ws, 4.0)
        good_result.update(hello=hello, frames=frames, texts=texts)

    ready = threading.Event()
    t = threading.Thread(target=good)
    t.start()
    assert ready.wait(30)
    stalled = connect(
        live.ws_url,
        sock=_small_socket(live.ws_url),
        additional_headers={"Authorization": f"Bearer {tok}"},
        max_queue=1,
        open_timeout=20,
    )
    with stalled:
        hello_of(stalled)
        time.sleep(3.0)  # stop reading
        frames, texts = collect(stalled, 1.5)
    t.join(30)
    after = live.srv.status()
    dropped = [m for m in texts if m["type"] == "dropped"]
    seqs = [f["seq"] for f in frames]
    seq_jump = int(np.max(np.diff(seqs))) - 1 if len(seqs) > 1 else 0
    g_seq, g_samples = gaps(good_result["frames"], good_result["hello"]["rate_hz"])
    print(
        f"\nstalled: {sum(m['frames'] for m in dropped)} frames dropped ({len(dropped)} notices,"
        f" total {dropped[-1]['total'] if dropped else 0}), largest seq jump {seq_jump}; good "
        f"client: {len(good_result['frames'])} frames, seq gaps {g_seq}, sample gaps "
        f"{g_samples}; missed deadlines last 10 s before {before['last_10s']['missed']} "
        f"after {after['last_10s']['missed']}, faults after {after['faults']}"
    )
    assert dropped and dropped[0]["frames"] > 0 and dropped[-1]["total"] >= dropped[0]["frames"]
    assert frames and frames[-1]["dropped"] == dropped[-1]["total"]
    assert seq_jump >= 1  # the gap shows in the seq too
    # ~180 frames in 3 s, of which the queue (8) and what the sockets hold (the server bounds
    # its send buffer, ~0.7 s of frames, docs/stream.md) got through
    assert dropped[-1]["total"] >= 30 + QUEUE_FRAMES
    # The other client, at the same time, lost nothing.
    assert g_seq == 0 and g_samples == 0 and len(good_result["frames"]) >= 150
    assert all(f["dropped"] == 0 for f in good_result["frames"])
    # The heartbeat did not suffer: no trip, controller alive, server beat fresh throughout.
    assert after["alive"] and "HEARTBEAT_LOST" not in after["faults"]
    assert after["safety_state"] not in ("FAULT", "ESTOP")
    states = [m for m in good_result["texts"] if m["type"] == "state"]
    assert states and max(m["server_heartbeat_age_s"] for m in states) < 0.1
    rate_before = before["last_10s"]["missed_rate"] or 0.0
    rate_after = after["last_10s"]["missed_rate"] or 0.0
    assert rate_after <= 2 * rate_before + 0.05, (rate_before, rate_after)


def test_example_script_reports_rate_and_latency(live: Live, tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text(live.viewer_pw + "\n")
    out = subprocess.run(
        [sys.executable, "examples/stream_client.py", "--url", live.http, "--user", "viewer",
         "--password-file", str(pw), "--seconds", "2.5"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    print("\n" + out.stdout)
    summary = next(line for line in out.stdout.splitlines() if line.startswith("summary"))
    figures = dict(kv.split("=") for kv in summary.split()[1:])
    assert float(figures["samples_per_s"]) > 700  # 1 kHz, less the first hello's wait
    assert 30 <= float(figures["frames_per_s"]) <= 61
    assert int(figures["dropped_frames"]) == 0 and int(figures["missing_samples"]) == 0
    assert 0 <= float(figures["latency_median_ms"]) < 100
    assert float(figures["latency_p99_ms"]) >= float(figures["latency_median_ms"])
    assert re.search(r"rate \d+ samples/s", out.stdout)
    assert math.isfinite(float(figures["latency_p99_ms"]))


def test_a_running_trial_shows_its_progress_block_and_limits(live: Live) -> None:
    srv = live.srv
    sid = srv.ready_session("STREAM-1")
    protocol = srv.post("/protocols", json=prbs_protocol("stream", 8.0))
    seen: list[dict[str, Any]] = []
    after: list[dict[str, Any]] = []
    with live.connect() as ws:
        hello_of(ws)
        r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
        if r.status_code == 409 and "return_to_range" in r.json()["detail"]:
            # the shoulder sank out of the patient's range while the power was off
            # (docs/plant.md): bring it back first, as an operator would
            srv.return_to_range()
            r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
        assert r.status_code == 201, r.text
        trial = r.json()
        end = time.monotonic() + 20
        try:
            while time.monotonic() < end and len(seen) < 10 and not after:
                _, texts = collect(ws, 0.2)
                for m in texts:
                    if m["type"] == "state":
                        (seen if m["trial"] else after if seen else []).append(m)
        finally:
            srv.api().post(f"/trials/{trial['id']}/abort", json={"reason": "the test is done"})
    with contextlib.suppress(AssertionError):
        srv.reset_fault_if_latched()
    assert seen, f"no state message named the running trial (after it: {after[:1]})"
    s = seen[-1]
    print(f"\nstate during a trial: {json.dumps(s)}")
    assert s["trial"]["id"] == trial["id"]
    pct = [m["trial"]["progress_pct"] for m in seen]
    assert 0 <= pct[0] <= pct[-1] <= 100
    assert s["trial"]["time_left_s"] > 0
    assert s["trial"]["block"] in (None, 1)  # one block
    lim = s["limits"]
    assert lim is not None
    assert all(len(lim[k]) == 4 for k in ("q_min_deg", "q_max_deg", "tau_max_nm"))
    assert all(lo < hi for lo, hi in zip(lim["q_min_deg"], lim["q_max_deg"], strict=True))
    assert all(0 < t <= 36 for t in lim["tau_max_nm"])
    if len(seen) >= 10:
        assert s["state"] == "RUNNING" and pct[-1] > pct[0]
    elif after and after[0]["faults"]:  # it tripped (a loaded machine: OVERRUN_STREAK)
        print(f"the trial tripped: {after[0]['faults']}")
        assert all("of the trial" in f["text"] for f in after[0]["faults"])


def test_estop_shows_in_the_state_at_once_with_its_sentence(live: Live) -> None:
    with live.connect() as ws:
        hello_of(ws)
        collect(ws, 0.3)
        pressed = time.monotonic()
        r = live.srv.api().post("/status/estop")
        assert r.status_code in (200, 202), r.text
        seen: dict[str, Any] | None = None
        while time.monotonic() - pressed < 5 and seen is None:
            _, texts = collect(ws, 0.1)
            for m in texts:
                if m["type"] == "state" and "ESTOP" in [f["name"] for f in m["faults"]]:
                    seen = m
                    break
        took = time.monotonic() - pressed
    with contextlib.suppress(AssertionError):  # the reset may need a return into range first
        live.srv.reset_fault_if_latched()
    assert seen is not None
    print(f"\nstate after the e-stop ({took * 1e3:.0f} ms): {json.dumps(seen)}")
    assert seen["estop_active"] is True and seen["latched_fault"] is True
    assert seen["state"] in ("ESTOP", "FAULT")  # FAULT: an earlier trip still latched
    f = next(x for x in seen["faults"] if x["name"] == "ESTOP")
    assert f["text"].startswith("e-stop pressed") and "controller time" in f["text"]
    assert f["t_s"] is not None and f["t_s"] > 0
