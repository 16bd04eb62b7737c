"""Controller status, safety state, e-stop, fault reset, return to range and controller restart.

The e-stop is for any logged-in user, is never rate-limited and never waits on a lock of the
server: it is an ``async`` route whose login check reads the database inline (a reader never
waits in WAL mode or on PostgreSQL) and whose command goes out on a thread kept for e-stops
alone, so a full request thread pool cannot delay it. Every press does all it can, whatever
the controller's state (:meth:`server.station.monitor.StationMonitor.estop`): the server's e-stop
latches and withholds the heartbeat until an operator resets, ESTOP is written into the
station's mailbox if there is a segment (a stalled controller reads it at its first tick when
it runs again), and the press is audited (``controller.estop``, written on a thread of its own;
the answer waits for it at most 0.5 s). The answer lists what was done: 200 when the controller
acknowledged the ESTOP within 0.25 s, else 202 (latched, the stop under way: the controller
stalled, gone or not there yet) with the same body and ``detail`` in words.
The reset (``POST /status/reset-fault``) releases the latch first, then resets the controller.
The commands and their audit are the services' (:meth:`server.services.AppServices.estop`,
:meth:`~server.services.AppServices.controller_command`); the routes answer what they came to.
"""

from __future__ import annotations

import time
from typing import Any

from fastapi import HTTPException
from fastapi.responses import JSONResponse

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
from server.schemas.status import (
    CommandResult,
    ControllerStatus,
    DiskPublic,
    EstopPublic,
    ReasonBody,
    SafetyPublic,
    ServerStatus,
    StatusPublic,
    SupervisorPublic,
    TimingPublic,
)
from server.services import AppServices, CommandOutcome

__all__ = ["controller_status", "router"]

router = api_router(prefix="/status", tags=["status"], responses=responses(AUTH, UNAVAILABLE))


def _answer(outcome: CommandOutcome) -> CommandResult:
    """The answer to a controller command: 409 when refused, 503 when not answered."""
    if not outcome.accepted:
        raise HTTPException(status_code=503 if outcome.unanswered else 409, detail=outcome.reason)
    return CommandResult(accepted=True, reason=outcome.reason)


def _timing(t: Any) -> TimingPublic | None:
    return None if t is None else TimingPublic.model_validate(t)


def disk_status(services: AppServices) -> DiskPublic:
    """Free space of the data and recordings directories (statvfs: microseconds)."""
    from server.trials.disk import LOW_WATER_BYTES, OutcomeReserve, free_bytes
    from server.trials.manager import RECORDINGS_DIR

    data = services.settings.data_dir
    rec = data / RECORDINGS_DIR

    def free(path: Any) -> int | None:
        try:
            return free_bytes(path)
        except OSError:
            return None

    reserve = services.trials.reserve if services.trials is not None else OutcomeReserve(data)
    return DiskPublic(
        data_dir=str(data),
        data_free_bytes=free(data),
        recordings_dir=str(rec),
        recordings_free_bytes=free(rec),
        low_water_bytes=LOW_WATER_BYTES,
        outcome_reserve_held=reserve.held,
    )


def controller_status(services: AppServices) -> ControllerStatus:
    """The controller part of the status."""
    snap = services.station_snapshot()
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
        estop_latched_at=snap.estop_latched_at,
        estop_acknowledged=snap.estop_acknowledged,
        last_10s=_timing(snap.last_10s),
        since_start=_timing(snap.since_start),
        supervisor=None if sup is None else SupervisorPublic.model_validate(sup),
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
            disk=disk_status(services),
        ),
    )


@router.get("/safety", response_model=SafetyPublic, summary="The controller's safety state")
async def get_safety(services: ServicesDep, _: ViewerUser) -> SafetyPublic:
    snap = services.station_snapshot()
    connected = snap.attached and snap.alive
    return SafetyPublic(
        station=snap.station,
        connected=connected,
        state=snap.safety_state if connected else None,
        faults=list(snap.faults),
        latched_fault=snap.latched_fault,
        estop_active=snap.safety_state == "ESTOP",
    )


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


@router.post(
    "/estop",
    response_model=EstopPublic,
    responses={
        409: {
            "model": EstopPublic,
            "description": "No controller is configured on this server (the press is audited)",
        },
        202: {
            "model": EstopPublic,
            "description": "The e-stop is latched but the controller did not acknowledge the "
            "ESTOP (stalled, gone, or no segment): the body says what was done",
        },
    },
    summary="Emergency stop (any logged-in user; never rate-limited)",
)
async def estop(principal: CurrentPrincipalNow, services: ServicesDep) -> Any:
    pressed = await services.estop(principal.user)
    result, recorded = pressed.result, pressed.recorded
    body = EstopPublic(
        delivered=result.acknowledged,
        accepted=result.accepted,
        reason=result.reason,
        estop_written=result.written,
        heartbeat_withheld=result.heartbeat_withheld,
        press_recorded=recorded,
        controller_pid=result.controller_pid,
        controller_alive=result.controller_alive,
    )
    if result.acknowledged:
        return body
    body.detail = (
        f"e-stop not acknowledged ({result.reason}): ESTOP written to the mailbox: "
        f"{_yes(result.written)}; heartbeat withheld until the reset: "
        f"{_yes(result.heartbeat_withheld)}; press recorded: {_yes(recorded)}"
    )
    # 202: latched and under way (ESTOP in the mailbox, or sent when a controller appears; the
    # heartbeat withheld). 409 without a station monitor at all: only the audit row was done.
    code = 409 if not pressed.configured else 202
    return JSONResponse(status_code=code, content=body.model_dump(mode="json"))


@router.post(
    "/reset-fault",
    response_model=CommandResult,
    responses=CONFLICT,
    summary="Reset a latched fault (operator; audited)",
)
def reset_fault(
    body: ReasonBody, services: ServicesDep, session: SessionDep, user: OperatorUser
) -> CommandResult:
    """Release the server's e-stop latch if one is set (the heartbeat resumes; refused, 409,
    while the controller is not connected or has not acknowledged the ESTOP), then reset the
    controller's latched faults."""
    return _answer(services.reset_fault(session, user=user, reason=body.reason))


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
    return _answer(services.return_to_range(session, user=user, reason=body.reason))


@router.post(
    "/controller/restart",
    response_model=CommandResult,
    responses=CONFLICT,
    summary="Restart the supervised controller process (refused while armed or running)",
)
def restart_controller(
    body: ReasonBody, services: ServicesDep, session: SessionDep, user: OperatorUser
) -> CommandResult:
    return _answer(services.restart_controller(session, user=user, reason=body.reason))
