"""Clinical sessions, their events and readiness on the wire."""

from __future__ import annotations

import datetime as dt
import uuid
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic.json_schema import SkipJsonSchema

from server.db.models import SessionStatus
from server.schemas.common import NoNullUpdate, Text

# On the wire: the words inline (a Literal of the members), as before, not a separate schema.
if TYPE_CHECKING:
    _WireSessionStatus = SessionStatus
else:
    _WireSessionStatus = Literal[tuple(SessionStatus)]

__all__ = [
    "EventCreate",
    "EventPublic",
    "EventsPublic",
    "Readiness",
    "SessionClose",
    "SessionCreate",
    "SessionPublic",
    "SessionUpdate",
    "SessionsPublic",
]


class SessionCreate(BaseModel):
    """Open a session for a patient; the operator is the user who opens it."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {
                    "patient_id": "5f0c7a0e-8c1d-4f43-9d0e-2b1f7d3c9a11",
                    "notes": "Elbow stretch reflexes",
                }
            ]
        },
    )
    patient_id: Annotated[uuid.UUID, Field(strict=False)]
    notes: Text = ""


class SessionUpdate(NoNullUpdate):
    """Change a session's notes or hand it to another operator."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"notes": "Patient tired after block 3."}]},
    )
    notes: Text | SkipJsonSchema[None] = None
    operator_id: Annotated[uuid.UUID, Field(strict=False)] | SkipJsonSchema[None] = None


class SessionClose(BaseModel):
    """Close a session; without a complete doff checklist a reason is required."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"reason": "Doffed in an emergency."}]},
    )
    reason: Text | SkipJsonSchema[None] = None


class Readiness(BaseModel):
    """Whether trials may start, and what blocks them."""

    fit_recorded: bool
    don_complete: bool
    controller_connected: bool
    no_latched_fault: bool
    ready: bool
    blocking: list[str]
    #: The station whose controller was read (the session's), and from where: ``live`` (this
    #: server's own monitor), ``station_row`` (the station's row, written by its own server
    #: within the last few seconds) or ``unknown`` (its server is offline: not ready).
    station: str | None = None
    controller_source: Literal["live", "station_row", "unknown"] = "live"


class SessionPublic(BaseModel):
    """A session as the API shows it; ``state`` is ``closed``, ``ready`` or what blocks."""

    id: str
    patient_id: str
    patient_code: str
    operator_id: str
    operator_username: str
    station: str
    status: _WireSessionStatus
    state: str
    readiness: Readiness
    notes: str
    created_at: dt.datetime
    updated_at: dt.datetime
    closed_at: dt.datetime | None


class SessionsPublic(BaseModel):
    """A page of sessions."""

    data: list[SessionPublic]
    count: int = Field(
        description="how many match in all; -1 on a cursor page (not counted again: the first "
        "page has it)"
    )
    next_cursor: str | None = Field(
        default=None,
        description="pass as ?cursor= for the next page (keyset pagination); null on the last",
    )


class EventCreate(BaseModel):
    """A note added to a session's event log."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [{"kind": "note", "text": "Patient reports shoulder discomfort."}]
        },
    )
    kind: Literal["note"] = "note"
    text: Text = Field(min_length=1)


class EventPublic(BaseModel):
    """Something that happened in a session."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    ts: dt.datetime
    kind: str
    user_id: str | None
    detail: dict[str, Any]


class EventsPublic(BaseModel):
    """A page of session events (oldest first)."""

    data: list[EventPublic]
    count: int
