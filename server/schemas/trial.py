"""Trials on the wire: start one, follow its progress, abort it, read its outcome."""

from __future__ import annotations

import datetime as dt
import uuid
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from server.db.models import TrialStatus
from server.schemas.common import Reason

__all__ = [
    "DatabaseExportRequest",
    "ExportRequest",
    "TrialAbort",
    "TrialCreate",
    "TrialProgress",
    "TrialPublic",
    "TrialsPublic",
]


# On the wire: a string field with the words inline (a Literal of the members), as it always
# was, rather than a reference to a separate enum schema.
if TYPE_CHECKING:
    _WireStatus = TrialStatus
else:
    _WireStatus = Literal[tuple(TrialStatus)]


class TrialCreate(BaseModel):
    """Which protocol version to run in the session."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"protocol_id": "9b1d3c52-6f0e-4a8a-b7d4-2c9e5f1a7b30"}]},
    )

    protocol_id: uuid.UUID


class TrialAbort(BaseModel):
    """Why the operator stops the trial (stored with it)."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"reason": "patient asked to stop"}]}
    )

    reason: Reason = "stopped by the operator"


class ExportRequest(BaseModel):
    """Options of a session export."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"csv": False}, {"csv": True}]}
    )

    csv: bool = Field(default=False, description="add a CSV of the full-rate data per trial")


class DatabaseExportRequest(BaseModel):
    """Which patients to export (by code); none: the whole database."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"patient_codes": ["LMP-0042"]}, {"patient_codes": []}]},
    )

    patient_codes: list[Annotated[str, StringConstraints(min_length=1, max_length=32)]] = Field(
        default_factory=list, max_length=1000
    )


class TrialProgress(BaseModel):
    """Where a trial is."""

    trial_id: str
    status: _WireStatus
    percent: float
    samples_played: int
    n_samples: int
    time_left_s: float
    current_block: str | None
    safety_state: str
    reason: str


class TrialPublic(BaseModel):
    """A trial, its outcome and its recording."""

    id: str
    session_id: str
    protocol_id: str
    protocol_name: str
    protocol_version: int
    run: int
    status: _WireStatus
    reason: str
    faults: list[str]
    trip: dict[str, Any] | None
    started_by: str
    started_at: dt.datetime
    ended_at: dt.datetime | None
    mode: str
    seed: int
    n_samples: int
    duration_s: float
    samples_played: int | None
    samples_recorded: int | None
    lost_samples: int | None = Field(
        description="samples played but not recorded: 0 in a normal run; None if unknown"
    )
    recording_complete: bool
    recording_sha256: str | None
    recording_bytes: int | None
    events: list[dict[str, Any]]
    #: The station that ran it and its server's id at the time (None: recorded before
    #: stations were; docs/stations.md).
    station: str | None = None
    server_id: str | None = None


class TrialsPublic(BaseModel):
    """A session's trials, oldest first."""

    data: list[TrialPublic]
    count: int
    next_cursor: str | None = Field(
        default=None,
        description="pass as ?cursor= for the next page (keyset pagination); null on the last",
    )
