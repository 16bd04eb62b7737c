"""uvicorn's HTTP protocol (httptools), sending each response in one write instead of two.

uvicorn writes a response's status line and headers to the socket when the app sends
``http.response.start``, and the body when it sends ``http.response.body``: two ``send``
system calls for every small JSON response, and on loopback two wake-ups of the client, which
may read the headers alone and then wait for the body. A py-spy profile of the server under the
API benchmark put 13 % of its CPU in those two writes.

:class:`CoalescingHttpToolsProtocol` gives uvicorn's protocol a transport whose writes made in
one turn of the event loop are joined and sent at the end of that turn (``call_soon``). The app
sends the start and the body of a response without yielding to the loop in between, so they
leave together. Nothing waits longer than the current turn. A write that brings the pending
bytes to :data:`FLUSH_AT_BYTES` goes out at once, so a large or streamed body still meets the
socket's own back-pressure (uvicorn pauses the app when the transport's buffer is full).
Closing or aborting the transport sends (or drops) what is pending first.

The protocol also gives every request :data:`HEADER_TIMEOUT_S` to deliver its request line and
headers, counted from the connection (the first request) or from the request's first byte (the
next ones on a kept-alive connection; uvicorn's keep-alive time-out covers the idle time between
them). uvicorn has no such deadline: a client that connects and sends nothing, or trickles its
headers a byte at a time, held its connection, and its file descriptor, for good, and enough of
them would leave none for the operator's requests, the e-stop included. Such a client gets a
408 and the connection is closed. A slow *body* is the body limit's business
(:mod:`server.api.limits`, 408 after 30 s).
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = [
    "FLUSH_AT_BYTES",
    "HEADER_TIMEOUT_S",
    "CoalescingHttpToolsProtocol",
    "CoalescingTransport",
]

FLUSH_AT_BYTES = 64 * 1024

#: How long a request may take to send its request line and headers (s).
HEADER_TIMEOUT_S = 10.0

_TIMED_OUT = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
    b"connection: close\r\ncontent-length: 53\r\n\r\n"
    b"the request's headers took more than the time allowed"
)


class CoalescingTransport:
    """A transport wrapper: writes of one loop turn leave in one ``write`` of the transport.

    Everything but writing and closing is the wrapped transport's own (``__getattr__``)."""

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop) -> None:
        self._transport = transport
        self._loop = loop
        self._pending: list[bytes] = []
        self._pending_bytes = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if not data:
            return
        if not self._pending:
            self._loop.call_soon(self.flush)
        self._pending.append(data if isinstance(data, bytes) else bytes(data))  # no copy
        self._pending_bytes += len(data)
        if self._pending_bytes >= FLUSH_AT_BYTES:
            self.flush()

    def writelines(self, lines: Any) -> None:
        for data in lines:
            self.write(data)

    def flush(self) -> None:
        """Send what is pending now (a no-op when nothing is, or the transport is closing)."""
        if not self._pending:
            return
        data = self._pending[0] if len(self._pending) == 1 else b"".join(self._pending)
        self._pending.clear()
        self._pending_bytes = 0
        if not self._transport.is_closing():
            self._transport.write(data)

    def get_write_buffer_size(self) -> int:
        return self._transport.get_write_buffer_size() + self._pending_bytes

    def write_eof(self) -> None:
        self.flush()
        self._transport.write_eof()

    def close(self) -> None:
        self.flush()
        self._transport.close()

    def abort(self) -> None:
        self._pending.clear()
        self._pending_bytes = 0
        self._transport.abort()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


class CoalescingHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol on a :class:`CoalescingTransport` (``uvicorn.run(http=)``),
    with a deadline for each request's headers (see the module docstring)."""

    header_timeout_s = HEADER_TIMEOUT_S
    _header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        wrapped: Any = CoalescingTransport(transport, self.loop)
        super().connection_made(wrapped)
        self._arm_header_timer()

    def _arm_header_timer(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_late)

    def _disarm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing():
            self.transport.write(_TIMED_OUT)
            self.transport.close()

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm_header_timer()  # the next request on a kept-alive connection

    def on_headers_complete(self) -> None:
        self._disarm_header_timer()
        super().on_headers_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_timer()
        super().connection_lost(exc)
