"""Fit of the exoskeleton to a patient: lengths, braces, elbow alignment, support spring, limits.

Pure functions over SI values (the API converts mm and degrees at its edge). Every figure is
from Otten et al. 2015 or from ``controller.device`` / ``controller.anthropometry``:

* **Segment lengths** (Table I, Section II-C): the upper-arm setting is the measured shoulder
  centre to elbow axis length, allowed 261-338 mm; the forearm setting the elbow axis to wrist
  length, allowed 177-261 mm. Outside: :class:`FitRefusedError` naming the nearest setting and by
  how much the arm is too short or too long. Settings are given to 1 mm.
* **Braces** (Section II-C): sizes 60/80/100/120 mm "for arm circumferences of approximately"
  those values; the nearest size is chosen, and a circumference more than half a step (10 mm)
  beyond the smallest or largest size is refused.
* **Elbow alignment** (Section II-D, Table I): the motor axis sits 13 mm behind the arm's central
  axis; the self-aligning mechanism takes up a 70 mm range. Choice: the range is centred on the
  motor axis, so the measured offset of the anatomical elbow axis behind the upper arm's central
  axis (10-20 mm in most people) may differ from 13 mm by up to 35 mm.
* **Support linkage** (Section II-B, Table II): the zero-length spring gives
  ``F_g = k a r1 / r2`` with k = 5.47 N/mm, a = 85 mm, r2 = 400 mm and r1 = 75-158 mm, i.e.
  87.2-183.6 N (the paper rounds to 87-184 N). The force needed carries the exoskeleton (8 kg,
  Section II-C) and the chosen fraction of the arm's weight: ``F = g (m_exo + f m_arm)``, so
  ``r1 = F r2 / (k a)``. A force outside the range is refused with the fractions that would fit.
* **Arm model**: :func:`controller.anthropometry.patient_arm`, the model the simulator uses
  (Winter's table after Dempster).
* **Joint limits**: the measured passive ROM intersected with the device ROM (Table I,
  ``controller.device.ROM_MIN_RAD``/``ROM_MAX_RAD``), minus a margin of 5 deg on each side
  (:data:`ROM_MARGIN_RAD`, a choice: the same width as the safety layer's soft wall), checked
  with :class:`controller.control.safety.SafetyLimits`. Without a measured ROM the device ROM is
  used
  (``rom_source = "device"``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from controller.anthropometry import BODY_MASS_RANGE_KG, patient_arm
from controller.control.safety import SafetyLimits
from controller.device import (
    BRACE_SIZES_MM,
    ELBOW_ALIGNMENT_RANGE_M,
    ELBOW_AXIS_OFFSET_M,
    FOREARM_RANGE_M,
    JOINT_NAMES,
    LINKAGE_A_M,
    LINKAGE_R1_RANGE_M,
    LINKAGE_R2_M,
    LINKAGE_SPRING_N_PER_M,
    N_JOINTS,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
    UPPER_ARM_RANGE_M,
)

__all__ = [
    "BRACE_TOLERANCE_M",
    "EXOSKELETON_MASS_KG",
    "GRAVITY_M_S2",
    "LINKAGE_A_M",
    "LINKAGE_R1_RANGE_M",
    "LINKAGE_R2_M",
    "LINKAGE_SPRING_N_PER_M",
    "ROM_MARGIN_RAD",
    "FitInputs",
    "FitRefusedError",
    "FitResult",
    "compute_fit",
    "support_force_n",
    "support_force_range_n",
]

GRAVITY_M_S2 = 9.81
#: Section II-C: the exoskeleton's mass, carried by the support linkage.
EXOSKELETON_MASS_KG = 8.0
#: Table II: spring stiffness k, dimensions a and r2, and the range of r1 are
#: ``controller.device.LINKAGE_*`` (the simulator's linkage, ``controller.sim.support``, uses
#: them too); re-exported here.
#: Half a brace step: how far beyond the smallest/largest brace a circumference may be.
BRACE_TOLERANCE_M = 0.010
#: Margin taken off each end of the patient's range of motion (5 deg).
ROM_MARGIN_RAD = math.radians(5.0)


class FitRefusedError(ValueError):
    """A measured value the device cannot be fitted to; ``field`` names the input."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field
        self.message = message


@dataclass(frozen=True)
class FitInputs:
    """What is measured on the patient (SI units).

    Attributes
    ----------
    upper_arm_length_m : shoulder centre to elbow axis, m
    forearm_length_m : elbow axis to wrist, m
    upper_arm_circumference_m, forearm_circumference_m : where the braces sit, m
    body_mass_kg : body mass, kg (30-200)
    weight_support_fraction : fraction of the arm's weight the linkage carries, 0-1
    elbow_axis_offset_m : anatomical elbow axis behind the upper arm's central axis, m
        (None: not measured, taken as the motor's 13 mm)
    passive_rom_rad : measured passive range per joint ``[(min, max)] * 4``, rad, or None
    """

    upper_arm_length_m: float
    forearm_length_m: float
    upper_arm_circumference_m: float
    forearm_circumference_m: float
    body_mass_kg: float
    weight_support_fraction: float
    elbow_axis_offset_m: float | None = None
    passive_rom_rad: Sequence[Sequence[float]] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The inputs as plain JSON values."""
        d = asdict(self)
        if self.passive_rom_rad is not None:
            d["passive_rom_rad"] = [[float(a), float(b)] for a, b in self.passive_rom_rad]
        return d


@dataclass(frozen=True)
class FitResult:
    """The exoskeleton settings for a patient (SI units; see the module doc for the rules)."""

    upper_arm_setting_m: float
    forearm_setting_m: float
    upper_arm_brace_mm: int
    forearm_brace_mm: int
    elbow_axis_offset_m: float
    elbow_offset_measured: bool
    elbow_misalignment_m: float
    elbow_alignment_margin_m: float
    weight_support_fraction: float
    arm_mass_kg: float
    support_force_n: float
    spring_r1_m: float
    support_fraction_range: tuple[float, float]
    arm_model: dict[str, Any]
    joint_limits_rad: list[list[float]]
    rom_source: str
    rom_margin_rad: float

    def as_dict(self) -> dict[str, Any]:
        """The result as plain JSON values."""
        d = asdict(self)
        d["support_fraction_range"] = list(self.support_fraction_range)
        return d


def support_force_n(r1_m: float) -> float:
    """Support force of the linkage at spring position ``r1_m``: F_g = k a r1 / r2, N."""
    return LINKAGE_SPRING_N_PER_M * LINKAGE_A_M * r1_m / LINKAGE_R2_M


def support_force_range_n() -> tuple[float, float]:
    """The support forces the linkage can give, N (87.2-183.6 N)."""
    return support_force_n(LINKAGE_R1_RANGE_M[0]), support_force_n(LINKAGE_R1_RANGE_M[1])


def _mm(x_m: float) -> str:
    return f"{x_m * 1e3:.0f} mm"


def _finite(field: str, value: float) -> float:
    x = float(value)
    if not math.isfinite(x):
        raise FitRefusedError(field, f"{field} {value!r} is not a finite number")
    return x


def _length_setting(field: str, label: str, length_m: float, rng: tuple[float, float]) -> float:
    lo, hi = rng
    x = _finite(field, length_m)
    if x < lo:
        raise FitRefusedError(
            field,
            f"{field} {_mm(x)} is below the exoskeleton's {label} range {_mm(lo)}-{_mm(hi)}: the "
            f"nearest setting is {_mm(lo)}, {(lo - x) * 1e3:.0f} mm longer than the arm, so the "
            "joint axes would not line up",
        )
    if x > hi:
        raise FitRefusedError(
            field,
            f"{field} {_mm(x)} is above the exoskeleton's {label} range {_mm(lo)}-{_mm(hi)}: the "
            f"nearest setting is {_mm(hi)}, {(x - hi) * 1e3:.0f} mm shorter than the arm, so the "
            "joint axes would not line up",
        )
    return round(x * 1e3) / 1e3


def _brace(field: str, circumference_m: float) -> int:
    c_mm = _finite(field, circumference_m) * 1e3
    sizes = BRACE_SIZES_MM
    tol_mm = BRACE_TOLERANCE_M * 1e3
    nearest = min(sizes, key=lambda s: (abs(s - c_mm), s))
    if c_mm < sizes[0] - tol_mm or c_mm > sizes[-1] + tol_mm:
        raise FitRefusedError(
            field,
            f"{field} {c_mm:.0f} mm has no brace: the sizes are "
            f"{'/'.join(str(s) for s in sizes)} mm and cover {sizes[0] - tol_mm:.0f}-"
            f"{sizes[-1] + tol_mm:.0f} mm; the nearest size is {nearest} mm",
        )
    return int(nearest)


def _joint_limits(
    passive_rom_rad: Sequence[Sequence[float]] | None,
) -> tuple[list[list[float]], str]:
    dev_lo, dev_hi = np.asarray(ROM_MIN_RAD, float), np.asarray(ROM_MAX_RAD, float)
    if passive_rom_rad is None:
        lo, hi, source = dev_lo.copy(), dev_hi.copy(), "device"
    else:
        rom = np.asarray(passive_rom_rad, dtype=float)
        if rom.shape != (N_JOINTS, 2) or not np.all(np.isfinite(rom)):
            raise FitRefusedError(
                "passive_rom_deg",
                f"passive_rom of shape {rom.shape} is not allowed; allowed: 4 finite (min, max) "
                "pairs, q1..q4",
            )
        lo, hi, source = np.maximum(rom[:, 0], dev_lo), np.minimum(rom[:, 1], dev_hi), "measured"
    lo, hi = lo + ROM_MARGIN_RAD, hi - ROM_MARGIN_RAD
    wall = SafetyLimits().soft_wall_margin_rad
    for j in range(N_JOINTS):
        if hi[j] - lo[j] <= 2.0 * wall:
            raise FitRefusedError(
                "passive_rom_deg",
                f"joint {JOINT_NAMES[j]}: the measured passive range intersected with the "
                f"device's ({math.degrees(dev_lo[j]):.0f} to {math.degrees(dev_hi[j]):.0f} deg) "
                f"minus {math.degrees(ROM_MARGIN_RAD):.0f} deg each side leaves "
                f"{math.degrees(hi[j] - lo[j]):.1f} deg; allowed: more than "
                f"{math.degrees(2.0 * wall):.1f} deg (twice the safety layer's soft wall)",
            )
    limits = SafetyLimits(rom_min_rad=tuple(lo.tolist()), rom_max_rad=tuple(hi.tolist()))
    return [[a, b] for a, b in zip(limits.rom_min_rad, limits.rom_max_rad, strict=True)], source


def compute_fit(inputs: FitInputs) -> FitResult:
    """Compute the exoskeleton settings for ``inputs``.

    Raises
    ------
    FitRefusedError
        A measured value the device cannot be fitted to; ``field`` names the input, the message
        names the nearest setting (or the allowed range) and why.
    """
    mass = _finite("body_mass_kg", inputs.body_mass_kg)
    lo_m, hi_m = BODY_MASS_RANGE_KG
    if not lo_m <= mass <= hi_m:
        raise FitRefusedError(
            "body_mass_kg",
            f"body_mass_kg {mass:g} kg is out of range; allowed {lo_m:g}-{hi_m:g} kg",
        )
    upper = _length_setting(
        "upper_arm_length_mm", "upper-arm", inputs.upper_arm_length_m, UPPER_ARM_RANGE_M
    )
    fore = _length_setting("forearm_length_mm", "forearm", inputs.forearm_length_m, FOREARM_RANGE_M)
    upper_brace = _brace("upper_arm_circumference_mm", inputs.upper_arm_circumference_m)
    fore_brace = _brace("forearm_circumference_mm", inputs.forearm_circumference_m)

    measured = inputs.elbow_axis_offset_m is not None
    offset = (
        _finite("elbow_axis_offset_mm", inputs.elbow_axis_offset_m)
        if inputs.elbow_axis_offset_m is not None
        else ELBOW_AXIS_OFFSET_M
    )
    misalignment = offset - ELBOW_AXIS_OFFSET_M
    half_range = ELBOW_ALIGNMENT_RANGE_M / 2.0
    if abs(misalignment) > half_range:
        raise FitRefusedError(
            "elbow_axis_offset_mm",
            f"elbow_axis_offset_mm {_mm(offset)} puts the elbow {abs(misalignment) * 1e3:.0f} mm "
            f"from the motor axis ({_mm(ELBOW_AXIS_OFFSET_M)} behind the arm axis); the "
            f"self-aligning mechanism takes up {_mm(ELBOW_ALIGNMENT_RANGE_M)}, i.e. allowed "
            f"{(ELBOW_AXIS_OFFSET_M - half_range) * 1e3:.0f} to "
            f"{(ELBOW_AXIS_OFFSET_M + half_range) * 1e3:.0f} mm",
        )

    fraction = _finite("weight_support_fraction", inputs.weight_support_fraction)
    if not 0.0 <= fraction <= 1.0:
        raise FitRefusedError(
            "weight_support_fraction",
            f"weight_support_fraction {fraction:g} is out of range; allowed 0-1",
        )
    arm = patient_arm(mass, upper, fore)
    arm_mass = arm.total_mass_kg
    force = GRAVITY_M_S2 * (EXOSKELETON_MASS_KG + fraction * arm_mass)
    f_lo, f_hi = support_force_range_n()
    frac_lo = min(1.0, max(0.0, (f_lo / GRAVITY_M_S2 - EXOSKELETON_MASS_KG) / arm_mass))
    frac_hi = min(1.0, max(0.0, (f_hi / GRAVITY_M_S2 - EXOSKELETON_MASS_KG) / arm_mass))
    if not f_lo <= force <= f_hi:
        side = "below the linkage's minimum" if force < f_lo else "above the linkage's maximum"
        limit = f_lo if force < f_lo else f_hi
        r1 = LINKAGE_R1_RANGE_M[0] if force < f_lo else LINKAGE_R1_RANGE_M[1]
        raise FitRefusedError(
            "weight_support_fraction",
            f"weight_support_fraction {fraction:g} needs a support force of {force:.1f} N "
            f"(exoskeleton {EXOSKELETON_MASS_KG:g} kg + {fraction:g} x arm {arm_mass:.2f} kg), "
            f"{side} {limit:.1f} N (r1 = {_mm(r1)}, F_g = k a r1 / r2); allowed fractions for "
            f"this patient: {math.ceil(frac_lo * 100) / 100:g}-{math.floor(frac_hi * 100) / 100:g}",
        )
    r1 = force * LINKAGE_R2_M / (LINKAGE_SPRING_N_PER_M * LINKAGE_A_M)

    limits, source = _joint_limits(inputs.passive_rom_rad)
    return FitResult(
        upper_arm_setting_m=upper,
        forearm_setting_m=fore,
        upper_arm_brace_mm=upper_brace,
        forearm_brace_mm=fore_brace,
        elbow_axis_offset_m=offset,
        elbow_offset_measured=measured,
        elbow_misalignment_m=misalignment,
        elbow_alignment_margin_m=half_range - abs(misalignment),
        weight_support_fraction=fraction,
        arm_mass_kg=arm_mass,
        support_force_n=force,
        spring_r1_m=r1,
        support_fraction_range=(frac_lo, frac_hi),
        arm_model={
            "label": arm.label,
            "upper_arm": asdict(arm.upper_arm),
            "forearm": asdict(arm.forearm),
        },
        joint_limits_rad=limits,
        rom_source=source,
        rom_margin_rad=ROM_MARGIN_RAD,
    )
