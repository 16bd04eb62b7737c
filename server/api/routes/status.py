"""Controller status, safety state, e-stop, fault reset, return to range and controller restart.

The e-stop is for any logged-in user, is never rate-limited and never waits on a lock of the
server: it is an ``async`` route whose login check reads the database inline (a reader never
waits in WAL mode or on PostgreSQL) and whose command goes out on a thread kept for e-stops
alone, so a full request thread pool cannot delay it. Its audit row is written after the
answer has been sent. An e-stop the controller does not acknowledge in 0.25 s answers 503, and
the server withholds its heartbeat for a second so that an armed or running controller trips on
its own (``HEARTBEAT_LOST``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from typing import Any

from fastapi import BackgroundTasks, HTTPException
from sqlalchemy.orm import Session

from controller.link import CommandKind, LinkError
from server import __version__
from server.api.deps import (
    CurrentPrincipalNow,
    OperatorUser,
    ServicesDep,
    SessionDep,
    ViewerUser,
)
from server.api.responses import AUTH, CONFLICT, UNAVAILABLE, responses
from server.api.routing import api_router
from server.db.models import User
from server.domain import audit
from server.schemas.status import (
    CommandResult,
    ControllerStatus,
    EstopPublic,
    ReasonBody,
    SafetyPublic,
    ServerStatus,
    StatusPublic,
    SupervisorPublic,
    TimingPublic,
)
from server.services import AppServices
from server.station import StationSnapshot

__all__ = ["controller_status", "router"]

logger = logging.getLogger(__name__)
router = api_router(prefix="/status", tags=["status"], responses=responses(AUTH, UNAVAILABLE))
_ESTOP_EXECUTOR = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="estop")


def _snapshot(services: AppServices) -> StationSnapshot:
    if services.monitor is None:
        return StationSnapshot(station=services.settings.station, attached=False, alive=False)
    return services.monitor.snapshot()


def _timing(t: Any) -> TimingPublic | None:
    return None if t is None else TimingPublic(**t.__dict__)


def controller_status(services: AppServices) -> ControllerStatus:
    """The controller part of the status."""
    snap = _snapshot(services)
    sup = services.supervisor.status() if services.supervisor is not None else None
    return ControllerStatus(
        station=snap.station,
        supervised=sup is not None,
        attached=snap.attached,
        alive=snap.alive,
        pid=snap.controller_pid,
        channels=len(snap.channels),
        tick=snap.tick,
        heartbeat_age_s=snap.heartbeat_age_s,
        safety_state=snap.safety_state,
        mode=snap.mode,
        faults=list(snap.faults),
        heartbeat_withheld=snap.heartbeat_withheld,
        last_10s=_timing(snap.last_10s),
        since_start=_timing(snap.since_start),
        supervisor=None
        if sup is None
        else SupervisorPublic(**{**sup.__dict__, "command": list(sup.command)}),
        error=snap.error,
    )


@router.get("", response_model=StatusPublic, summary="Controller health and timing, server facts")
async def get_status(services: ServicesDep, _: ViewerUser) -> StatusPublic:
    # On the loop, like the safety state: the monitor's snapshot never waits.
    return StatusPublic(
        controller=controller_status(services),
        server=ServerStatus(
            version=__version__,
            database=services.db.dialect,
            uptime_s=time.monotonic() - services.started_monotonic,
        ),
    )


@router.get("/safety", response_model=SafetyPublic, summary="The controller's safety state")
async def get_safety(services: ServicesDep, _: ViewerUser) -> SafetyPublic:
    snap = _snapshot(services)
    connected = snap.attached and snap.alive
    return SafetyPublic(
        station=snap.station,
        connected=connected,
        state=snap.safety_state if connected else None,
        faults=list(snap.faults),
        latched_fault=snap.latched_fault,
        estop_active=snap.safety_state == "ESTOP",
    )


def _audit_later(
    services: AppServices, user: User, action: str, after: dict[str, Any], reason: str | None
) -> None:
    try:
        with services.db.writer() as session:
            audit.append(
                session=session,
                key=services.audit_key,
                user=user,
                action=action,
                target_type="controller",
                target_id=services.settings.station,
                after=after,
                reason=reason,
            )
            session.commit()
    except Exception:
        logger.exception("could not audit %s", action)


@router.post(
    "/estop",
    response_model=EstopPublic,
    responses=CONFLICT,
    summary="Emergency stop (any logged-in user; never rate-limited)",
)
async def estop(
    principal: CurrentPrincipalNow, services: ServicesDep, background: BackgroundTasks
) -> EstopPublic:
    monitor = services.monitor
    if monitor is None:
        background.add_task(
            _audit_later, services, principal.user, "controller.estop", {"delivered": False}, None
        )
        raise HTTPException(status_code=409, detail="no controller is configured on this server")
    loop = asyncio.get_running_loop()
    result = await loop.run_in_executor(_ESTOP_EXECUTOR, monitor.estop)
    background.add_task(
        _audit_later,
        services,
        principal.user,
        "controller.estop",
        {
            "delivered": result.delivered,
            "accepted": result.accepted,
            "reason": result.reason,
            "heartbeat_withheld": result.heartbeat_withheld,
        },
        None,
    )
    if not result.delivered and not result.heartbeat_withheld:
        raise HTTPException(status_code=409, detail=f"e-stop not delivered: {result.reason}")
    if not result.delivered:
        extra = (
            "; the heartbeat is withheld so that the controller trips"
            if result.heartbeat_withheld
            else ""
        )
        raise HTTPException(
            status_code=503, detail=f"e-stop not acknowledged: {result.reason}{extra}"
        )
    return EstopPublic(delivered=True, accepted=result.accepted, reason=result.reason)


@router.post(
    "/reset-fault",
    response_model=CommandResult,
    responses=CONFLICT,
    summary="Reset a latched fault (operator; audited)",
)
def reset_fault(
    body: ReasonBody, services: ServicesDep, session: SessionDep, user: OperatorUser
) -> CommandResult:
    return _audited_command(
        services, session, user, CommandKind.RESET_FAULT, body.reason, "controller.reset_fault",
        "the reset",
    )  # fmt: skip


def _audited_command(
    services: AppServices,
    session: Session,
    user: User,
    kind: CommandKind,
    reason: str,
    action: str,
    what: str,
) -> CommandResult:
    """Send a payload-less safety command, audit it with the state before and the answer.

    409 when there is no controller, it is not connected, or it refuses (``what`` names the
    request in the refusal); 503 when it does not answer in 0.5 s.
    """
    snap = _snapshot(services)
    if services.monitor is None:
        raise HTTPException(status_code=409, detail="no controller is configured on this server")
    if not (snap.attached and snap.alive):
        raise HTTPException(status_code=409, detail="the controller is not connected")
    before = {"state": snap.safety_state, "faults": list(snap.faults)}
    try:
        ack = services.monitor.send(kind, (), timeout_s=0.5)
    except (LinkError, TimeoutError) as exc:
        raise HTTPException(
            status_code=503, detail=f"the controller did not answer: {exc}"
        ) from None
    audit.append(
        session=session,
        key=services.audit_key,
        user=user,
        action=action,
        target_type="controller",
        target_id=services.settings.station,
        before=before,
        after={"accepted": ack.accepted, "reason": ack.reason},
        reason=reason,
    )
    session.commit()
    if not ack.accepted:
        raise HTTPException(status_code=409, detail=f"the controller refused {what}: {ack.reason}")
    return CommandResult(accepted=True, reason=ack.reason)


@router.post(
    "/return-to-range",
    response_model=CommandResult,
    responses=CONFLICT,
    summary="Bring an arm that crept outside the patient range back inside (operator; audited)",
)
def return_to_range(
    body: ReasonBody, services: ServicesDep, session: SessionDep, user: OperatorUser
) -> CommandResult:
    """Power on and slew the joints that are outside the patient's range back inside it.

    For the arm that sank through the motors' leakage while the power was off (after a trip or
    a server crash): then neither a reset nor a power-on is granted. The controller accepts
    this only without power (OFF or FAULT), with the e-stop released, a fresh heartbeat and
    nothing else wrong. It resets what was latched, powers on, and moves each joint that is out
    at 0.1 rad/s to just inside the range, holding the others; a joint that goes further out,
    or a return that takes longer than 20 s, trips. Watch the patient while it moves; the
    e-stop stops it.
    """
    return _audited_command(
        services, session, user, CommandKind.RETURN_TO_RANGE, body.reason,
        "controller.return_to_range", "the return to range",
    )  # fmt: skip


@router.post(
    "/controller/restart",
    response_model=CommandResult,
    responses=CONFLICT,
    summary="Restart the supervised controller process (refused while armed or running)",
)
def restart_controller(
    body: ReasonBody, services: ServicesDep, session: SessionDep, user: OperatorUser
) -> CommandResult:
    from server.supervisor import RestartRefusedError

    sup = services.supervisor
    if sup is None:
        raise HTTPException(
            status_code=409, detail="this server does not supervise a controller (--no-controller)"
        )
    try:
        sup.restart()
    except RestartRefusedError as exc:
        raise HTTPException(status_code=409, detail=str(exc)) from None
    audit.append(
        session=session,
        key=services.audit_key,
        user=user,
        action="controller.restart",
        target_type="controller",
        target_id=services.settings.station,
        after={"pid": sup.status().pid},
        reason=body.reason,
    )
    session.commit()
    return CommandResult(accepted=True, reason="restarted")
