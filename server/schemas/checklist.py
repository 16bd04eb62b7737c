"""Don/doff checklists on the wire."""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict

from server.db.models import StepStatus
from server.schemas.common import Reason, Text

# On the wire: the words inline (a Literal of the members), as before, not a separate schema.
if TYPE_CHECKING:
    _WireStepStatus = StepStatus
else:
    _WireStepStatus = Literal[tuple(StepStatus)]

__all__ = [
    "ChecklistCreate",
    "ChecklistPublic",
    "ChecklistsPublic",
    "StepConfirm",
    "StepPublic",
    "StepSkip",
    "TemplatePublic",
    "TemplateStepPublic",
]


class ChecklistCreate(BaseModel):
    """Start a don or doff checklist."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"kind": "don"}]}
    )
    kind: Literal["don", "doff"]


class StepConfirm(BaseModel):
    """Confirm the next step (optionally with a note)."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [{"note": "Brace size 100 mm"}]}
    )
    note: Text | None = None


class StepSkip(BaseModel):
    """Skip a step (clinician or admin): the reason is audited."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"reason": "Beacon broken; second operator watches."}]},
    )
    reason: Reason


class StepPublic(BaseModel):
    """One step and who did it when."""

    position: int
    key: str
    title: str
    safety: bool
    status: _WireStepStatus
    done_at: dt.datetime | None
    done_by: str | None
    note: str | None
    skip_reason: str | None
    elapsed_s: float | None


class ChecklistPublic(BaseModel):
    """A checklist with its steps and times (``duration_s`` once complete)."""

    id: str
    session_id: str
    kind: Literal["don", "doff"]
    template_version: str
    started_at: dt.datetime
    started_by: str
    completed_at: dt.datetime | None
    complete: bool
    next_step: str | None
    duration_s: float | None
    paper_don_time_s: float
    steps: list[StepPublic]


class ChecklistsPublic(BaseModel):
    """The checklists of a session."""

    data: list[ChecklistPublic]
    count: int


class TemplateStepPublic(BaseModel):
    """One step of a template."""

    model_config = ConfigDict(from_attributes=True)

    key: str
    title: str
    safety: bool


class TemplatePublic(BaseModel):
    """A checklist template."""

    model_config = ConfigDict(from_attributes=True)

    kind: Literal["don", "doff"]
    version: str
    steps: list[TemplateStepPublic]
