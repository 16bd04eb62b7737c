"""Controller and server status on the wire."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict

from server.schemas.common import Reason

__all__ = [
    "CommandResult",
    "ControllerStatus",
    "DiskPublic",
    "EstopPublic",
    "HealthPublic",
    "ReadinessPublic",
    "ReasonBody",
    "SafetyPublic",
    "ServerStatus",
    "StatusPublic",
    "SupervisorPublic",
    "TimingPublic",
]


class TimingPublic(BaseModel):
    """Tick timing over a span (lateness in microseconds; ``since`` says from when)."""

    model_config = ConfigDict(from_attributes=True)

    samples: int
    missed: int | None
    missed_rate: float | None
    late_p50_us: float | None
    late_p99_us: float | None
    late_max_us: float | None
    lost_samples: int
    since: str
    compute_p50_us: float | None = None
    compute_p99_us: float | None = None
    compute_max_us: float | None = None


class SupervisorPublic(BaseModel):
    """The controller child process as the supervisor sees it."""

    model_config = ConfigDict(from_attributes=True)

    command: list[str]
    running: bool
    pid: int | None
    started_at: dt.datetime | None
    exit_code: int | None
    died_at: dt.datetime | None
    died_in_state: str | None
    restarts: int
    auto_restart_blocked: str | None


class ControllerStatus(BaseModel):
    """The controller's health: state, mode, faults, tick, timing, heartbeat."""

    station: str
    supervised: bool
    attached: bool
    alive: bool
    pid: int | None
    channels: int
    tick: int | None
    heartbeat_age_s: float | None
    safety_state: str | None
    mode: str | None
    faults: list[str]
    heartbeat_withheld: bool
    estop_latched_at: dt.datetime | None = None
    estop_acknowledged: bool = False
    last_10s: TimingPublic | None
    since_start: TimingPublic | None
    supervisor: SupervisorPublic | None
    error: str | None


class DiskPublic(BaseModel):
    """Free space where trials write (bytes; None when the directory cannot be read)."""

    data_dir: str
    data_free_bytes: int | None
    recordings_dir: str
    recordings_free_bytes: int | None
    low_water_bytes: int  # a running trial is stopped below this on either disk
    outcome_reserve_held: bool  # the data disk's space kept for outcomes (server/trials/disk.py)


class ServerStatus(BaseModel):
    """The server process."""

    version: str
    database: str
    uptime_s: float
    disk: DiskPublic


class StatusPublic(BaseModel):
    """``GET /api/v1/status``."""

    controller: ControllerStatus
    server: ServerStatus


class SafetyPublic(BaseModel):
    """The safety state only."""

    station: str
    connected: bool
    state: str | None
    faults: list[str]
    latched_fault: bool
    estop_active: bool


class EstopPublic(BaseModel):
    """What an e-stop press did (200: the controller acknowledged it; 202: latched, not yet
    acknowledged, and ``detail`` says what was done)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "delivered": False,
                    "accepted": False,
                    "reason": "the controller did not acknowledge within 0.25 s; ESTOP waits "
                    "in its mailbox for its next tick",
                    "estop_written": True,
                    "heartbeat_withheld": True,
                    "press_recorded": True,
                    "controller_pid": 4242,
                    "controller_alive": False,
                    "detail": "e-stop not acknowledged: ESTOP written to the mailbox: yes; "
                    "heartbeat withheld until the reset: yes; press recorded: yes",
                }
            ]
        }
    )
    #: The controller acknowledged the ESTOP (it is in ESTOP).
    delivered: bool
    accepted: bool
    reason: str
    #: ESTOP is in the mailbox of the station's segment (a stalled controller reads it first
    #: thing when it runs again).
    estop_written: bool = False
    #: The server withholds its heartbeat until the reset (an ARMED or RUNNING controller
    #: trips HEARTBEAT_LOST).
    heartbeat_withheld: bool = False
    #: The press is in the audit trail (``controller.estop``) by the time of the answer.
    press_recorded: bool = False
    controller_pid: int | None = None
    #: Whether the controller's beat was fresh at the press.
    controller_alive: bool = False
    #: With 202 (or 409): what was done, in words.
    detail: str | None = None


class ReasonBody(BaseModel):
    """Why (audited)."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"reason": "Sensor glitch checked; cable reseated."}]},
    )
    reason: Reason


class CommandResult(BaseModel):
    """What the controller (or supervisor) answered."""

    accepted: bool
    reason: str


class HealthPublic(BaseModel):
    """``GET /api/v1/health``: the server is up and its database answers (liveness)."""

    status: str
    version: str


class ReadinessPublic(BaseModel):
    """``GET /api/v1/health/ready``: whether the console is ready for a session (200) or not
    yet (503), and what it waits for."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "status": "starting",
                    "version": "0.1.0",
                    "station": "default",
                    "controller": "not attached",
                    "controller_pid": 4242,
                    "detail": "the controller process (pid 4242) runs but has not attached yet",
                }
            ]
        }
    )

    #: ``ready``; ``starting`` while the controller process runs but is not attached and alive;
    #: ``not ready`` when no controller process runs (it exited, or may not be started) or the
    #: database does not answer.
    status: str
    version: str
    station: str
    #: ``attached`` (a live controller), ``none configured`` (``--no-controller``),
    #: ``not attached``, ``not alive`` (attached, its loop not beating yet, or stalled) or
    #: ``not running``.
    controller: str
    controller_pid: int | None = None
    #: What readiness waits for, in a sentence (None when ready).
    detail: str | None = None
