"""Patients on the wire (pseudonymised: a code, no name). Angles in degrees at this edge."""

from __future__ import annotations

import datetime as dt
import math
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator
from pydantic.json_schema import SkipJsonSchema

from server.schemas.common import Name, NoNullUpdate, ShortText, Text

__all__ = [
    "AffectedSide",
    "AshworthScore",
    "JointRangeDeg",
    "PatientCreate",
    "PatientPublic",
    "PatientUpdate",
    "PatientsPublic",
    "Sex",
    "rom_deg_to_rad",
    "rom_rad_to_deg",
]

Sex = Literal["female", "male", "other", "unknown"]
AffectedSide = Literal["left", "right", "both", "none"]
AshworthScore = Literal["0", "1", "1+", "2", "3", "4"]
_THIS_YEAR = dt.date.today().year


def _check_date(value: dt.date) -> dt.date:
    if not dt.date(1900, 1, 1) <= value <= dt.date.today():
        raise ValueError(
            f"diagnosis_date {value.isoformat()} is out of range; allowed 1900-01-01 to today"
        )
    return value


DiagnosisDate = Annotated[dt.date, Field(strict=False), AfterValidator(_check_date)]


class JointRangeDeg(BaseModel):
    """A measured passive range of one joint, deg."""

    model_config = ConfigDict(extra="forbid", strict=True)
    min_deg: float = Field(ge=-180.0, le=180.0)
    max_deg: float = Field(ge=-180.0, le=180.0)

    @model_validator(mode="after")
    def _ordered(self) -> Any:
        if not self.min_deg < self.max_deg:
            raise ValueError(
                f"min_deg {self.min_deg:g} is not below max_deg {self.max_deg:g}; allowed: "
                "min_deg < max_deg"
            )
        return self


PassiveRom = Annotated[
    list[JointRangeDeg],
    Field(
        min_length=4,
        max_length=4,
        description="q1..q4: shoulder abduction, flexion, rotation, elbow flexion",
    ),
]

_EXAMPLE: dict[str, Any] = {
    "code": "LMP-0042",
    "birth_year": 1957,
    "sex": "female",
    "body_mass_kg": 72.5,
    "height_m": 1.68,
    "affected_side": "left",
    "diagnosis": "ischaemic stroke, right MCA",
    "diagnosis_date": "2025-03-14",
    "fugl_meyer_ue": 38,
    "modified_ashworth": "1+",
    "passive_rom_deg": [
        {"min_deg": -5, "max_deg": 95},
        {"min_deg": -20, "max_deg": 80},
        {"min_deg": -45, "max_deg": 50},
        {"min_deg": 5, "max_deg": 125},
    ],
    "notes": "Wears glasses; prefers morning sessions.",
}


class PatientCreate(BaseModel):
    """A new patient."""

    model_config = ConfigDict(
        extra="forbid", strict=True, json_schema_extra={"examples": [_EXAMPLE]}
    )
    code: Name = Field(description="pseudonym, 3-32 characters A-Z a-z 0-9 _ . -")
    birth_year: int = Field(ge=1900, le=_THIS_YEAR)
    sex: Sex
    body_mass_kg: float = Field(ge=30.0, le=200.0)
    height_m: float = Field(ge=1.0, le=2.3)
    affected_side: AffectedSide
    diagnosis: ShortText | None = None
    diagnosis_date: DiagnosisDate | None = None
    fugl_meyer_ue: int | None = Field(default=None, ge=0, le=66, description="Fugl-Meyer UE, 0-66")
    modified_ashworth: AshworthScore | None = None
    passive_rom_deg: PassiveRom | None = None
    notes: Text = ""


class PatientUpdate(NoNullUpdate):
    """A change of any patient field (left-out fields are kept)."""

    nullable_fields: ClassVar[frozenset[str]] = frozenset(
        {"diagnosis", "diagnosis_date", "fugl_meyer_ue", "modified_ashworth", "passive_rom_deg"}
    )
    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"fugl_meyer_ue": 41, "notes": "Re-assessed."}]},
    )
    code: Name | SkipJsonSchema[None] = None
    birth_year: int | SkipJsonSchema[None] = Field(default=None, ge=1900, le=_THIS_YEAR)
    sex: Sex | SkipJsonSchema[None] = None
    body_mass_kg: float | SkipJsonSchema[None] = Field(default=None, ge=30.0, le=200.0)
    height_m: float | SkipJsonSchema[None] = Field(default=None, ge=1.0, le=2.3)
    affected_side: AffectedSide | SkipJsonSchema[None] = None
    diagnosis: ShortText | None = None
    diagnosis_date: DiagnosisDate | None = None
    fugl_meyer_ue: int | None = Field(default=None, ge=0, le=66)
    modified_ashworth: AshworthScore | None = None
    passive_rom_deg: PassiveRom | None = None
    notes: Text | SkipJsonSchema[None] = None


class PatientPublic(BaseModel):
    """A patient as the API shows it."""

    id: str
    code: str
    birth_year: int
    sex: Sex
    body_mass_kg: float
    height_m: float
    affected_side: AffectedSide
    diagnosis: str | None
    diagnosis_date: dt.date | None
    fugl_meyer_ue: int | None
    modified_ashworth: AshworthScore | None
    passive_rom_deg: list[JointRangeDeg] | None
    notes: str
    created_at: dt.datetime
    updated_at: dt.datetime


class PatientsPublic(BaseModel):
    """A page of patients and how many match in all."""

    data: list[PatientPublic]
    count: int = Field(
        description="how many match in all; -1 on a cursor page (not counted again: the first "
        "page has it)"
    )
    next_cursor: str | None = Field(
        default=None,
        description="pass as ?cursor= for the next page (keyset pagination); null on the last",
    )


def rom_deg_to_rad(rom: list[JointRangeDeg] | None) -> list[list[float]] | None:
    """The API's ROM (deg) as stored in the database (rad)."""
    if rom is None:
        return None
    return [[math.radians(r.min_deg), math.radians(r.max_deg)] for r in rom]


def rom_rad_to_deg(rom: list[Any] | None) -> list[JointRangeDeg] | None:
    """The stored ROM (rad) as the API shows it (deg, rounded to 0.01 deg)."""
    if rom is None:
        return None
    return [
        JointRangeDeg.model_construct(
            min_deg=round(math.degrees(a), 2), max_deg=round(math.degrees(b), 2)
        )
        for a, b in rom
    ]
