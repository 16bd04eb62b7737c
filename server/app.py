"""The app factory: ``create_app(settings)`` builds the FastAPI app of one server process.

The database is opened and migrated (``alembic upgrade head``) when the app is built, so the
app serves even where the ASGI lifespan does not run (schemathesis in-process). The lifespan
starts and stops the controller side: the station monitor (heartbeat, telemetry figures) and,
unless told not to, the supervised controller child process and the 3D view's viser process
(server/console/viewer.py). It also anchors the audit chain
(server/domain/anchor.py) at start and stop and every ``audit_anchor_interval_s`` between.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import sys
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager

from fastapi import FastAPI

from server import __version__
from server.api.allow import AllowHeaderMiddleware
from server.api.deps import CloseSessionsMiddleware, annotate_roles
from server.api.errors import install_error_handlers
from server.api.limits import BodyLimitMiddleware
from server.api.main import API_PREFIX, api_routers
from server.api.security_headers import SecurityHeadersMiddleware
from server.console.static import install_console
from server.console.viewer import ViewerProcess, install_viewer
from server.core.config import Settings
from server.services import AppServices, build_services, default_controller_command

__all__ = ["build_services", "create_app", "default_controller_command"]

logger = logging.getLogger(__name__)


def _keep_off_the_controllers_cpu() -> None:
    """Move the server's event loop (and the worker threads it starts later) off the last CPU,
    where the controller pins itself (controller/rt/pacing.py takes the last allowed CPU).

    Called after the controller has been spawned, so that the child keeps the full CPU set.
    """
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:
            os.sched_setaffinity(0, set(cpus[:-1]))
            logger.info(
                "server threads on CPUs %s; CPU %d left to the controller", cpus[:-1], cpus[-1]
            )
    except (AttributeError, OSError) as exc:  # not Linux, or not allowed
        logger.info("could not set the server's CPU affinity: %s", exc)


async def _anchor_periodically(svc: AppServices) -> None:
    """Anchor the audit chain every ``audit_anchor_interval_s`` (default daily) while the server
    runs, on a worker thread (a database read and a file append with fsync)."""
    while True:
        await asyncio.sleep(svc.settings.audit_anchor_interval_s)
        await asyncio.to_thread(svc.anchor_audit, "interval")


def create_app(
    settings: Settings | None = None,
    *,
    services: AppServices | None = None,
    migrate: bool = True,
    monitor: bool = True,
    controller_command: Sequence[str] | None = None,
) -> FastAPI:
    """Build the app.

    Parameters
    ----------
    settings
        Configuration (default: from the environment).
    services
        Ready-made services (tests); otherwise built from ``settings``.
    migrate
        Apply the migrations now (default True).
    monitor
        Attach to the station's shared-memory link when it appears (default True).
    controller_command
        Start and supervise this controller process (None: do not start one,
        ``limpact serve --no-controller``).
    """
    if services is None:
        services = build_services(
            settings or Settings(),
            migrate=migrate,
            monitor=monitor,
            controller_command=controller_command,
        )
    svc = services

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if svc.monitor is not None:
            svc.monitor.start()
        if svc.supervisor is not None:
            svc.supervisor.start()
            _keep_off_the_controllers_cpu()
        if app.state.viewer is not None and svc.monitor is not None:  # docs/viewer.md
            app.state.viewer.start()
        if svc.trials is not None:
            svc.dry_runner.warm()  # after the affinity: the worker keeps off the controller too
        svc.anchor_audit("server.start")  # the audit head, outside the database
        anchoring = asyncio.create_task(_anchor_periodically(svc))
        # Everything imported and built so far (~260k objects: FastAPI, SQLAlchemy, pinocchio,
        # numba) lives as long as the process. Out of the collector's sight, a full collection
        # takes microseconds instead of ~50 ms, a pause that would hold up the station
        # monitor's heartbeat (the controller's watchdog allows 100 ms).
        gc.freeze()
        # Hand the interpreter lock over every 2 ms (default 5): the heartbeat thread, raised
        # in priority, then waits at most that long behind a busy request.
        sys.setswitchinterval(0.002)
        try:
            yield
        finally:
            anchoring.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await anchoring
            if svc.trials is not None:
                svc.trials.shutdown()
            svc.dry_runner.close()
            if app.state.viewer is not None:
                app.state.viewer.stop()
            if svc.supervisor is not None:
                svc.supervisor.stop()
            if svc.monitor is not None:
                svc.monitor.stop()
            svc.anchor_audit("server.stop")  # after the last rows a stopping server writes
            if svc.server_lock is not None:
                os.close(svc.server_lock)  # releases the data directory for the next server
                svc.server_lock = None

    app = FastAPI(
        title="LIMPACT server",
        version=__version__,
        summary="Clinical record and operator API of the LIMPACT exoskeleton",
        lifespan=lifespan,
        # No OpenTelemetry middleware: it costs per request and nothing here collects it.
        telemetry={"tracing": False, "metrics": False, "logs": False, "operation_spans": False},
    )
    app.state.services = svc
    # The 3D view (settings.viewer): its scene always, its process while the lifespan runs.
    app.state.viewer = ViewerProcess(svc) if svc.settings.viewer else None
    install_error_handlers(app)
    for router in api_routers:
        app.include_router(router, prefix=API_PREFIX)
    annotate_roles(app)
    install_viewer(app)
    install_console(app, svc.settings.web_dir)
    app.add_middleware(BodyLimitMiddleware)  # 413/408 before a body is parsed (limits.py)
    app.add_middleware(CloseSessionsMiddleware)
    app.add_middleware(AllowHeaderMiddleware, openapi=app.openapi)
    # Outermost of ours: every answer gets the headers, 405s and 401s included.
    app.add_middleware(SecurityHeadersMiddleware, frame_src=svc.settings.csp_frame_src)
    return app
