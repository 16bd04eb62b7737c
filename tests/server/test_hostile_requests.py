"""Hostile request bodies against a real ``limpact serve``, over real sockets (issue 13, item 2).

Before: the body was read and parsed on the event loop before the login was checked, holding
the interpreter lock; one anonymous POST of 1.1 MB (100 000 keys) tripped a running trial with
``HEARTBEAT_LOST`` in 2 runs of 3, 3.4 MB and 11 MB always did. Here: a body over 1 MiB gets
its 413 from the headers alone, a body without a valid login its 401 unread, and a trial runs
to its end while every hostile client of tests/server/hostile.py works on the server, its
heartbeat fresh throughout.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from controller.rt.link import LinkClient
from tests.server.hostile import (
    AgeSampler,
    HostileClients,
    controller_cpu,
    many_keys,
    raw_request,
)
from tests.server.live import LiveServer, prbs_protocol, wait_for

#: The controller's watchdog trips at 100 ms; the issue asks for under 50 ms. The server beats
#: every 20 ms, so the median age is ~10 ms. On this shared 2-core VM a busy neighbour now and
#: then keeps the server off the CPU for tens of ms whatever it does, so the 99th percentile is
#: held to the issue's 50 ms and the maximum to the watchdog's 100 ms.
MEDIAN_MS = 20.0
P99_MS = 50.0
MAX_MS = 100.0


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    # The heartbeat's watchdog as in production (100 ms); the controller's own overrun streak
    # relaxed, as in test_server_kill.py: the VM's stolen milliseconds are not what is tested.
    srv = LiveServer(tmp_path_factory.mktemp("hostile"), overrun_streak=1000).start()
    yield srv
    srv.stop()


def _token(live: LiveServer) -> str:
    return str(live.api().headers["Authorization"]).split(" ", 1)[1]


def test_a_10_mb_body_gets_its_413_from_the_headers_alone(live: LiveServer) -> None:
    body = b"[" + b"0," * 5_000_000 + b"0]"
    for token in (None, _token(live)):
        status, elapsed_s, early = raw_request(live.port, "/api/v1/patients", body, token=token)
        assert (status, early) == (413, True), (status, early)  # before: read, parsed, then 401
        assert elapsed_s < 1.0
    # A client that sends the whole body anyway (httpx) reads the 413 too.
    r = live.api().post("/patients", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "1048576 bytes" in r.json()["detail"]


def test_a_body_without_a_valid_login_is_not_read(live: LiveServer) -> None:
    body = many_keys(70_000)  # 0.9 MB: under the size limit
    for token in (None, "not-a-token"):
        status, _, early = raw_request(live.port, "/api/v1/protocols", body, token=token)
        assert (status, early) == (401, True)
    status, _, early = raw_request(live.port, "/api/v1/protocols", body, token=_token(live))
    assert status == 422 and not early  # logged in: read, and refused for its 70 000 keys


def test_a_chunked_body_is_cut_off_at_the_limit(live: LiveServer) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(64):
            yield b" " * 65536  # 4 MiB in all, no Content-Length

    with httpx.Client(timeout=30) as client:
        r = client.post(
            f"{live.base}/protocols",
            content=chunks(),
            headers={**live.api().headers, "Content-Type": "application/json"},
        )
    assert r.status_code == 413


def _start_trial(live: LiveServer, sid: str, protocol_id: str) -> dict[str, Any]:
    r = live.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
    if r.status_code == 409 and "return_to_range" in r.json()["detail"]:
        # the shoulder sank out of the patient's range while the power was off (docs/plant.md):
        # bring it back first, as an operator would (tests/server/test_second_server.py)
        live.return_to_range()
        r = live.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
    assert r.status_code == 201, r.text
    return dict(r.json())


def test_a_trial_runs_untripped_through_hostile_clients(live: LiveServer) -> None:
    sid = live.ready_session("HOSTILE-1")
    proto = live.post("/protocols", json=prbs_protocol("hostile", 12.0))
    link = LinkClient.attach(live.station)
    ages = AgeSampler(link)
    clients = HostileClients(live.port, _token(live), cpus=controller_cpu())
    try:
        ages.start()
        trial = _start_trial(live, sid, proto["id"])
        clients.start()
        done = wait_for(
            lambda: (
                (t := live.api().get(f"/trials/{trial['id']}").json())["status"]
                not in ("starting", "running")
                and t
            ),
            90.0,
            "the trial",
        )
    finally:
        clients.stop()
        ages.stop()
        link.detach()
    median_ms, p99_ms, max_ms = ages.summary_ms()
    summary = f"heartbeat age median {median_ms:.1f} p99 {p99_ms:.1f} max {max_ms:.1f} ms; "
    summary += f"answers {dict(clients.statuses)}"
    assert done["status"] == "completed", (done, live.status(), summary)
    assert not live.status()["faults"], summary
    assert median_ms < MEDIAN_MS and p99_ms < P99_MS and max_ms < MAX_MS, summary
    assert not clients.server_errors(), summary
    refused = {case for case, status in clients.statuses if 400 <= status < 500}
    assert {"11MB anonymous", "1.15MB keys anonymous", "nested 950", "NaN"} <= refused, summary
    assert clients.statuses[("11MB anonymous", 413)] >= 1, summary


def test_a_body_slower_than_the_timeout_gets_408() -> None:
    """A sender that stops mid-body: 408 once the body timeout has passed (30 s in the app;
    0.2 s here, on the middleware alone)."""
    from starlette.requests import Request

    from server.api.limits import BodyLimitMiddleware

    async def app(scope: Any, receive: Any, send: Any) -> None:
        await Request(scope, receive).body()
        raise AssertionError("the body cannot have arrived")

    async def receive() -> dict[str, Any]:
        await asyncio.sleep(0.05)
        if sent.count("chunk") < 2:
            sent.append("chunk")
            return {"type": "http.request", "body": b"{", "more_body": True}
        await asyncio.sleep(60)  # the sender stalls
        raise AssertionError("not reached")

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    sent: list[Any] = []
    scope = {"type": "http", "method": "POST", "headers": [], "path": "/"}
    t0 = time.monotonic()
    asyncio.run(BodyLimitMiddleware(app, body_timeout_s=0.2)(scope, receive, send))  # type: ignore[arg-type]
    assert time.monotonic() - t0 < 5.0
    start = next(m for m in sent if isinstance(m, dict) and m["type"] == "http.response.start")
    assert start["status"] == 408 and (b"connection", b"close") in start["headers"]
