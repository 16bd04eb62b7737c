"""Routes whose blocking work takes one worker-thread hop per request, not two.

FastAPI runs a plain ``def`` endpoint on a worker thread, and then, because the endpoint was
not a coroutine, validates its return value against the response model on a worker thread
again: two hops through the thread pool per request, each a wake-up of another thread and a
hand-over of the interpreter lock (~0.2 ms apiece on this machine, a tenth of a light read).

:class:`WorkerThreadRoute` wraps a plain endpoint in a coroutine that awaits it on a worker
thread. The database work stays off the event loop, as before; the response (a Pydantic model
the endpoint has already built, never an ORM object) is validated and serialised on the loop.
The signature FastAPI reads is the plain function's (``functools.wraps``), so dependencies,
parameters, the OpenAPI document and the role annotations are unchanged.

Every router of ``/api/v1`` is made with :func:`api_router`.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

__all__ = ["WorkerThreadRoute", "api_router", "on_worker_thread"]


def on_worker_thread(func: Callable[..., Any]) -> Callable[..., Any]:
    """A coroutine function that runs ``func`` on a worker thread (``func`` if already async)."""
    if inspect.iscoroutinefunction(func):
        return func

    @functools.wraps(func)
    async def endpoint(**kwargs: Any) -> Any:
        return await run_in_threadpool(func, **kwargs)

    return endpoint


class WorkerThreadRoute(APIRoute):
    """An API route whose plain endpoint runs on a worker thread, its response on the loop."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        super().__init__(path, on_worker_thread(endpoint), **kwargs)


def api_router(**kwargs: Any) -> APIRouter:
    """An :class:`~fastapi.APIRouter` whose routes are :class:`WorkerThreadRoute`."""
    return APIRouter(route_class=WorkerThreadRoute, **kwargs)
