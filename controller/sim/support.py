"""The weight-support linkage of Otten et al. 2015, Section II-B, as an element of the plant.

What the paper gives (Section II-B, Figs. 1-4, Table II): a passive mechanism of parallelogram
linkages, mounted on the device's frame, whose endpoint carries the exoskeleton's base and lets
it translate in x, y and z but not rotate (Fig. 1: the base "translates but not rotates"). A
pretensioned zero-length spring (stiffness k) on link 1 gives the constant vertical force
``F_g = k a r1 / r2`` at the endpoint, set by moving the spring's attachment r1 along link 1
(k = 5.47 N/mm, a = 85 mm, r2 = 400 mm, r1 = 75-158 mm, so 87.2-183.6 N). Its purpose: "the
weight of the exoskeleton is not lifted by the patient", and it "can also partially or fully
support the weight of the arm". The fit (``server.domain.fit``) sets r1 so that
``F_g = g (m_exo + f m_arm)``.

Where the force acts, and what follows (derivation in docs/plant.md, "The weight-support
linkage"): F_g acts on the exoskeleton's base, the body proximal to all four joints (motor 1
sits on it). Its generalised force on the joints is ``tau = J_base(q)^T F_g``, and the base does
not move with q (``J_base = 0``), so the linkage puts **no torque on any joint** in any pose: the
gravity moments of the links and of the arm about the shoulder axes are carried by the motors
(or the patient's muscles) with or without it. What it changes is the vertical force that goes
through the base into the patient's shoulder: statically ``g (m_exo + m_arm) - F_g``, i.e.
``(1 - f) g m_arm`` with the fit's setting instead of the whole ``g (m_exo + m_arm)``. The paper
itself shows this: its gravity test (Section V-D) measures 45 N at the wrist without gravity
compensation with the linkage in place, so the linkage does not balance the links' moments.

In the simulator the base is the fixed body of :class:`~controller.control.model.ExoModel`: the
trunk and the linkage hold it together, and the linkage moves the share between them.
:class:`SupportLinkage` therefore enters the link dynamics with the zero torque derived above
(checked against the model's base frame when the plant is built) and reports the load on the
patient's shoulder. ``r1 = None`` (no linkage) is the plant of the paper's table experiments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from controller.checks import check_range
from controller.control.model import FRAME_NAMES, GRAVITY_M_S2, ExoModel
from controller.device import (
    LINKAGE_A_M,
    LINKAGE_R1_RANGE_M,
    LINKAGE_R2_M,
    LINKAGE_SPRING_N_PER_M,
    N_JOINTS,
)

__all__ = [
    "R1_TOLERANCE_M",
    "SUPPORT_FRAME",
    "SupportLinkage",
    "linkage_force_n",
    "model_mass_kg",
    "shoulder_load_n",
]

#: How far outside Table II's r1 range a value may be and still be taken as the range's end
#: (the fit's r1 = F r2 / (k a) of a force at the range's end may round past it).
R1_TOLERANCE_M = 1e-9
#: The frame of :class:`ExoModel` the linkage's endpoint carries (Fig. 1: the exoskeleton's base).
SUPPORT_FRAME = "base"


def linkage_force_n(r1_m: float) -> float:
    """The linkage's vertical force at spring position ``r1_m``: F_g = k a r1 / r2, N."""
    return LINKAGE_SPRING_N_PER_M * LINKAGE_A_M * r1_m / LINKAGE_R2_M


def model_mass_kg(model: ExoModel) -> float:
    """Everything the shoulder and the linkage carry: the exoskeleton's parts (the base's too)
    and the strapped-in arm, kg."""
    exo = sum(p.mass_kg for p in model.parts)
    arm = 0.0 if model.load is None else model.load.total_mass_kg
    return float(exo + arm)


@dataclass(frozen=True)
class SupportLinkage:
    """The weight-support linkage set to spring position ``r1_m`` (Table II: 0.075-0.158 m;
    within :data:`R1_TOLERANCE_M` outside it is taken as the nearest end).

    Raises
    ------
    ValueError
        If ``r1_m`` is not a finite number in the linkage's range.
    """

    r1_m: float

    def __post_init__(self) -> None:
        lo, hi = LINKAGE_R1_RANGE_M
        r1 = check_range("support_r1_m", self.r1_m, lo - R1_TOLERANCE_M, hi + R1_TOLERANCE_M, "m")
        object.__setattr__(self, "r1_m", min(max(r1, lo), hi))

    @property
    def force_n(self) -> float:
        """F_g = k a r1 / r2, N (upward, constant over the linkage's travel)."""
        return linkage_force_n(self.r1_m)

    def joint_torques_nm(
        self, model: ExoModel, q_rad: ArrayLike, frame: str = SUPPORT_FRAME
    ) -> np.ndarray:
        """The linkage's torque on the joints at ``q_rad``: ``J_frame(q)^T (0, 0, F_g)``, N m.

        ``frame``: where F_g is applied, the base (Fig. 1) unless asked otherwise; another
        frame of :data:`controller.control.model.FRAME_NAMES` gives what F_g would do there
        (a what-if, not the device). Zero at the base of :class:`ExoModel`, which does not move
        with q (see the module doc): this is the computation, not an assumption of it. Uses a
        data of its own (the model's cached one is the tick's).
        """
        if frame not in FRAME_NAMES:
            raise ValueError(f"frame {frame!r} is unknown; allowed: {', '.join(FRAME_NAMES)}")
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q_rad {q!r} is not allowed; allowed: {N_JOINTS} finite angles")
        data = model.model.createData()
        frame_id = model.model.getFrameId(frame)
        jac = pin.computeFrameJacobian(
            model.model, data, q, frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        force = np.array([0.0, 0.0, self.force_n])
        return np.asarray(jac[:3].T @ force, dtype=float)

    def acts_on_fixed_base(self, model: ExoModel) -> bool:
        """Whether the frame it carries is fixed to the world in ``model`` (then its joint
        torque is zero in every pose and the plant need not evaluate it per tick)."""
        frame = model.model.frames[model.model.getFrameId(SUPPORT_FRAME)]
        return int(frame.parentJoint) == 0


def shoulder_load_n(model: ExoModel, support: SupportLinkage | None) -> float:
    """The static vertical force the patient's shoulder carries through the base, N.

    ``g m - F_g`` with m the exoskeleton plus arm (:func:`model_mass_kg`); without a linkage the
    whole weight. Negative: the linkage lifts more than the weight (the shoulder holds it down).
    Pose-independent in statics (the accelerations of a movement add ``m a_z`` of the centre of
    mass, not included).
    """
    weight = GRAVITY_M_S2 * model_mass_kg(model)
    force = 0.0 if support is None else support.force_n
    return weight - force
