"""How errors become HTTP answers: 422 with the field path, 404, 409, 503, 507 (a disk full:
the answer says so); never a 500 for bad input.

Every 422 has FastAPI's shape, ``{"detail": [{"loc": [...], "msg": ..., "type": ...}]}``, with
two additions: ``field`` (the dotted path, ``body.upper_arm_length_mm``) and, where the schema
bounds the value, ``ctx`` with the bound (``{"ge": 30, "le": 200}``) and the rejected ``input``.
A protocol's problems are all reported at once, each with ``input`` (the value as typed) and
``ctx.allowed`` (the allowed range in the field's unit). A value that does not match a field's
``pattern`` is said in words ("not valid; allowed: 3-32 characters: letters A-Z or a-z, ..."),
the regex kept in ``ctx.pattern``.
"""

from __future__ import annotations

import itertools
import logging
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.core.errors import (
    ConflictError,
    InsufficientStorageError,
    InvalidError,
    NotFoundError,
    ProblemsError,
    UnavailableError,
)
from server.schemas.common import pattern_words
from server.trials.disk import is_disk_full

__all__ = ["install_error_handlers", "validation_detail"]

logger = logging.getLogger(__name__)


#: How much of a rejected value a 422 echoes back: a few levels, items and characters. The
#: value may be anything a client sent (a document nested 900 levels deep, a megabyte of text,
#: NaN, a lone surrogate); the echo must stay small and always encodable.
ECHO_DEPTH = 2
ECHO_ITEMS = 10
ECHO_CHARS = 200
#: At most this many errors are listed in one 422 (and a last item says how many were left out).
MAX_ERRORS = 100


def _text(value: str) -> str:
    """``value`` cut to :data:`ECHO_CHARS`, a lone surrogate written as its escape (``\\ud800``),
    so that the answer encodes as UTF-8."""
    if len(value) > ECHO_CHARS:
        value = value[:ECHO_CHARS] + "..."
    return value.encode("utf-8", "backslashreplace").decode("utf-8")


def _plain(value: Any, depth: int = 0) -> Any:
    """A bounded, JSON-safe echo of ``value`` (recursion at most :data:`ECHO_DEPTH` deep)."""
    if value is None or isinstance(value, bool | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, list | tuple | dict):
        if depth >= ECHO_DEPTH:
            return f"({type(value).__name__} of {len(value)} items)"
        if isinstance(value, dict):
            items = list(itertools.islice(value.items(), ECHO_ITEMS))
            out: Any = {_text(str(k)): _plain(v, depth + 1) for k, v in items}
            if len(value) > ECHO_ITEMS:
                out["..."] = f"{len(value) - ECHO_ITEMS} more keys"
            return out
        out = [_plain(v, depth + 1) for v in value[:ECHO_ITEMS]]
        if len(value) > ECHO_ITEMS:
            out.append(f"... {len(value) - ECHO_ITEMS} more items")
        return out
    return _text(str(value))


def _message(err: Any) -> str:
    """The error's message; for a pattern with a description
    (:func:`server.schemas.common.in_words`), what the pattern allows in words instead of
    pydantic's "String should match pattern '^...$'"."""
    if err.get("type") == "string_pattern_mismatch" and isinstance(err.get("ctx"), dict):
        words = pattern_words(err["ctx"].get("pattern"))
        if words is not None:
            return f"not valid; allowed: {words}"
    return str(err.get("msg", ""))


def validation_detail(errors: Any) -> list[dict[str, Any]]:
    """Pydantic/FastAPI errors as JSON-safe dicts with a ``field`` path; the rejected input and
    the bounds echoed in bounded form (:func:`_plain`), at most :data:`MAX_ERRORS` of them."""
    errors = list(errors)
    out = []
    for err in errors[:MAX_ERRORS]:
        loc = [x if isinstance(x, int) else _text(str(x)) for x in err.get("loc", ())]
        item: dict[str, Any] = {
            "loc": loc,
            "msg": _text(_message(err)),
            "type": _text(str(err.get("type", "value_error"))),
            "field": ".".join(str(x) for x in loc),
        }
        if "input" in err:
            item["input"] = _plain(err["input"])
        if err.get("ctx"):
            item["ctx"] = _plain(err["ctx"])
        out.append(item)
    if len(errors) > MAX_ERRORS:
        out.append(
            {
                "loc": ["body"],
                "msg": f"{len(errors) - MAX_ERRORS} more errors are not listed",
                "type": "too_many_errors",
                "field": "body",
            }
        )
    return out


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers on ``app``."""

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 400:
            # FastAPI's answer to a body it cannot decode (not UTF-8): bad input, so a 422.
            item = {
                "loc": ["body"],
                "msg": f"the body cannot be read: {exc.detail}",
                "type": "body_invalid",
                "field": "body",
            }
            return JSONResponse(status_code=422, content={"detail": [item]})
        return await http_exception_handler(request, exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": validation_detail(exc.errors())})

    @app.exception_handler(InvalidError)
    async def _invalid(_: Request, exc: InvalidError) -> JSONResponse:
        if isinstance(exc, ProblemsError):
            items = []
            for problem in exc.problems:
                at = exc.loc_of(problem)
                items.append(
                    {
                        "loc": list(at),
                        "msg": problem.message,
                        "type": exc.kind,
                        "field": ".".join(map(str, at)),
                        "input": _plain(problem.value),
                        "ctx": {"allowed": problem.allowed},
                    }
                )
            return JSONResponse(status_code=422, content={"detail": items})
        loc = list(exc.loc)
        item = {"loc": loc, "msg": exc.message, "type": exc.kind, "field": ".".join(map(str, loc))}
        return JSONResponse(status_code=422, content={"detail": [item]})

    @app.exception_handler(NotFoundError)
    async def _not_found(_: Request, exc: NotFoundError) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": exc.message})

    @app.exception_handler(ConflictError)
    async def _conflict(_: Request, exc: ConflictError) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": exc.message})

    @app.exception_handler(UnavailableError)
    async def _unavailable(_: Request, exc: UnavailableError) -> JSONResponse:
        return JSONResponse(
            status_code=503, content={"detail": exc.message}, headers={"Retry-After": "1"}
        )

    @app.exception_handler(PermissionError)
    async def _forbidden(_: Request, exc: PermissionError) -> JSONResponse:
        return JSONResponse(status_code=403, content={"detail": str(exc)})

    @app.exception_handler(IntegrityError)
    async def _integrity(_: Request, exc: IntegrityError) -> JSONResponse:
        logger.warning("integrity error: %s", str(exc.orig).splitlines()[0] if exc.orig else exc)
        return JSONResponse(
            status_code=409, content={"detail": "the change conflicts with existing data"}
        )

    @app.exception_handler(DataError)
    async def _data(_: Request, exc: DataError) -> JSONResponse:
        # A value the schema let through but the database cannot store: still the input's fault.
        logger.warning("data error: %s", str(exc.orig).splitlines()[0] if exc.orig else exc)
        item = {
            "loc": ["body"],
            "msg": "a value cannot be stored",
            "type": "data_error",
            "field": "body",
        }
        return JSONResponse(status_code=422, content={"detail": [item]})

    @app.exception_handler(InsufficientStorageError)
    async def _no_room(_: Request, exc: InsufficientStorageError) -> JSONResponse:
        return JSONResponse(status_code=507, content={"detail": exc.message})

    @app.exception_handler(OperationalError)
    async def _operational(_: Request, exc: OperationalError) -> JSONResponse:
        cause = str(exc.orig).splitlines()[0] if exc.orig else str(exc)
        logger.error("database error: %s", cause)
        if is_disk_full(exc):  # the answer names the cause: nothing was stored, free space
            detail = f"the data disk is full ({cause}): nothing was stored; free space and retry"
            return JSONResponse(status_code=507, content={"detail": detail})
        return JSONResponse(
            status_code=503,
            content={"detail": "the database is busy or unavailable; try again"},
            headers={"Retry-After": "1"},
        )
