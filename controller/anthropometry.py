"""Masses, centres of mass and inertias of the arm that is strapped into the exoskeleton.

The exoskeleton model (:mod:`controller.control.model`) can carry an arm: the rescue dummy the
paper used
for its loaded tracking experiments (Otten et al. 2015, Section V-C), or a patient's arm scaled
from body mass and segment lengths with Winter's table (after Dempster). Both come out as an
:class:`ArmLoad`, two rigid segments that are added to the exoskeleton's upper-arm and forearm
bodies.

Conventions: each segment lies on the long axis of its exoskeleton segment, starting at the
proximal joint (the shoulder centre for the upper arm, the elbow axis for the forearm). The
forearm segment is forearm plus hand, measured from the elbow to the wrist, as in Winter's
"forearm and hand" row. Inertias are about the segment's centre of mass: a transverse value (about
any axis perpendicular to the long axis; the table gives one radius of gyration) and an axial
value (about the long axis).
"""

from __future__ import annotations

from dataclasses import dataclass

from controller.checks import check_positive, check_range
from controller.device import FOREARM_RANGE_M, UPPER_ARM_RANGE_M

__all__ = [
    "AXIAL_GYRATION_FRACTION",
    "BODY_MASS_RANGE_KG",
    "RESCUE_DUMMY_FOREARM_KG",
    "RESCUE_DUMMY_UPPER_ARM_KG",
    "WINTER_SEGMENTS",
    "ArmLoad",
    "SegmentLoad",
    "WinterSegment",
    "patient_arm",
    "rescue_dummy_arm",
]


@dataclass(frozen=True)
class WinterSegment:
    """One row of Winter's anthropometric table (all fractions are dimensionless).

    Attributes
    ----------
    mass_fraction : segment mass / body mass
    com_fraction : distance of the centre of mass from the proximal joint / segment length
    gyration_fraction : radius of gyration about the centre of mass / segment length
    """

    mass_fraction: float
    com_fraction: float
    gyration_fraction: float


# Winter, "Biomechanics and Motor Control of Human Movement", segment table after Dempster.
WINTER_SEGMENTS: dict[str, WinterSegment] = {
    "upper_arm": WinterSegment(0.028, 0.436, 0.322),
    "forearm": WinterSegment(0.016, 0.430, 0.303),
    "hand": WinterSegment(0.006, 0.506, 0.297),
    "forearm_hand": WinterSegment(0.022, 0.682, 0.468),
}

# Choice: the table has no axial (long-axis) radius of gyration. A solid cylinder whose radius is
# about 14 % of its length has an axial radius of gyration of 10 % of the length, which is about
# what an upper arm (radius ~45 mm, length ~0.33 m) or a forearm gives.
AXIAL_GYRATION_FRACTION = 0.10

# Choice: the adult patients the device is meant for (kg).
BODY_MASS_RANGE_KG = (30.0, 200.0)

# Section V-C: arm of the "Rescue Randy" training dummy (48 kg).
RESCUE_DUMMY_UPPER_ARM_KG = 0.723
RESCUE_DUMMY_FOREARM_KG = 1.134

# Choice: the dummy's forearm includes the hand, so it is taken as a uniform rod from the elbow
# to mid-hand whose centre of mass sits where Winter's forearm+hand row puts it (0.682 of the
# elbow-wrist length), i.e. a rod of 2 x 0.682 = 1.364 forearm lengths.
_DUMMY_FOREARM_ROD_FRACTION = 2.0 * WINTER_SEGMENTS["forearm_hand"].com_fraction


@dataclass(frozen=True)
class SegmentLoad:
    """A rigid arm segment carried by one exoskeleton segment.

    Attributes
    ----------
    mass_kg : segment mass (kg)
    length_m : proximal joint to distal joint (m)
    com_from_proximal_m : centre of mass along the long axis, from the proximal joint (m)
    inertia_com_kgm2 : transverse moment of inertia about the centre of mass (kg m^2)
    axial_inertia_kgm2 : moment of inertia about the long axis (kg m^2)
    """

    mass_kg: float
    length_m: float
    com_from_proximal_m: float
    inertia_com_kgm2: float
    axial_inertia_kgm2: float

    def __post_init__(self) -> None:
        check_positive("mass_kg", self.mass_kg, "kg", hi=30.0)
        check_positive("length_m", self.length_m, "m", hi=1.0)
        check_range("com_from_proximal_m", self.com_from_proximal_m, 0.0, 2.0 * self.length_m, "m")
        check_range("inertia_com_kgm2", self.inertia_com_kgm2, 0.0, 10.0, "kg m^2")
        check_range("axial_inertia_kgm2", self.axial_inertia_kgm2, 0.0, 10.0, "kg m^2")

    @property
    def inertia_proximal_kgm2(self) -> float:
        """Transverse moment of inertia about the proximal joint (parallel axes), kg m^2."""
        return self.inertia_com_kgm2 + self.mass_kg * self.com_from_proximal_m**2


@dataclass(frozen=True)
class ArmLoad:
    """An arm attached rigidly to the exoskeleton: upper arm and forearm (with hand)."""

    upper_arm: SegmentLoad
    forearm: SegmentLoad
    label: str = "arm"

    @property
    def total_mass_kg(self) -> float:
        """Mass of both segments (kg)."""
        return self.upper_arm.mass_kg + self.forearm.mass_kg


def _check_lengths(upper_arm_m: float, forearm_m: float) -> tuple[float, float]:
    lu = check_range("upper_arm_m", upper_arm_m, *UPPER_ARM_RANGE_M, "m")
    lf = check_range("forearm_m", forearm_m, *FOREARM_RANGE_M, "m")
    return lu, lf


def _winter_segment(row: WinterSegment, body_mass_kg: float, length_m: float) -> SegmentLoad:
    mass = row.mass_fraction * body_mass_kg
    return SegmentLoad(
        mass_kg=mass,
        length_m=length_m,
        com_from_proximal_m=row.com_fraction * length_m,
        inertia_com_kgm2=mass * (row.gyration_fraction * length_m) ** 2,
        axial_inertia_kgm2=mass * (AXIAL_GYRATION_FRACTION * length_m) ** 2,
    )


def patient_arm(body_mass_kg: float, upper_arm_m: float, forearm_m: float) -> ArmLoad:
    """Arm segments of a patient from body mass and segment lengths (Winter's table).

    Parameters
    ----------
    body_mass_kg : body mass, 30-200 kg
    upper_arm_m : shoulder centre to elbow axis (m), within the exoskeleton's upper-arm range
        (``device.UPPER_ARM_RANGE_M``, 0.261-0.338 m): the arm has to fit the device
    forearm_m : elbow axis to wrist (m), within ``device.FOREARM_RANGE_M`` (0.177-0.261 m)

    Returns
    -------
    ArmLoad
        Upper arm from the "upper arm" row, forearm from the "forearm and hand" row (the hand is
        strapped to the forearm segment).

    Raises
    ------
    ValueError
        If an argument is not a finite number inside its range.
    """
    mass = check_range("body_mass_kg", body_mass_kg, *BODY_MASS_RANGE_KG, "kg")
    lu, lf = _check_lengths(upper_arm_m, forearm_m)
    return ArmLoad(
        upper_arm=_winter_segment(WINTER_SEGMENTS["upper_arm"], mass, lu),
        forearm=_winter_segment(WINTER_SEGMENTS["forearm_hand"], mass, lf),
        label=f"patient {mass:g} kg",
    )


def rescue_dummy_arm(upper_arm_m: float, forearm_m: float) -> ArmLoad:
    """The rescue-dummy arm of the paper's loaded experiments (0.723 kg + 1.134 kg).

    The upper arm is a uniform rod spanning the segment (centre of mass at half the length,
    radius of gyration length / sqrt(12)). The forearm includes the hand and is a uniform rod from
    the elbow to mid-hand, 1.364 forearm lengths long, so that its centre of mass lies at 0.682 of
    the forearm length as in Winter's forearm+hand row. Axial inertias use
    ``AXIAL_GYRATION_FRACTION``.

    Parameters
    ----------
    upper_arm_m, forearm_m : segment lengths (m), inside the device's adjustable ranges

    Raises
    ------
    ValueError
        If a length is outside the device range.
    """
    lu, lf = _check_lengths(upper_arm_m, forearm_m)
    m_u, m_f = RESCUE_DUMMY_UPPER_ARM_KG, RESCUE_DUMMY_FOREARM_KG
    rod_f = _DUMMY_FOREARM_ROD_FRACTION * lf
    return ArmLoad(
        upper_arm=SegmentLoad(
            mass_kg=m_u,
            length_m=lu,
            com_from_proximal_m=0.5 * lu,
            inertia_com_kgm2=m_u * lu**2 / 12.0,
            axial_inertia_kgm2=m_u * (AXIAL_GYRATION_FRACTION * lu) ** 2,
        ),
        forearm=SegmentLoad(
            mass_kg=m_f,
            length_m=lf,
            com_from_proximal_m=0.5 * rod_f,
            inertia_com_kgm2=m_f * rod_f**2 / 12.0,
            axial_inertia_kgm2=m_f * (AXIAL_GYRATION_FRACTION * lf) ** 2,
        ),
        label="rescue dummy",
    )
