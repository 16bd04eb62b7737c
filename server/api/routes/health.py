"""``GET /api/v1/health``: no login; answers 200 once the server is ready to serve."""

from __future__ import annotations

from sqlalchemy import text

from server import __version__
from server.api.deps import ServicesDep
from server.api.responses import UNAVAILABLE
from server.api.routing import api_router
from server.schemas.status import HealthPublic

__all__ = ["router"]

router = api_router(tags=["health"])


@router.get("/health", response_model=HealthPublic, responses=UNAVAILABLE, summary="Ready to serve")
def health(services: ServicesDep) -> HealthPublic:
    with services.db.reader() as session:
        session.execute(text("SELECT 1"))
    return HealthPublic(status="ok", version=__version__)
