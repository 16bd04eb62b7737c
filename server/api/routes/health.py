"""``GET /api/v1/health`` and ``GET /api/v1/health/ready``: no login.

``/health`` is liveness: 200 once the server serves and its database answers, the controller
aside. ``/health/ready`` is readiness, what a script waits on before a session: 200 once the
station monitor is attached to a live controller (or at once with ``--no-controller``, where
there is none to wait for), 503 with what it waits for until then, and again whenever the
controller is gone. It is the condition a session's readiness calls "controller connected".
"""

from __future__ import annotations

from fastapi import Response
from sqlalchemy import text
from sqlalchemy.exc import OperationalError

from server import __version__
from server.api.deps import ServicesDep
from server.api.responses import UNAVAILABLE
from server.api.routing import api_router
from server.core.errors import UnavailableError
from server.schemas.status import HealthPublic, ReadinessPublic
from server.services import AppServices

__all__ = ["readiness", "router"]

router = api_router(tags=["health"])


@router.get(
    "/health", response_model=HealthPublic, responses=UNAVAILABLE, summary="Server up (liveness)"
)
def health(services: ServicesDep) -> HealthPublic:
    with services.db.reader() as session:
        session.execute(text("SELECT 1"))
    return HealthPublic(status="ok", version=__version__)


def readiness(services: AppServices) -> ReadinessPublic:
    """The controller side of readiness, from the monitor's snapshot and the supervisor's view
    (no database read, never waits)."""
    station = services.settings.station
    snap = services.monitor.snapshot() if services.monitor is not None else None
    if snap is not None and snap.attached and snap.alive:
        return ReadinessPublic(
            status="ready",
            version=__version__,
            station=station,
            controller="attached",
            controller_pid=snap.controller_pid,
        )
    if services.supervisor is None:  # --no-controller (or no monitor): nothing to wait for
        return ReadinessPublic(
            status="ready", version=__version__, station=station, controller="none configured"
        )
    sup = services.supervisor.status()
    if not sup.running:
        if sup.auto_restart_blocked is not None:
            detail = sup.auto_restart_blocked
        elif sup.exit_code is not None:
            log = services.settings.data_dir / "controller.log"
            detail = f"the controller exited with code {sup.exit_code}; its output is in {log}"
        else:
            detail = "the controller process is not running"
        return ReadinessPublic(
            status="not ready",
            version=__version__,
            station=station,
            controller="not running",
            detail=detail,
        )
    if snap is not None and snap.attached:
        return ReadinessPublic(
            status="starting",
            version=__version__,
            station=station,
            controller="not alive",
            controller_pid=snap.controller_pid,
            detail=f"the controller (pid {snap.controller_pid}) is attached but its loop does "
            "not beat: still starting (it makes the link first), or stalled",
        )
    return ReadinessPublic(
        status="starting",
        version=__version__,
        station=station,
        controller="not attached",
        controller_pid=sup.pid,
        detail=f"the controller process (pid {sup.pid}) runs but has not attached to station "
        f"{station!r} yet",
    )


@router.get(
    "/health/ready",
    response_model=ReadinessPublic,
    responses={
        503: {
            "model": ReadinessPublic,
            "description": "Not ready: the controller is not attached and alive yet (or no "
            "longer), or the database does not answer; `detail` says which",
        }
    },
    summary="Ready for a session (readiness)",
)
def ready(services: ServicesDep, response: Response) -> ReadinessPublic:
    answer = readiness(services)
    try:
        with services.db.reader() as session:
            session.execute(text("SELECT 1"))
    except (OperationalError, UnavailableError) as exc:
        cause = exc.message if isinstance(exc, UnavailableError) else "busy or unavailable"
        answer = answer.model_copy(
            update={"status": "not ready", "detail": f"the database does not answer ({cause})"}
        )
    if answer.status != "ready":
        response.status_code = 503
        response.headers["Retry-After"] = "1"
    return answer
