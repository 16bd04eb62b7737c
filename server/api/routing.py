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

Every router of ``/api/v1`` is made with :func:`api_router`.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from fastapi import APIRouter
from fastapi.routing import APIRoute
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from server.db.engine import READS_NEVER_WAIT

__all__ = [
    "LOOP_PAGE_MAX",
    "WorkerThreadRoute",
    "api_router",
    "light_read",
    "on_worker_thread",
    "runs_on_loop",
]

LOOP_PAGE_MAX = 100  # rows a light read may page through on the loop (the routes' default pages)
_LIGHT = "__limpact_light_read__"

F = TypeVar("F", bound=Callable[..., Any])


def light_read(func: F) -> F:
    """Mark a plain endpoint as a light read: it only reads the database, a few small queries
    (one object, or a page whose size is its ``limit`` parameter), and calls nothing that
    waits. It then runs on the event loop when :func:`runs_on_loop` says so."""
    setattr(func, _LIGHT, True)
    return func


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
    light = getattr(func, _LIGHT, False)

    @functools.wraps(func)
    async def endpoint(**kwargs: Any) -> Any:
        if light and runs_on_loop(func, kwargs):
            return func(**kwargs)
        return await run_in_threadpool(func, **kwargs)

    return endpoint


class WorkerThreadRoute(APIRoute):
    """An API route whose plain endpoint runs on a worker thread (or, a light read, on the loop),
    its response on the loop."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, on_worker_thread(endpoint), **kwargs)


def api_router(**kwargs: Any) -> APIRouter:
    """An :class:`~fastapi.APIRouter` whose routes are :class:`WorkerThreadRoute`."""
    return APIRouter(route_class=WorkerThreadRoute, **kwargs)
