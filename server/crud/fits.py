"""Fits: compute the exoskeleton settings for a session and record them (mm/deg at the edge)."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.device import (
    ELBOW_ALIGNMENT_RANGE_M,
    ELBOW_AXIS_OFFSET_M,
    JOINT_LABELS,
    JOINT_NAMES,
)
from server.core.errors import ConflictError, InvalidError, NotFoundError
from server.crud.sessions import add_event, require_open
from server.db.models import ClinicalSession, Fit, Patient, User
from server.domain import audit
from server.domain.fit import (
    EXOSKELETON_MASS_KG,
    LINKAGE_R1_RANGE_M,
    FitInputs,
    FitRefusedError,
    FitResult,
    compute_fit,
    support_force_range_n,
)
from server.schemas.fit import (
    ElbowAlignment,
    FitCreate,
    FitPublic,
    FitSettings,
    JointLimitPublic,
    SupportSetting,
)

__all__ = [
    "fit_preview",
    "fit_public",
    "fit_to_check_against",
    "latest_fit",
    "list_fits",
    "record_fit",
]


def _inputs(data: FitCreate, patient: Patient) -> FitInputs:
    mm = 1e-3
    return FitInputs(
        upper_arm_length_m=data.upper_arm_length_mm * mm,
        forearm_length_m=data.forearm_length_mm * mm,
        upper_arm_circumference_m=data.upper_arm_circumference_mm * mm,
        forearm_circumference_m=data.forearm_circumference_mm * mm,
        body_mass_kg=data.body_mass_kg if data.body_mass_kg is not None else patient.body_mass_kg,
        weight_support_fraction=data.weight_support_fraction,
        elbow_axis_offset_m=None
        if data.elbow_axis_offset_mm is None
        else data.elbow_axis_offset_mm * mm,
        passive_rom_rad=patient.passive_rom_rad,
    )


def _compute(data: FitCreate, patient: Patient) -> FitResult:
    try:
        return compute_fit(_inputs(data, patient))
    except FitRefusedError as exc:
        loc = (
            ("patient", "passive_rom_deg")
            if exc.field == "passive_rom_deg"
            else ("body", exc.field)
        )
        raise InvalidError(loc, exc.message, "fit_refused") from None


def _settings(r: dict[str, Any]) -> FitSettings:
    f_lo, f_hi = support_force_range_n()
    return FitSettings(
        upper_arm_setting_mm=round(r["upper_arm_setting_m"] * 1e3, 1),
        forearm_setting_mm=round(r["forearm_setting_m"] * 1e3, 1),
        upper_arm_brace_mm=r["upper_arm_brace_mm"],
        forearm_brace_mm=r["forearm_brace_mm"],
        elbow=ElbowAlignment(
            axis_offset_mm=round(r["elbow_axis_offset_m"] * 1e3, 1),
            measured=r["elbow_offset_measured"],
            misalignment_mm=round(r["elbow_misalignment_m"] * 1e3, 1),
            margin_mm=round(r["elbow_alignment_margin_m"] * 1e3, 1),
            range_mm=ELBOW_ALIGNMENT_RANGE_M * 1e3,
            motor_axis_offset_mm=ELBOW_AXIS_OFFSET_M * 1e3,
        ),
        support=SupportSetting(
            weight_support_fraction=r["weight_support_fraction"],
            arm_mass_kg=round(r["arm_mass_kg"], 3),
            exoskeleton_mass_kg=EXOSKELETON_MASS_KG,
            force_n=round(r["support_force_n"], 1),
            spring_r1_mm=round(r["spring_r1_m"] * 1e3, 1),
            force_range_n=[round(f_lo, 1), round(f_hi, 1)],
            r1_range_mm=[LINKAGE_R1_RANGE_M[0] * 1e3, LINKAGE_R1_RANGE_M[1] * 1e3],
            fraction_range=[round(x, 3) for x in r["support_fraction_range"]],
        ),
        arm_model=r["arm_model"],
        joint_limits=[
            JointLimitPublic(
                joint=JOINT_NAMES[j],
                label=JOINT_LABELS[j],
                min_deg=round(math.degrees(lo), 2),
                max_deg=round(math.degrees(hi), 2),
                min_rad=lo,
                max_rad=hi,
            )
            for j, (lo, hi) in enumerate(r["joint_limits_rad"])
        ],
        rom_source=r["rom_source"],
        rom_margin_deg=round(math.degrees(r["rom_margin_rad"]), 3),
    )


def fit_public(fit: Fit) -> FitPublic:
    """The API view of a recorded fit."""
    return FitPublic(
        id=fit.id,
        session_id=fit.session_id,
        created_at=fit.created_at,
        created_by=fit.created_by,
        inputs=FitCreate.model_validate(fit.inputs["request"]),
        settings=_settings(fit.result),
    )


def fit_preview(*, session: Session, patient: Patient, data: FitCreate) -> FitPublic:
    """Compute the settings without recording them."""
    return FitPublic(
        id=None,
        session_id=None,
        created_at=None,
        created_by=None,
        inputs=data,
        settings=_settings(_compute(data, patient).as_dict()),
    )


def record_fit(
    *, session: Session, key: bytes, actor: User, clinical: ClinicalSession, data: FitCreate
) -> Fit:
    """Compute and record the fit of an open session (audited as ``fit.record``)."""
    require_open(clinical)
    patient = session.get(Patient, clinical.patient_id)
    if patient is None:
        raise NotFoundError(f"patient {clinical.patient_id} not found")
    result = _compute(data, patient)
    inputs = {"request": data.model_dump(mode="json"), "si": _inputs(data, patient).as_dict()}
    fit = Fit(session_id=clinical.id, created_by=actor.id, inputs=inputs, result=result.as_dict())
    session.add(fit)
    session.flush()
    add_event(
        session=session,
        clinical=clinical,
        kind="fit_recorded",
        user=actor,
        detail={"fit_id": fit.id},
    )
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="fit.record",
        target_type="session",
        target_id=clinical.id,
        after={"fit_id": fit.id, "inputs": inputs["si"], "result": fit.result},
    )
    return fit


def latest_fit(*, session: Session, clinical: ClinicalSession) -> Fit:
    """The newest fit of a session; :class:`NotFoundError` if none is recorded."""
    fit = session.execute(
        select(Fit)
        .where(Fit.session_id == clinical.id)
        .order_by(Fit.created_at.desc(), Fit.id)
        .limit(1)
    ).scalar_one_or_none()
    if fit is None:
        raise NotFoundError(f"session {clinical.id} has no fit recorded")
    return fit


def fit_to_check_against(*, session: Session, clinical: ClinicalSession) -> Fit:
    """The newest fit of a session, which a protocol is validated and dry-run against;
    :class:`ConflictError` if none is recorded (the fit comes first)."""
    try:
        return latest_fit(session=session, clinical=clinical)
    except NotFoundError:
        raise ConflictError(
            f"session {clinical.id} has no fit recorded; record the fit first (its joint "
            "limits and the patient's arm are what the protocol is checked against)"
        ) from None


def list_fits(*, session: Session, clinical: ClinicalSession) -> list[Fit]:
    """Every fit of a session, newest first."""
    return list(
        session.execute(
            select(Fit).where(Fit.session_id == clinical.id).order_by(Fit.created_at.desc(), Fit.id)
        ).scalars()
    )
