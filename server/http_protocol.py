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
"""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = ["FLUSH_AT_BYTES", "CoalescingHttpToolsProtocol", "CoalescingTransport"]

FLUSH_AT_BYTES = 64 * 1024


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
    """uvicorn's httptools protocol on a :class:`CoalescingTransport` (``uvicorn.run(http=)``)."""

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        wrapped: Any = CoalescingTransport(transport, self.loop)
        super().connection_made(wrapped)
