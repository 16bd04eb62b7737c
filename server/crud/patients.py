"""Patients: create, change, delete, search."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from server.core.errors import ConflictError, NotFoundError
from server.db.models import ClinicalSession, Patient, User, utcnow
from server.domain import audit
from server.schemas.patient import (
    PatientCreate,
    PatientPublic,
    PatientUpdate,
    rom_deg_to_rad,
    rom_rad_to_deg,
)

__all__ = [
    "create_patient",
    "delete_patient",
    "get_patient",
    "list_patients",
    "patient_public",
    "update_patient",
]


def patient_public(p: Patient) -> PatientPublic:
    """The API view of a patient (ROM in degrees)."""
    return PatientPublic.model_construct(
        id=p.id,
        code=p.code,
        birth_year=p.birth_year,
        sex=p.sex,
        body_mass_kg=p.body_mass_kg,
        height_m=p.height_m,
        affected_side=p.affected_side,
        diagnosis=p.diagnosis,
        diagnosis_date=p.diagnosis_date,
        fugl_meyer_ue=p.fugl_meyer_ue,
        modified_ashworth=p.modified_ashworth,
        passive_rom_deg=rom_rad_to_deg(p.passive_rom_rad),
        notes=p.notes,
        created_at=p.created_at,
        updated_at=p.updated_at,
    )


def _snapshot(p: Patient) -> dict[str, Any]:
    d = patient_public(p).model_dump(mode="json", exclude={"created_at", "updated_at"})
    d["passive_rom_rad"] = p.passive_rom_rad
    return d


def get_patient(*, session: Session, patient_id: str) -> Patient:
    """The patient with ``patient_id``; :class:`NotFoundError` otherwise."""
    p = session.get(Patient, patient_id)
    if p is None:
        raise NotFoundError(f"patient {patient_id} not found")
    return p


def _code_taken(session: Session, code: str, but: str | None = None) -> bool:
    q = select(Patient.id).where(func.lower(Patient.code) == code.lower())
    if but is not None:
        q = q.where(Patient.id != but)
    return session.execute(q).first() is not None


def create_patient(*, session: Session, key: bytes, actor: User, data: PatientCreate) -> Patient:
    """Create a patient (audited as ``patient.create``); the code must be unused."""
    if _code_taken(session, data.code):
        raise ConflictError(f"patient code {data.code!r} is already in use")
    values = data.model_dump(exclude={"passive_rom_deg"})
    p = Patient(**values, passive_rom_rad=rom_deg_to_rad(data.passive_rom_deg))
    session.add(p)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="patient.create",
        target_type="patient",
        target_id=p.id,
        after=_snapshot(p),
    )
    return p


def update_patient(
    *, session: Session, key: bytes, actor: User, patient: Patient, data: PatientUpdate
) -> Patient:
    """Change the given fields (audited as ``patient.update`` with before and after)."""
    changes = data.model_dump(exclude_unset=True)
    if "code" in changes and _code_taken(session, changes["code"], but=patient.id):
        raise ConflictError(f"patient code {changes['code']!r} is already in use")
    before = _snapshot(patient)
    if "passive_rom_deg" in changes:
        changes.pop("passive_rom_deg")
        patient.passive_rom_rad = rom_deg_to_rad(data.passive_rom_deg)
    for name, value in changes.items():
        setattr(patient, name, value)
    after = _snapshot(patient)
    if after != before:
        patient.updated_at = utcnow()
        session.flush()
        audit.append(
            session=session,
            key=key,
            user=actor,
            action="patient.update",
            target_type="patient",
            target_id=patient.id,
            before=before,
            after=after,
        )
    return patient


def delete_patient(
    *, session: Session, key: bytes, actor: User, patient: Patient, reason: str | None
) -> None:
    """Delete a patient without sessions (audited as ``patient.delete`` with the record)."""
    n = session.execute(
        select(func.count())
        .select_from(ClinicalSession)
        .where(ClinicalSession.patient_id == patient.id)
    ).scalar_one()
    if n:
        raise ConflictError(f"patient {patient.code!r} has {n} session(s); delete those first")
    before = _snapshot(patient)
    session.delete(patient)
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="patient.delete",
        target_type="patient",
        target_id=before["id"],
        before=before,
        reason=reason,
    )


def _like(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
    return f"%{escaped.lower()}%"


def list_patients(
    *,
    session: Session,
    q: str | None = None,
    skip: int = 0,
    limit: int = 50,
    after_code: str | None = None,
    with_count: bool = True,
) -> tuple[list[Patient], int]:
    """Patients whose code or diagnosis contains ``q`` (case-insensitive), by code, and how
    many match in all (-1 without ``with_count``: a cursor page does not count again).

    ``after_code`` (keyset pagination) keeps the codes after it: the page is one range scan of
    the code's unique index however deep it is."""
    conds = []
    if q:
        pattern = _like(q)
        conds.append(
            or_(
                func.lower(Patient.code).like(pattern, escape="\\"),
                func.lower(func.coalesce(Patient.diagnosis, "")).like(pattern, escape="\\"),
            )
        )
    count = (
        session.execute(select(func.count()).select_from(Patient).where(*conds)).scalar_one()
        if with_count
        else -1
    )
    if after_code is not None:
        conds.append(Patient.code > after_code)
    rows = session.execute(
        select(Patient).where(*conds).order_by(Patient.code).offset(skip).limit(limit)
    ).scalars()
    return list(rows), int(count)
