"""What a request body may be: its size, how long it may take to arrive, and what JSON it may hold.

Nothing a client sends may starve the station monitor's heartbeat (server/station/monitor.py: a
thread
that beats every 20 ms; the controller trips ``HEARTBEAT_LOST`` after 100 ms). The thread needs
the interpreter lock to beat, and ``json.loads`` holds it for the whole parse: ~25 ms per MiB
of short keys, ~45 ms per MiB of empty arrays on this machine. So a body's parse cost is bounded
before it is parsed:

* size: :class:`BodyLimitMiddleware` answers **413** to a body over :data:`MAX_BODY_BYTES`
  (1 MiB) before the app sees it, by its ``Content-Length`` (nothing of it is read) or, for a
  chunked body, as soon as the bytes received pass the limit. The largest real body is a
  protocol of 200 blocks with every field at its widest: ~140 kB compact, ~250 kB indented
  with every label escaped; an everyday one is 1-3 kB.
* time: a body must arrive within :data:`BODY_TIMEOUT_S` of the app first asking for it
  (**408** otherwise), so a slow sender cannot hold a request open for ever.
* shape: :func:`parse_json_body` counts the brackets, colons and commas of the raw bytes first
  (``bytes.count``, ~0.1 ms per MiB) and refuses, with a **422** on ``body``, a body with more
  than :data:`MAX_JSON_CONTAINERS` objects and arrays, :data:`MAX_JSON_KEYS` keys or
  :data:`MAX_JSON_VALUES` values (the counts include those characters inside strings, so they
  only overcount). The largest protocol has ~400 containers, ~4 400 keys and ~6 000 values;
  the limits bound the worst parse to ~10 ms.
* content: NaN, Infinity and numbers beyond the float range (``1e999``) are not JSON numbers,
  and a lone UTF-16 surrogate (``"\\ud800"``) is not a character: each is a **422** with the
  field path (``body.blocks.0.amplitude_nm``), where Python's parser would let them through.

The routes (server/api/routing.py) authenticate a request before they read its body, so a
client without a valid login never gets its body read at all (401).
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from collections.abc import Iterator
from typing import Any

from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.schemas.common import Message as MessageBody

__all__ = [
    "BODY_TIMEOUT_S",
    "MAX_BODY_BYTES",
    "MAX_JSON_CONTAINERS",
    "MAX_JSON_KEYS",
    "MAX_JSON_VALUES",
    "TOO_LARGE",
    "BodyLimitMiddleware",
    "BodyTimeout",
    "BodyTooLarge",
    "parse_json_body",
]

MAX_BODY_BYTES = 1 << 20  # 1 MiB; the largest real body is ~140-250 kB (module docstring)
BODY_TIMEOUT_S = 30.0
MAX_JSON_CONTAINERS = 10_000
MAX_JSON_KEYS = 20_000
MAX_JSON_VALUES = 50_000
#: A 413 by ``Content-Length`` keeps the connection and lets uvicorn read the rest of the body
#: away, so that the client, still sending, reads the answer instead of a reset; beyond this
#: declared size the connection is closed instead.
_DRAIN_MAX_BYTES = 64 << 20
#: The 413 in the OpenAPI document of every route that takes a body (server/api/routing.py).
TOO_LARGE: dict[int | str, dict[str, Any]] = {
    413: {"model": MessageBody, "description": f"The body is larger than {MAX_BODY_BYTES} bytes"}
}


class BodyTooLarge(HTTPException):
    """The body passed :data:`MAX_BODY_BYTES` while it was read (413).

    An HTTPException, so that FastAPI's body reading lets it through to the error handlers
    instead of turning it into a 400."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, _too_large(limit), headers={"Connection": "close"})


class BodyTimeout(HTTPException):
    """The body did not arrive within :data:`BODY_TIMEOUT_S` (408)."""

    def __init__(self, timeout_s: float) -> None:
        detail = f"the request body did not arrive within {timeout_s:g} s"
        super().__init__(408, detail, headers={"Connection": "close"})


def _too_large(limit: int) -> str:
    return f"the request body is larger than {limit} bytes ({limit >> 10} KiB)"


class BodyLimitMiddleware:
    """Answer 413 to a body over ``max_body_bytes`` and 408 to one that takes longer than
    ``body_timeout_s`` to arrive, before the app parses anything (pure ASGI)."""

    def __init__(
        self,
        app: ASGIApp,
        max_body_bytes: int = MAX_BODY_BYTES,
        body_timeout_s: float = BODY_TIMEOUT_S,
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_body_bytes:
            close = declared > _DRAIN_MAX_BYTES
            await _answer(send, 413, _too_large(self.max_body_bytes), close=close)
            return
        limit, timeout_s = self.max_body_bytes, self.body_timeout_s
        received = 0
        deadline: float | None = None
        started = False

        async def limited_receive() -> Message:
            nonlocal received, deadline
            now = time.monotonic()
            if deadline is None:
                deadline = now + timeout_s
            try:
                async with asyncio.timeout(max(0.0, deadline - now)):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(timeout_s) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except (BodyTooLarge, BodyTimeout) as exc:
            # Raised where nothing turned it into an answer (outside a route): answer here.
            if started:
                raise
            await _answer(send, exc.status_code, str(exc.detail), close=True)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the HTTP parser has refused such a request already
    return None


async def _answer(send: Send, status: int, detail: str, *, close: bool) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# ---- the JSON of a body ----------------------------------------------------------------------


class _NonFinite:
    """What the parser makes of ``NaN``, ``Infinity`` and an overflowing number (never kept)."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


# A surrogate written as an escape (\ud800-\udfff) or as raw (invalid) UTF-8 bytes, which
# ``json.loads`` decodes with "surrogatepass": then the strings are searched for a lone one.
_MAYBE_SURROGATE = re.compile(rb"\\[uU][dD][89a-fA-F]|\xed[\xa0-\xbf]")
_SURROGATE = re.compile("[\ud800-\udfff]")


def _invalid(loc: tuple[str | int, ...], msg: str, kind: str, **ctx: Any) -> dict[str, Any]:
    item: dict[str, Any] = {"type": kind, "loc": loc, "msg": msg}
    if ctx:
        item["ctx"] = ctx
    return item


def parse_json_body(body: bytes) -> Any:
    """The JSON document of a request body, or :class:`RequestValidationError` (a 422 with the
    field path): too many values (on ``body``), not JSON (with its position), nested deeper than
    the parser's recursion limit, a number that is not finite, a lone surrogate. The sizes and
    the reasons are in the module docstring."""
    counts = {
        "objects and arrays": (body.count(b"{") + body.count(b"["), MAX_JSON_CONTAINERS),
        "keys": (body.count(b":"), MAX_JSON_KEYS),
        "values": (body.count(b","), MAX_JSON_VALUES),
    }
    for what, (count, limit) in counts.items():
        if count > limit:
            msg = f"the body holds more than {limit} {what} (at most {limit} are accepted)"
            raise RequestValidationError([_invalid(("body",), msg, "json_too_large", le=limit)])
    non_finite: list[_NonFinite] = []

    def constant(text: str) -> _NonFinite:
        value = _NonFinite(text)
        non_finite.append(value)
        return value

    def finite_float(text: str) -> float | _NonFinite:
        value = float(text)
        return value if math.isfinite(value) else constant(text)

    try:
        doc = json.loads(body, parse_constant=constant, parse_float=finite_float)
    except json.JSONDecodeError as exc:
        msg = f"JSON decode error: {exc.msg}"
        raise RequestValidationError(
            [_invalid(("body", exc.pos), msg, "json_invalid", error=exc.msg)]
        ) from None
    except RecursionError:
        msg = "the JSON is nested too deeply"
        raise RequestValidationError([_invalid(("body",), msg, "json_invalid")]) from None
    except ValueError as exc:  # an integer of more than 4300 digits, text not UTF-8/16/32
        msg = f"the body cannot be read: {str(exc)[:200]}"
        raise RequestValidationError([_invalid(("body",), msg, "json_invalid")]) from None
    errors = []
    if non_finite or _MAYBE_SURROGATE.search(body):
        for loc, value in _leaves(doc):
            if isinstance(value, _NonFinite):
                msg = (
                    f"{value.text} is not a number JSON allows: give a finite number "
                    "(at most about 1.8e308 in size)"
                )
                errors.append(_invalid(loc, msg, "finite_number", given=value.text))
            elif isinstance(value, str) and _SURROGATE.search(value):
                msg = "the text holds a lone UTF-16 surrogate (\\ud800-\\udfff), not a character"
                errors.append(_invalid(loc, msg, "string_unicode"))
            if len(errors) >= 20:
                break
    if errors:
        raise RequestValidationError(errors)
    return doc


def _leaves(doc: Any) -> Iterator[tuple[tuple[str | int, ...], Any]]:
    """Every key and scalar of ``doc`` with its path under ``body`` (no recursion: the depth is
    whatever the parser accepted). A key is yielded as a string leaf at its own path."""
    stack: list[tuple[tuple[str | int, ...], Any]] = [(("body",), doc)]
    while stack:
        loc, value = stack.pop()
        if isinstance(value, dict):
            for key, item in reversed(value.items()):
                yield (*loc, key), key
                stack.append(((*loc, key), item))
        elif isinstance(value, list):
            stack.extend(((*loc, i), item) for i, item in reversed(list(enumerate(value))))
        else:
            yield loc, value
