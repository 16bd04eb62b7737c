"""How errors become HTTP answers: 422 with the field path, 404, 409, 503; never a 500 for bad
input.

Every 422 has FastAPI's shape, ``{"detail": [{"loc": [...], "msg": ..., "type": ...}]}``, with
two additions: ``field`` (the dotted path, ``body.upper_arm_length_mm``) and, where the schema
bounds the value, ``ctx`` with the bound (``{"ge": 30, "le": 200}``) and the rejected ``input``.
A protocol's problems are all reported at once, each with ``input`` (the value as typed) and
``ctx.allowed`` (the allowed range in the field's unit).
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.core.errors import (
    ConflictError,
    InvalidError,
    NotFoundError,
    ProblemsError,
    UnavailableError,
)

__all__ = ["install_error_handlers", "validation_detail"]

logger = logging.getLogger(__name__)


def _plain(value: Any) -> Any:
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return str(value)


def validation_detail(errors: Any) -> list[dict[str, Any]]:
    """Pydantic/FastAPI errors as JSON-safe dicts with a ``field`` path."""
    out = []
    for err in errors:
        loc = [x if isinstance(x, int) else str(x) for x in err.get("loc", ())]
        item: dict[str, Any] = {
            "loc": loc,
            "msg": str(err.get("msg", "")),
            "type": str(err.get("type", "value_error")),
            "field": ".".join(str(x) for x in loc),
        }
        if "input" in err:
            inp = _plain(err["input"])
            if isinstance(inp, str) and len(inp) > 200:
                inp = inp[:200] + "..."
            item["input"] = inp
        if err.get("ctx"):
            item["ctx"] = _plain(err["ctx"])
        out.append(item)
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
            items = [
                {
                    "loc": list(loc),
                    "msg": msg,
                    "type": exc.kind,
                    "field": ".".join(map(str, loc)),
                    "input": _plain(value),
                    "ctx": {"allowed": allowed},
                }
                for loc, msg, value, allowed in exc.problems
            ]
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

    @app.exception_handler(OperationalError)
    async def _operational(_: Request, exc: OperationalError) -> JSONResponse:
        logger.error("database error: %s", str(exc.orig).splitlines()[0] if exc.orig else exc)
        return JSONResponse(
            status_code=503,
            content={"detail": "the database is busy or unavailable; try again"},
            headers={"Retry-After": "1"},
        )
