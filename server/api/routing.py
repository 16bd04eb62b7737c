"""Where a plain endpoint runs: one worker-thread hop per request, or none for a light read.

FastAPI runs a plain ``def`` endpoint on a worker thread, and then, because the endpoint was
not a coroutine, validates its return value against the response model on a worker thread
again: two hops through the thread pool per request, each a wake-up of another thread and a
hand-over of the interpreter lock (~0.2 ms apiece on this machine, a tenth of a light read).

:class:`WorkerThreadRoute` wraps a plain endpoint in a coroutine that awaits it on a worker
thread. The database work stays off the event loop; the response (a Pydantic model the
endpoint has already built, never an ORM object) is validated and serialised on the loop. The
signature FastAPI reads is the plain function's (``functools.wraps``), so dependencies,
parameters, the OpenAPI document and the role annotations are unchanged.

A read marked :func:`light_read` (a few small queries: one object, or a page of at most
:data:`LOOP_PAGE_MAX` rows) runs on the event loop itself, with no hop at all, when every
database session it was given never waits (``READS_NEVER_WAIT``: SQLite in WAL mode, whose
readers take no lock). Under load the hop is not only its own cost: forty worker threads and
the loop hand the interpreter lock back and forth, and a request's latency then depends on
how many others are in flight. On PostgreSQL (a socket to a server that may be slow), for a
larger page, or for anything not marked, the endpoint runs on a worker thread as before, so
the loop, which also serves the e-stop, never waits on a database.

On the loop, a light read's result is also kept in the database's :class:`ReadCache`
(server/db/read_cache.py: SQLite only, dropped at the next commit of anyone) under the
endpoint, its arguments and the caller (:func:`cache_key`); the same read asked again before
anything was committed is answered from there. What a read takes from outside the database
(the controller's state, for readiness) is named by its ``vary`` function and is part of the
key; a read given anything the key cannot hold is not cached.

Every router of ``/api/v1`` is made with :func:`api_router`.
"""

from __future__ import annotations

import datetime as dt
import enum
import functools
import inspect
import uuid
from collections.abc import Callable, Coroutine, Hashable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar, overload

from fastapi import APIRouter, Request, Response, params
from fastapi.dependencies.models import Dependant
from fastapi.dependencies.utils import get_flat_params
from fastapi.routing import APIRoute
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.api.deps import authenticate_before_body, get_principal_now, required_role
from server.api.limits import TOO_LARGE, parse_json_body
from server.api.responses import INVALID
from server.core.roles import Role
from server.db.engine import READ_CACHE, READS_NEVER_WAIT
from server.db.models import User
from server.db.read_cache import ReadCache
from server.services import AppServices

__all__ = [
    "LOOP_PAGE_MAX",
    "WorkerThreadRoute",
    "api_router",
    "cache_key",
    "light_read",
    "on_worker_thread",
    "runs_on_loop",
]

LOOP_PAGE_MAX = 100  # rows a light read may page through on the loop (the routes' default pages)
_LIGHT = "__limpact_light_read__"
# Argument values a cache key holds as they are (FastAPI has already parsed them).
_PLAIN = (str, int, float, bytes, uuid.UUID, dt.datetime, dt.date, enum.Enum, type(None))

F = TypeVar("F", bound=Callable[..., Any])
Vary = Callable[[Mapping[str, Any]], Hashable]


@dataclass(frozen=True)
class _LightRead:
    vary: Vary | None


@overload
def light_read(func: F) -> F: ...
@overload
def light_read(*, vary: Vary) -> Callable[[F], F]: ...
def light_read(func: F | None = None, *, vary: Vary | None = None) -> F | Callable[[F], F]:
    """Mark a plain endpoint as a light read: it only reads the database, a few small queries
    (one object, or a page whose size is its ``limit`` parameter), and calls nothing that
    waits. It then runs on the event loop when :func:`runs_on_loop` says so, and its result is
    cached until the next commit (see the module doc).

    ``vary``: what else the result depends on, from the endpoint's arguments (for instance the
    controller's state read through the services); the endpoint may then be given the services.
    Used as ``@light_read`` or ``@light_read(vary=...)``."""

    def mark(f: F) -> F:
        setattr(f, _LIGHT, _LightRead(vary))
        return f

    return mark(func) if func is not None else mark


def cache_key(
    func: Callable[..., Any], kwargs: Mapping[str, Any], vary: Vary | None = None
) -> Hashable | None:
    """The key of a call of the light read ``func`` with ``kwargs`` in the read cache, or None
    if it cannot be cached: the endpoint, every argument but the database sessions (a user as
    its id and role), the services only when ``vary`` says what is read from them, and
    ``vary``'s value."""
    parts: list[Hashable] = []
    for name in sorted(kwargs):
        value = kwargs[name]
        if isinstance(value, Session):
            continue
        if isinstance(value, _PLAIN):
            parts.append((name, type(value).__name__, value))
        elif isinstance(value, User):
            parts.append((name, "user", value.id, value.role))
        elif isinstance(value, AppServices) and vary is not None:
            continue
        else:
            return None
    return (func.__module__, func.__qualname__, tuple(parts), vary(kwargs) if vary else None)


def _read_cache(kwargs: Mapping[str, Any]) -> ReadCache | None:
    """The read cache of the database sessions among ``kwargs`` (None unless all share one)."""
    caches = [v.info.get(READ_CACHE) for v in kwargs.values() if isinstance(v, Session)]
    first = caches[0] if caches else None
    if not isinstance(first, ReadCache) or any(c is not first for c in caches):
        return None
    return first


def runs_on_loop(func: Callable[..., Any], kwargs: Mapping[str, Any]) -> bool:
    """Whether a call of the plain endpoint ``func`` with ``kwargs`` runs on the event loop: it is
    a :func:`light_read`, it was given at least one database session, every session's reads
    never wait, and its page (``limit``), if any, is at most :data:`LOOP_PAGE_MAX` rows."""
    if not getattr(func, _LIGHT, False):
        return False
    sessions = [v for v in kwargs.values() if isinstance(v, Session)]
    if not sessions or not all(s.info.get(READS_NEVER_WAIT) for s in sessions):
        return False
    limit = kwargs.get("limit")
    return not isinstance(limit, int) or limit <= LOOP_PAGE_MAX


def on_worker_thread(func: Callable[..., Any]) -> Callable[..., Any]:
    """A coroutine function that runs ``func`` on a worker thread, or on the loop when
    :func:`runs_on_loop` (``func`` itself if it is already a coroutine function)."""
    if inspect.iscoroutinefunction(func):
        return func
    light: _LightRead | None = getattr(func, _LIGHT, None)

    @functools.wraps(func)
    async def endpoint(**kwargs: Any) -> Any:
        if light is not None and runs_on_loop(func, kwargs):
            cache = _read_cache(kwargs)
            key = cache_key(func, kwargs, light.vary) if cache is not None else None
            if cache is None or key is None:
                return func(**kwargs)
            # What the read takes from outside the database (``vary``) is read again after it:
            # a result is kept only if that did not move while it was built.
            again = (lambda: cache_key(func, kwargs, light.vary)) if light.vary else None
            return cache.get_or_compute(key, functools.partial(func, **kwargs), key_after=again)
        return await run_in_threadpool(func, **kwargs)

    return endpoint


class WorkerThreadRoute(APIRoute):
    """An API route whose plain endpoint runs on a worker thread (or, a light read, on the loop),
    its response on the loop.

    A route that takes a body authenticates the request before the body is read (401/403 for a
    body nobody will look at: FastAPI itself reads and parses the body before it solves any
    dependency), then parses a JSON body with :func:`~server.api.limits.parse_json_body`
    (bounded cost; NaN, Infinity, lone surrogates refused with the field path). Its OpenAPI
    operation lists the 413 of :class:`~server.api.limits.BodyLimitMiddleware`, and a route
    that takes parameters or a body lists its 422 with the app's error body
    (:data:`~server.api.responses.INVALID`, unless the route describes its own) where FastAPI
    would list its own error schema, which lacks ``field``."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, on_worker_thread(endpoint), **kwargs)
        if self.body_field is not None:
            self.responses = {**self.responses, **TOO_LARGE}
        if (self.body_field is not None or get_flat_params(self.dependant)) and not any(
            code in self.responses for code in (422, "422", "4XX", "default")
        ):
            self.responses = {**self.responses, **INVALID}

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler
        form = isinstance(self.body_field.field_info, params.Form)
        # Found on the first request: the dependant is complete only once the route is built.
        login: list[tuple[Role | None, bool] | None] = []

        async def body_route(request: Request) -> Response:
            if not login:
                calls = _calls(self.dependant)
                needs = required_role(self) is not None
                login.append((required_role(self), get_principal_now in calls) if needs else None)
            headers = request.headers
            has_body = "transfer-encoding" in headers or headers.get("content-length", "0") != "0"
            if has_body and login[0] is not None:
                role, now = login[0]
                await authenticate_before_body(request, role, now=now)
            if has_body and not form and _is_json(headers.get("content-type")):
                # FastAPI's body reading then takes the parsed document as it is (Request.json
                # keeps it in ``_json``) instead of parsing the body again with json.loads.
                request._json = parse_json_body(await request.body())
            return await handler(request)

        return body_route


def _calls(dependant: Dependant) -> set[Any]:
    """Every dependency function of ``dependant``, at any depth."""
    found = {dependant.call}
    for sub in dependant.dependencies:
        found |= _calls(sub)
    return found


def _is_json(content_type: str | None) -> bool:
    """Whether FastAPI reads a body of ``content_type`` as JSON (application/json, ...+json)."""
    if not content_type:
        return False
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


def api_router(**kwargs: Any) -> APIRouter:
    """An :class:`~fastapi.APIRouter` whose routes are :class:`WorkerThreadRoute`."""
    return APIRouter(route_class=WorkerThreadRoute, **kwargs)
