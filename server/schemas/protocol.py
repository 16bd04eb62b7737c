"""Perturbation protocols on the wire: blocks in the units people type (deg, deg/s, N m, s, Hz).

The controller works in SI (:mod:`controller.protocols.protocol`); :mod:`server.domain.protocols`
converts. Field bounds here are only wide sanity bounds (a JSON type, no absurd sizes): the
device's and the patient's limits are checked by the protocol validation, which reports every
problem at once with its field path, value and allowed range (422).
"""

from __future__ import annotations

import datetime as dt
import math
import uuid
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, StringConstraints

from server.schemas.common import NO_CONTROL_CHARS, Text, in_words

__all__ = [
    "BlockIn",
    "DryRunJoint",
    "DryRunPublic",
    "DryRunRequest",
    "ProtocolBody",
    "ProtocolPreviewJoint",
    "ProtocolPreviewPublic",
    "ProtocolProblem",
    "ProtocolPublic",
    "ProtocolsPublic",
    "ValidationPublic",
]

BlockKind = Literal[
    "torque_prbs",
    "torque_multisine",
    "ramp_and_hold",
    "cycloid",
    "zero_impedance",
    "hold",
    "rest",
]
ProtocolName = Annotated[
    str,
    StringConstraints(
        min_length=1,
        max_length=100,
        pattern=in_words(
            r"^[A-Za-z0-9][A-Za-z0-9 _.()-]*$",
            "letters A-Z or a-z, digits, spaces, '.', '_', '-', '(' or ')', "
            "starting with a letter or digit",
        ),
    ),
]
Label = Annotated[str, StringConstraints(max_length=100, pattern=NO_CONTROL_CHARS)]
JointRef = int | Annotated[str, StringConstraints(max_length=8)]
_BIG = 1e6  # sanity bound of numeric fields; the real limits come from the validation


class BlockIn(BaseModel):
    """One block. Which fields matter depends on ``kind`` (see docs/protocols.md):

    * torque_prbs: joints, amplitude_nm (the +/- level), prbs_bits, bit_period_s, periods;
    * torque_multisine: joints, amplitude_nm (peak), f_min_hz, f_max_hz, period_s, phase,
      periods;
    * ramp_and_hold: joints, amplitude_deg (from the start pose), velocity_deg_s, hold_s,
      return_to_start;
    * cycloid: joints, amplitude_deg, period_s (the ramp's), hold_s, return_to_start;
    * zero_impedance (torque protocols), hold (position protocols), rest: duration_s;
    * every block: repetitions, fade_in_s / fade_out_s (torque signals), rest_after_s, label.
    """

    model_config = ConfigDict(
        extra="forbid",
        strict=True,  # no booleans for numbers, no strings for booleans
        json_schema_extra={
            "examples": [
                {
                    "kind": "torque_prbs",
                    "joints": ["q4"],
                    "amplitude_nm": 4.0,
                    "prbs_bits": 10,
                    "bit_period_s": 0.005,
                    "periods": 2,
                    "fade_in_s": 0.5,
                    "fade_out_s": 0.5,
                    "rest_after_s": 2.0,
                }
            ]
        },
    )

    kind: BlockKind
    joints: list[JointRef] = Field(
        default_factory=list, max_length=8, description="q1-q4 (or 1-4); not for rest/hold"
    )
    amplitude_nm: float | None = Field(
        default=None, ge=-_BIG, le=_BIG, description="torque blocks: amplitude, N m"
    )
    amplitude_deg: float | None = Field(
        default=None, ge=-_BIG, le=_BIG, description="position blocks: excursion from the start"
    )
    velocity_deg_s: float | None = Field(
        default=None, ge=-_BIG, le=_BIG, description="ramp_and_hold: ramp velocity, deg/s"
    )
    duration_s: float = Field(default=0.0, ge=-_BIG, le=_BIG)
    prbs_bits: int = Field(default=10, ge=-1000, le=1000)
    bit_period_s: float = Field(default=0.001, ge=-_BIG, le=_BIG)
    periods: int = Field(default=1, ge=-100_000, le=100_000)
    f_min_hz: float = Field(default=0.2, ge=-_BIG, le=_BIG)
    f_max_hz: float = Field(default=20.0, ge=-_BIG, le=_BIG)
    period_s: float = Field(default=1.0, ge=-_BIG, le=_BIG)
    phase: Literal["schroeder", "random"] = "schroeder"
    hold_s: float = Field(default=1.0, ge=-_BIG, le=_BIG)
    return_to_start: bool = True
    repetitions: int = Field(default=1, ge=-100_000, le=100_000)
    fade_in_s: float = Field(default=0.0, ge=-_BIG, le=_BIG)
    fade_out_s: float = Field(default=0.0, ge=-_BIG, le=_BIG)
    rest_after_s: float = Field(default=0.0, ge=-_BIG, le=_BIG)
    label: Label = ""


_EXAMPLE_BODY: dict[str, Any] = {
    "name": "elbow PRBS 4 Nm",
    "description": "torque PRBS on the elbow for joint impedance",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q4"],
            "amplitude_nm": 4.0,
            "prbs_bits": 10,
            "bit_period_s": 0.005,
            "periods": 2,
            "fade_in_s": 0.5,
            "fade_out_s": 0.5,
            "rest_after_s": 2.0,
            "repetitions": 2,
        }
    ],
    "randomize_order": False,
    "seed": 7,
}


class ProtocolBody(BaseModel):
    """A protocol as written: a name, blocks, the start pose (position protocols), the order."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [_EXAMPLE_BODY]}
    )

    name: ProtocolName
    description: Text = ""
    blocks: list[BlockIn] = Field(min_length=1, max_length=200)
    start_pose_deg: list[float] = Field(
        default=[20.0, 20.0, 0.0, 80.0],
        min_length=4,
        max_length=4,
        description="q1-q4 at the start of a position protocol, deg",
    )
    randomize_order: bool = False
    seed: int = Field(default=0, ge=-(2**31), le=2**31 - 1)


class ProtocolPublic(BaseModel):
    """One stored protocol version."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    name: str
    version: int
    description: str
    kind: Literal["torque", "position"]
    duration_s: float
    builtin: bool
    locked: bool = Field(description="it has been run: it never changes; edits make a new version")
    created_at: dt.datetime
    created_by: str | None
    body: ProtocolBody


class ProtocolsPublic(BaseModel):
    """A page of protocols."""

    data: list[ProtocolPublic]
    count: int


# The server's one type for a problem of a protocol, in the request's terms: ``field`` is the
# dotted path in the body (``blocks.0.amplitude_deg``), ``value`` the value as typed, ``allowed``
# what is allowed in the field's unit, ``message`` one line for the user.
# :func:`server.domain.protocols.translate` makes it from the controller's
# :class:`controller.protocols.protocol.Problem` (SI paths and units); a 422 lists it
# (:class:`server.core.errors.ProblemsError`), a refused trial's event stores it (``as_dict``).
# (The docstring is the OpenAPI description: it stays as it was.)
class ProtocolProblem(BaseModel):
    """One problem: the field path, the given value, what is allowed."""

    model_config = ConfigDict(frozen=True)

    field: str
    value: Any
    allowed: str
    message: str

    def as_dict(self) -> dict[str, Any]:
        """The problem as JSON (a non-finite value as its text: JSON has no inf or NaN)."""
        value = self.value
        if isinstance(value, float) and not math.isfinite(value):
            value = str(value)
        return {
            "field": self.field,
            "value": value,
            "allowed": self.allowed,
            "message": self.message,
        }


class ValidationPublic(BaseModel):
    """The outcome of validating a protocol against the device and (optionally) a patient."""

    valid: bool
    against: str = Field(description="'device' or 'session <id>' (the patient's fitted limits)")
    duration_s: float | None
    kind: Literal["torque", "position"] | None
    problems: list[ProtocolProblem]


class DryRunRequest(BaseModel):
    """Which session's patient (arm model, fit, limits) to dry-run a protocol with."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"session_id": "3f2b8c1e-8d7a-4a55-9a39-0d5c7e1b2a44"}]},
    )

    session_id: uuid.UUID
    seed: StrictInt = Field(default=0, ge=0, le=2**31 - 1, description="sensor-noise seed")


class DryRunJoint(BaseModel):
    """What one joint is predicted to do (deg where a person reads angles)."""

    joint: str
    peak_torque_nm: float
    torque_limit_nm: float
    peak_velocity_deg_s: float
    peak_power_w: float
    min_angle_deg: float
    max_angle_deg: float
    rom_use_pct: float
    closest_to_limit_deg: float


class DryRunPublic(BaseModel):
    """The predicted outcome of a protocol on the patient's arm, and any predicted trip."""

    completed: bool
    would_trip: bool
    trip: dict[str, Any] | None
    duration_s: float
    simulated_s: float
    wall_time_s: float
    power_limit_w: float
    warnings: list[str]
    joints: list[DryRunJoint]


class ProtocolPreviewJoint(BaseModel):
    """One joint's reference and the device's limits for it (deg where a person reads angles)."""

    joint: str = Field(description="q1-q4")
    angle_deg: list[float] = Field(description="reference angle at each of t_s, deg")
    torque_nm: list[float] = Field(description="reference torque at each of t_s, N m")
    torque_limit_nm: float = Field(description="the device's torque limit, N m")
    rom_min_deg: float = Field(description="the device's range of motion, lower end, deg")
    rom_max_deg: float = Field(description="the device's range of motion, upper end, deg")


class ProtocolPreviewPublic(BaseModel):
    """The reference the controller would play, decimated for a plot (nothing is stored).

    The 1 kHz program is cut into at most ``max_points / 2`` spans of time; each span gives two
    points, the smallest and the largest value of the span, so peaks survive the decimation."""

    kind: Literal["torque", "position"]
    duration_s: float
    sample_rate_hz: float = Field(description="of the program the controller plays")
    points: int = Field(description="length of t_s and of every joint's lists (<= 2000)")
    t_s: list[float] = Field(description="time from the program's start, s")
    joints: list[ProtocolPreviewJoint]
