"""The HTTP protocol `limpact serve` runs: a response leaves in one socket write, and large,
streamed and back-to-back responses arrive whole (a real uvicorn on a real socket)."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import uvicorn
from starlette.types import Receive, Scope, Send
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from server.api.http_protocol import (
    FLUSH_AT_BYTES,
    CoalescingHttpToolsProtocol,
    CoalescingTransport,
)

BIG = 3 * FLUSH_AT_BYTES + 17
CHUNK = 16 * 1024


class _Counting:
    """Forwards to a transport, counting the writes that reach it."""

    writes: list[int]

    def __init__(self, transport: Any, writes: list[int]) -> None:
        self._transport = transport
        self.writes = writes

    def write(self, data: bytes) -> None:
        self.writes.append(len(data))
        self._transport.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


WRITES: dict[str, list[int]] = {"coalescing": [], "plain": []}


class _CountedCoalescing(CoalescingHttpToolsProtocol):
    def connection_made(self, transport: Any) -> None:
        super().connection_made(_Counting(transport, WRITES["coalescing"]))


class _CountedPlain(HttpToolsProtocol):
    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(_Counting(transport, WRITES["plain"]))


async def _app(scope: Scope, receive: Receive, send: Send) -> None:
    if scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            await send({"type": "lifespan.startup.complete"})
        await send({"type": "lifespan.shutdown.complete"})
        return
    path = scope["path"]
    if path == "/stream":  # chunked, with a pause between chunks
        await send({"type": "http.response.start", "status": 200, "headers": []})
        for i in range(3):
            await send({"type": "http.response.body", "body": b"%d;" % i, "more_body": True})
            await asyncio.sleep(0.01)
        await send({"type": "http.response.body", "body": b"end"})
        return
    body = b"x" * BIG if path == "/big" else b'{"ok": true}'
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    # in chunks sent without yielding to the loop: all in one turn
    for at in range(0, len(body), CHUNK):
        more = at + CHUNK < len(body)
        await send({"type": "http.response.body", "body": body[at : at + CHUNK], "more_body": more})


def _serve(protocol: type[asyncio.Protocol]) -> Iterator[str]:
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    server = uvicorn.Server(
        uvicorn.Config(_app, host="127.0.0.1", port=port, http=protocol, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@pytest.fixture
def coalescing() -> Iterator[str]:
    WRITES["coalescing"].clear()
    yield from _serve(_CountedCoalescing)


@pytest.fixture
def plain() -> Iterator[str]:
    WRITES["plain"].clear()
    yield from _serve(_CountedPlain)


def test_a_small_response_leaves_in_one_write_where_uvicorn_alone_takes_two(
    coalescing: str, plain: str
) -> None:
    for base in (coalescing, plain):
        with httpx.Client(base_url=base) as client:  # one kept-alive connection
            for _ in range(5):
                r = client.get("/small")
                assert r.status_code == 200 and r.json() == {"ok": True}
    assert len(WRITES["plain"]) == 10  # headers, then body, for each of the 5
    assert len(WRITES["coalescing"]) == 5
    assert sum(WRITES["coalescing"]) == sum(WRITES["plain"])


def test_large_and_streamed_responses_arrive_whole(coalescing: str) -> None:
    with httpx.Client(base_url=coalescing) as client:
        big = client.get("/big")
        assert big.status_code == 200 and big.content == b"x" * BIG
        # a body written in one turn reaches the socket every FLUSH_AT_BYTES, not all at the end
        assert len(WRITES["coalescing"]) >= BIG // FLUSH_AT_BYTES
        assert max(WRITES["coalescing"]) <= FLUSH_AT_BYTES + CHUNK
        stream = client.get("/stream")
        assert stream.status_code == 200 and stream.content == b"0;1;2;end"
        again = client.get("/small")
        assert again.json() == {"ok": True}


class _FakeTransport:
    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self.closed = False
        self.aborted = False

    def write(self, data: bytes) -> None:
        assert not self.closed
        self.sent.append(data)

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def abort(self) -> None:
        self.aborted = self.closed = True

    def get_write_buffer_size(self) -> int:
        return 0

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return ("127.0.0.1", 1234) if name == "peername" else default


def test_writes_of_one_turn_are_joined_and_close_sends_what_is_pending() -> None:
    async def scenario() -> list[Any]:
        fake = _FakeTransport()
        t = CoalescingTransport(fake, asyncio.get_running_loop())  # type: ignore[arg-type]
        out: list[Any] = []
        t.write(b"head|")
        t.write(memoryview(b"body"))
        t.write(b"")
        out.append((list(fake.sent), t.get_write_buffer_size()))
        await asyncio.sleep(0)  # the loop's turn ends
        out.append(list(fake.sent))
        t.write(b"x" * FLUSH_AT_BYTES)  # at the threshold: now, not at the end of the turn
        out.append(len(fake.sent))
        t.write(b"last")
        t.close()
        out.append((fake.sent[-1], fake.closed))
        await asyncio.sleep(0)
        t.write(b"too late")  # on a closing transport: dropped, as the transport would
        await asyncio.sleep(0)
        out.append((len(fake.sent), t.get_extra_info("peername")))
        return out

    pending, joined, flushed, closed, after = asyncio.run(scenario())
    assert pending == ([], 9)
    assert joined == [b"head|body"]
    assert flushed == 2
    assert closed == (b"last", True)
    assert after == (3, ("127.0.0.1", 1234))


def test_abort_drops_what_is_pending() -> None:
    async def scenario() -> _FakeTransport:
        fake = _FakeTransport()
        t = CoalescingTransport(fake, asyncio.get_running_loop())  # type: ignore[arg-type]
        t.write(b"never")
        t.abort()
        await asyncio.sleep(0)
        return fake

    fake = asyncio.run(scenario())
    assert fake.aborted and fake.sent == []


class _QuickHeaders(CoalescingHttpToolsProtocol):
    header_timeout_s = 0.5


@pytest.fixture
def quick_headers() -> Iterator[str]:
    yield from _serve(_QuickHeaders)


def _connect(base: str) -> socket.socket:
    host, port = base.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=5)
    return sock


def _read_all(sock: socket.socket) -> bytes:
    got = b""
    while chunk := sock.recv(4096):
        got += chunk
    return got


def test_a_client_that_sends_nothing_or_trickles_its_headers_is_cut_off(
    quick_headers: str,
) -> None:
    """uvicorn alone keeps such a connection (and its file descriptor) open for good."""
    silent = _connect(quick_headers)
    t0 = time.monotonic()
    assert b"408 Request Timeout" in _read_all(silent)  # the server closed it
    assert time.monotonic() - t0 < 3.0
    trickle = _connect(quick_headers)
    t0 = time.monotonic()
    trickle.sendall(b"GET /small HTTP/1.1\r\nHost: x\r\n")
    closed = False
    for _ in range(30):  # a header byte every 0.1 s: each byte would reset an idle timer
        try:
            trickle.sendall(b"X")
        except OSError:
            closed = True
            break
        time.sleep(0.1)
    got = b"" if closed else _read_all(trickle)
    assert closed or b"408" in got
    assert time.monotonic() - t0 < 3.0
    silent.close()
    trickle.close()


def test_requests_that_send_their_headers_in_time_are_served_on_a_kept_alive_connection(
    quick_headers: str,
) -> None:
    with httpx.Client(base_url=quick_headers) as client:
        for _ in range(3):
            assert client.get("/small").json() == {"ok": True}
            time.sleep(0.7)  # longer than the header deadline, idle between requests
        r = client.get("/stream")  # a response that takes a while is not cut by it
        assert r.text == "0;1;2;end"
