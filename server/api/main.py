"""The ``/api/v1`` router: every entity's routes."""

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

__all__ = ["api_router"]

api_router = APIRouter()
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
):
    api_router.include_router(module.router)
