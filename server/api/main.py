"""The routers of ``/api/v1``, one per entity, in the order the app includes them.

The app includes each of them directly under ``/api/v1`` (server/main.py), not through a router
of routers: FastAPI matches an included router lazily, level by level, on every request, and
each level of nesting cost about 0.1 ms per request here.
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
    sessions,
    status,
    trials,
    users,
)

__all__ = ["API_PREFIX", "api_routers"]

API_PREFIX = "/api/v1"

api_routers: tuple[APIRouter, ...] = tuple(
    module.router
    for module in (
        health,
        auth,
        users,
        patients,
        sessions,
        fit,
        checklists,
        protocols,
        trials,
        status,
        audit,
    )
)
