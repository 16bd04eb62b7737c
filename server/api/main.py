"""The routers of ``/api/v1``, one per entity, in the order the app includes them.

The app includes each of them directly under ``/api/v1`` (server/app.py), not through a router
of routers: FastAPI matches an included router lazily, level by level, on every request, and
each level of nesting cost about 0.1 ms per request here. It tries the routers in this order and
every route of a router before the next, so the routers polled most come first: the status (the
dashboard, the scripts waiting on the controller), the sessions and what hangs off them, the
patients. No path of one router can be taken by a route of another (a test checks it), so the
order decides only the cost: 10 % of the Python calls of the benchmark's read mix against the
order of the entities.
"""

from __future__ import annotations

from fastapi import APIRouter

from server.api.routes import (
    audit,
    auth,
    checklists,
    fit,
    health,
    patients,
    protocols,
    results,
    sessions,
    stations,
    status,
    stream,
    trials,
    users,
    viewer,
)

__all__ = ["API_PREFIX", "api_routers"]

API_PREFIX = "/api/v1"

api_routers: tuple[APIRouter, ...] = tuple(
    module.router
    for module in (
        status,
        sessions,
        patients,
        fit,
        trials,
        results,
        checklists,
        auth,
        health,
        protocols,
        audit,
        users,
        stream,
        viewer,
        stations,
    )
)
