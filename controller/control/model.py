"""Rigid-body model of the LIMPACT: a 4-DOF serial chain built with pinocchio.

The simulator integrates this model and the controller's gravity compensation evaluates it (with
deliberately wrong masses, see :data:`CONTROLLER_MASS_ERROR`). It replaces the paper's 20-joint,
18-body 20-sim model and its state reduction (Otten et al. 2015, Section III) by the reduced chain
directly; docs/model.md says what that leaves out.

Geometry (right arm). World frame: origin at the shoulder centre, x forward, y left, z up.
Joints in order, all axes through the shoulder centre except the elbow's:

* q1 shoulder abduction about -x (fixed in the base): the arm swings out to -y and up;
* q2 shoulder flexion about -y of the abduction link: the arm swings forward and up;
* q3 shoulder internal rotation about +z of the flexion link, the upper-arm long axis pointing
  from the elbow to the shoulder: with the elbow flexed the hand swings towards the trunk;
* q4 elbow flexion about -y of the upper arm, at (0, 0, -upper_arm_m): the forearm swings
  forward and up.

At q = 0 the arm hangs straight down, elbow extended, and every body frame is aligned with the
world frame; the wrist is at (0, 0, -(upper_arm_m + forearm_m)). Pinocchio joint limits are the
device ROM (``device.ROM_MIN_RAD``/``ROM_MAX_RAD``), the effort limit ``device.MAX_TORQUE_NM``.

Bodies: ``abduction_link`` (moved by q1), ``flexion_link`` (q2), ``upper_arm`` (q3), ``forearm``
(q4); ``base`` is fixed and carries motor 1, which therefore loads no joint. Frames with those
names, plus ``elbow`` (on the upper arm, at the elbow axis) and ``wrist`` (end of the forearm), are
in the pinocchio model for the 3D view. The mass table (:func:`exo_mass_table`) puts 8.0 kg in
total, 4.0 kg of it in the four 1 kg motors, and 7.0 kg on the moving bodies; the layout was
chosen so that the wrist force of the paper's gravity test (Section V-D), evaluated with
:func:`gravity_test_forces` over :data:`GRAVITY_TEST_POSES_RAD`, is about 45 +/- 6 N.

The per-tick calls (:meth:`ExoModel.gravity`, :meth:`ExoModel.forward_dynamics`) are one
pinocchio call each on a cached ``data``; they do not check that q lies inside the ROM (the
simulated plant may pass it) nor that the values are finite: reject non-finite input before the
real-time path.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from controller.anthropometry import ArmLoad, SegmentLoad, _check_lengths, rescue_dummy_arm
from controller.checks import check_range
from controller.device import (
    JOINT_NAMES,
    MAX_TORQUE_NM,
    N_JOINTS,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
)

__all__ = [
    "BODY_NAMES",
    "CONTROLLER_MASS_ERROR",
    "FRAME_NAMES",
    "FRAME_PARENT",
    "GRAVITY_M_S2",
    "GRAVITY_TEST_POSES_RAD",
    "JOINT_AXES",
    "JOINT_VELOCITY_LIMIT_RAD_S",
    "MASS_SCALE_RANGE",
    "MOVING_BODY_NAMES",
    "ArmLoad",
    "ExoModel",
    "MassPart",
    "exo_mass_table",
    "gravity_test_forces",
    "rescue_dummy_arm",
    "wrist_vertical_force",
]

GRAVITY_M_S2 = 9.81

BODY_NAMES = ("base", "abduction_link", "flexion_link", "upper_arm", "forearm")
MOVING_BODY_NAMES = BODY_NAMES[1:]
FRAME_NAMES = (*BODY_NAMES, "elbow", "wrist")
# The kinematic tree for the 3D view (scene names such as /exo/.../upper_arm/forearm).
FRAME_PARENT: dict[str, str | None] = {
    "base": None,
    "abduction_link": "base",
    "flexion_link": "abduction_link",
    "upper_arm": "flexion_link",
    "elbow": "upper_arm",
    "forearm": "upper_arm",
    "wrist": "forearm",
}

# Joint axes in the parent body's frame (= world axes at q = 0), see the module docstring.
JOINT_AXES = np.array(
    [
        [-1.0, 0.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, -1.0, 0.0],
    ]
)
JOINT_AXES.setflags(write=False)

# Choice: the paper reports 6.5 rad/s reached with the dummy strapped in; the model's velocity
# limit (used by nothing in the dynamics) is set a little above it.
JOINT_VELOCITY_LIMIT_RAD_S = 10.0

# Allowed per-body mass scale factors of a deliberately wrong model.
MASS_SCALE_RANGE = (0.5, 2.0)

# The controller's model for the gravity-compensation test: everything proximal to the elbow
# 10 % too heavy, the forearm 10 % too light (factors applied to the exoskeleton's own parts).
# A plain dict (it goes into JSON results); copy it before changing it.
CONTROLLER_MASS_ERROR: dict[str, float] = {
    "abduction_link": 1.10,
    "flexion_link": 1.10,
    "upper_arm": 1.10,
    "forearm": 0.90,
}

# Poses of the gravity test (deg, converted below): five upper-arm directions from forward
# flexion to side abduction, the upper arm turned out a little so that the forearm is lifted,
# each with the elbow at 90 and at 125 deg.
_GRAVITY_TEST_POSES_DEG = [
    (0.0, 80.0, -30.0, 90.0),
    (0.0, 80.0, -30.0, 125.0),
    (0.0, 75.0, -30.0, 90.0),
    (0.0, 75.0, -30.0, 125.0),
    (30.0, 60.0, -30.0, 90.0),
    (30.0, 60.0, -30.0, 125.0),
    (60.0, 30.0, -30.0, 90.0),
    (60.0, 30.0, -30.0, 125.0),
    (90.0, 0.0, -45.0, 90.0),
    (90.0, 0.0, -45.0, 125.0),
]
GRAVITY_TEST_POSES_RAD = np.deg2rad(np.array(_GRAVITY_TEST_POSES_DEG))
GRAVITY_TEST_POSES_RAD.setflags(write=False)

# Below this |J_z| (m/rad) the wrist cannot move vertically and the wrist force is undefined.
_MIN_VERTICAL_JACOBIAN_M = 1e-4


@dataclass(frozen=True)
class MassPart:
    """One lumped mass of the exoskeleton.

    Attributes
    ----------
    name : what it is
    body : one of ``BODY_NAMES``
    mass_kg : mass (kg)
    com_m : centre of mass in the body frame (m); body frames are world-aligned at q = 0
    inertia_kgm2 : principal moments of inertia about the centre of mass, along the body axes
        (kg m^2)
    """

    name: str
    body: str
    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kgm2: tuple[float, float, float]


def _box(mass: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (
        mass * (sy**2 + sz**2) / 12.0,
        mass * (sx**2 + sz**2) / 12.0,
        mass * (sx**2 + sy**2) / 12.0,
    )


def _cylinder(mass: float, radius: float, length: float, axis: int) -> tuple[float, float, float]:
    across = mass * (3.0 * radius**2 + length**2) / 12.0
    moments = [across, across, across]
    moments[axis] = 0.5 * mass * radius**2
    return (moments[0], moments[1], moments[2])


def _ring_z(mass: float, radius: float, width: float) -> tuple[float, float, float]:
    across = 0.5 * mass * radius**2 + mass * width**2 / 12.0
    return (across, across, mass * radius**2)


_MOTOR_KG = 1.0
_MOTOR_RADIUS_M = 0.045
_MOTOR_LENGTH_M = 0.08


def _motor(name: str, body: str, com: tuple[float, float, float], axis: int) -> MassPart:
    inertia = _cylinder(_MOTOR_KG, _MOTOR_RADIUS_M, _MOTOR_LENGTH_M, axis)
    return MassPart(name, body, _MOTOR_KG, com, inertia)


def exo_mass_table(upper_arm_m: float = 0.30, forearm_m: float = 0.22) -> tuple[MassPart, ...]:
    """The exoskeleton's lumped masses for the given segment lengths (8.0 kg in total).

    The positions are choices (the paper gives only the totals: 8 kg, of which 4 kg are the four
    1 kg motors). The structure sits on the lateral (-y) side of the arm; parts along a segment
    move with its length. docs/model.md has the table and the reasoning.

    Parameters
    ----------
    upper_arm_m : shoulder centre to elbow axis (m), 0.261-0.338
    forearm_m : elbow axis to wrist (m), 0.177-0.261

    Raises
    ------
    ValueError
        If a length is outside the device's adjustable range.
    """
    lu, lf = _check_lengths(upper_arm_m, forearm_m)
    return (
        # Submodel 1: q1 is driven directly, its motor sits on the base behind the shoulder.
        _motor("motor 1 (abduction)", "base", (-0.15, 0.0, 0.0), axis=0),
        _motor("motor 2 (flexion)", "abduction_link", (-0.02, -0.14, 0.06), axis=1),
        MassPart(
            "flexion four-bar linkage and bracket",
            "abduction_link",
            0.15,
            (0.0, -0.12, 0.0),
            _box(0.15, 0.04, 0.03, 0.15),
        ),
        _motor("motor 3 (rotation)", "flexion_link", (0.0, -0.10, -0.10), axis=2),
        MassPart(
            "rotation mechanism (submodel 3 linkage)",
            "flexion_link",
            0.25,
            (0.0, -0.08, -0.10),
            _box(0.25, 0.08, 0.04, 0.12),
        ),
        MassPart(
            "upper-arm profile, length slide and two braces",
            "upper_arm",
            0.60,
            (0.0, -0.05, -0.5 * lu),
            _box(0.60, 0.04, 0.04, lu),
        ),
        _motor("motor 4 (elbow)", "upper_arm", (0.0, -0.08, -lu), axis=1),
        MassPart(
            "elbow alignment mechanism",
            "forearm",
            2.00,
            (0.0, -0.06, -0.07),
            _box(2.00, 0.10, 0.04, 0.14),
        ),
        MassPart(
            "forearm profile, length slide and proximal brace",
            "forearm",
            0.40,
            (0.0, -0.04, -0.5 * lf),
            _box(0.40, 0.04, 0.04, lf),
        ),
        MassPart(
            "pro/supination bearing, distal brace and handle",
            "forearm",
            0.60,
            (0.0, 0.0, -0.9 * lf),
            _ring_z(0.60, 0.06, 0.04),
        ),
    )


def _check_mass_scale(mass_scale: Mapping[str, float] | None) -> dict[str, float]:
    scale = dict.fromkeys(BODY_NAMES, 1.0)
    if mass_scale is None:
        return scale
    if not isinstance(mass_scale, Mapping):
        raise ValueError(
            f"mass_scale {mass_scale!r} is not a mapping; allowed: {{body name: factor}}"
        )
    for body, factor in mass_scale.items():
        if body not in scale:
            raise ValueError(
                f"mass_scale key {body!r} is unknown; allowed: {', '.join(BODY_NAMES)}"
            )
        scale[body] = check_range(f"mass_scale[{body!r}]", factor, *MASS_SCALE_RANGE)
    return scale


def _check_load(load: ArmLoad | None, lu: float, lf: float) -> None:
    if load is None:
        return
    if not isinstance(load, ArmLoad):
        raise ValueError(f"load {load!r} is not an ArmLoad; allowed: ArmLoad or None")
    # The exoskeleton is adjusted to the arm, so the lengths must agree.
    tol_m = 1e-3
    for name, seg, length in (("upper_arm", load.upper_arm, lu), ("forearm", load.forearm, lf)):
        if abs(seg.length_m - length) > tol_m:
            raise ValueError(
                f"load.{name}.length_m {seg.length_m:g} m does not match {name}_m {length:g} m; "
                f"allowed difference <= {tol_m:g} m (build the model with the arm's lengths)"
            )


def _segment_inertia(seg: SegmentLoad) -> pin.Inertia:
    transverse, axial = seg.inertia_com_kgm2, seg.axial_inertia_kgm2
    return pin.Inertia(
        seg.mass_kg,
        np.array([0.0, 0.0, -seg.com_from_proximal_m]),
        np.diag([transverse, transverse, axial]),
    )


def _as_joint_vector(x: object, name: str) -> np.ndarray:
    # Fast path: what the tick passes (a preallocated float64 (4,) array) goes straight through.
    if (
        type(x) is np.ndarray
        and x.dtype == np.float64
        and x.shape == (N_JOINTS,)
        and x.flags.c_contiguous
    ):
        return x
    if x is None:
        raise ValueError(f"{name} None is not an array of numbers")
    try:
        arr = np.ascontiguousarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} {x!r} is not an array of numbers") from None
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} has shape {arr.shape}; allowed shape ({N_JOINTS},)")
    return arr


class ExoModel:
    """The LIMPACT as a pinocchio model with a cached ``data``, optionally carrying an arm.

    Parameters
    ----------
    upper_arm_m : shoulder centre to elbow axis (m), 0.261-0.338
    forearm_m : elbow axis to wrist (m), 0.177-0.261
    load : arm strapped in (added rigidly to the upper-arm and forearm bodies), or None. Its
        segment lengths must match ``upper_arm_m`` and ``forearm_m`` within 1 mm.
    mass_scale : per-body factors (keys from ``BODY_NAMES``, values 0.5-2.0) applied to the
        exoskeleton's own masses and inertias, not to the load; e.g. ``CONTROLLER_MASS_ERROR``.

    Attributes
    ----------
    model, data : the pinocchio model and its cached data (not thread safe: one user each)
    parts : the exoskeleton's masses after scaling (:class:`MassPart`)
    wrist_frame_id : pinocchio frame index of ``wrist``

    Raises
    ------
    ValueError
        If a length, the load or a scale factor is not allowed.
    """

    def __init__(
        self,
        upper_arm_m: float = 0.30,
        forearm_m: float = 0.22,
        load: ArmLoad | None = None,
        mass_scale: Mapping[str, float] | None = None,
    ) -> None:
        lu, lf = _check_lengths(upper_arm_m, forearm_m)
        scale = _check_mass_scale(mass_scale)
        _check_load(load, lu, lf)
        self.upper_arm_m = lu
        self.forearm_m = lf
        self.load = load
        self.mass_scale = scale
        self.parts = tuple(
            MassPart(
                p.name,
                p.body,
                p.mass_kg * scale[p.body],
                p.com_m,
                (
                    p.inertia_kgm2[0] * scale[p.body],
                    p.inertia_kgm2[1] * scale[p.body],
                    p.inertia_kgm2[2] * scale[p.body],
                ),
            )
            for p in exo_mass_table(lu, lf)
        )
        self.model = self._build()
        self.data = self.model.createData()
        self._frame_ids = {name: self.model.getFrameId(name) for name in FRAME_NAMES}
        self.wrist_frame_id = self._frame_ids["wrist"]

    def _build(self) -> pin.Model:
        model = pin.Model()
        model.name = "limpact"
        model.gravity = pin.Motion(np.array([0.0, 0.0, -GRAVITY_M_S2, 0.0, 0.0, 0.0]))
        identity = pin.SE3.Identity()
        base_frame = model.addFrame(pin.Frame("base", 0, 0, identity, pin.FrameType.FIXED_JOINT))
        placements = [identity, identity, identity]
        placements.append(pin.SE3(np.eye(3), np.array([0.0, 0.0, -self.upper_arm_m])))
        joint_ids: dict[str, int] = {}
        parent_joint, parent_frame = 0, base_frame
        for i, body in enumerate(MOVING_BODY_NAMES):
            axis = JOINT_AXES[i]
            joint_model = (
                pin.JointModelRZ() if axis[2] == 1.0 else pin.JointModelRevoluteUnaligned(axis)
            )
            jid = model.addJoint(
                parent_joint,
                joint_model,
                placements[i],
                JOINT_NAMES[i],
                np.array([MAX_TORQUE_NM]),
                np.array([JOINT_VELOCITY_LIMIT_RAD_S]),
                np.array([ROM_MIN_RAD[i]]),
                np.array([ROM_MAX_RAD[i]]),
            )
            joint_frame = model.addJointFrame(jid, parent_frame)
            parent_frame = model.addBodyFrame(body, jid, identity, joint_frame)
            joint_ids[body] = jid
            parent_joint = jid
        for part in self.parts:
            if part.body == "base":
                continue  # fixed to the support linkage: loads no joint
            inertia = pin.Inertia(part.mass_kg, np.array(part.com_m), np.diag(part.inertia_kgm2))
            model.appendBodyToJoint(joint_ids[part.body], inertia, identity)
        if self.load is not None:
            model.appendBodyToJoint(
                joint_ids["upper_arm"], _segment_inertia(self.load.upper_arm), identity
            )
            model.appendBodyToJoint(
                joint_ids["forearm"], _segment_inertia(self.load.forearm), identity
            )
        model.addFrame(
            pin.Frame(
                "elbow",
                joint_ids["upper_arm"],
                model.getFrameId("upper_arm"),
                placements[3],
                pin.FrameType.OP_FRAME,
            )
        )
        model.addFrame(
            pin.Frame(
                "wrist",
                joint_ids["forearm"],
                model.getFrameId("forearm"),
                pin.SE3(np.eye(3), np.array([0.0, 0.0, -self.forearm_m])),
                pin.FrameType.OP_FRAME,
            )
        )
        return model

    # --- per-tick calls: one pinocchio call each -------------------------------------------

    def gravity(self, q: ArrayLike) -> np.ndarray:
        """Generalized gravity G(q) (N m), shape (4,): the torques that hold the pose.

        ``q`` (rad) should be a float64 (4,) array (the fast path); other array-likes are
        converted, a wrong size raises ``ValueError``. Returns a new array.
        """
        try:  # the tick's float64 (4,) arrays go straight to pinocchio
            result: np.ndarray = pin.computeGeneralizedGravity(self.model, self.data, q)
            return result
        except (TypeError, ValueError):  # wrong type or size: convert, or say what is wrong
            result = pin.computeGeneralizedGravity(self.model, self.data, _as_joint_vector(q, "q"))
            return result

    def forward_dynamics(self, q: ArrayLike, v: ArrayLike, tau: ArrayLike) -> np.ndarray:
        """Joint accelerations (rad/s^2), shape (4,), from angles, velocities and torques (ABA).

        Parameters
        ----------
        q : joint angles (rad); v : joint velocities (rad/s); tau : joint torques (N m)
        """
        try:
            result: np.ndarray = pin.aba(self.model, self.data, q, v, tau)
            return result
        except (TypeError, ValueError):
            result = pin.aba(
                self.model,
                self.data,
                _as_joint_vector(q, "q"),
                _as_joint_vector(v, "v"),
                _as_joint_vector(tau, "tau"),
            )
            return result

    # --- other dynamics and kinematics -----------------------------------------------------

    def mass_matrix(self, q: ArrayLike) -> np.ndarray:
        """Joint-space mass matrix M(q) (kg m^2), shape (4, 4), symmetric."""
        # pinocchio's Python binding fills both triangles (the C++ call only the upper one);
        # tests/controller/control/test_model.py checks the symmetry.
        result: np.ndarray = pin.crba(self.model, self.data, _as_joint_vector(q, "q"))
        return result

    def nonlinear_effects(self, q: ArrayLike, v: ArrayLike) -> np.ndarray:
        """Coriolis, centrifugal and gravity torques C(q, v) v + G(q) (N m), shape (4,)."""
        result: np.ndarray = pin.nonLinearEffects(
            self.model, self.data, _as_joint_vector(q, "q"), _as_joint_vector(v, "v")
        )
        return result

    def wrist_position(self, q: ArrayLike) -> np.ndarray:
        """Position of the wrist frame in the world frame (m), shape (3,)."""
        pin.forwardKinematics(self.model, self.data, _as_joint_vector(q, "q"))
        placement = pin.updateFramePlacement(self.model, self.data, self.wrist_frame_id)
        return np.array(placement.translation)

    def wrist_jacobian(self, q: ArrayLike) -> np.ndarray:
        """Translational Jacobian of the wrist point, world-aligned (m/rad), shape (3, 4)."""
        jac = pin.computeFrameJacobian(
            self.model,
            self.data,
            _as_joint_vector(q, "q"),
            self.wrist_frame_id,
            pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        )
        return np.array(jac[:3])

    def frame_placements(self, q: ArrayLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World placement of every named frame (``FRAME_NAMES``), for the 3D view.

        Returns
        -------
        dict
            name -> (position (3,) in m, orientation as a unit quaternion (w, x, y, z)).
        """
        pin.framesForwardKinematics(self.model, self.data, _as_joint_vector(q, "q"))
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name, fid in self._frame_ids.items():
            placement = self.data.oMf[fid]
            xyzw = pin.Quaternion(placement.rotation).coeffs()
            wxyz = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
            out[name] = (np.array(placement.translation), wxyz)
        return out

    # --- masses ------------------------------------------------------------------------------

    def total_mass_kg(self) -> float:
        """Everything the model knows of (kg): the exoskeleton, base included, plus the load."""
        exo = sum(p.mass_kg for p in self.parts)
        return exo + (self.load.total_mass_kg if self.load is not None else 0.0)

    def joint_loading_mass_kg(self) -> float:
        """Mass on the moving bodies (kg): the total without the base (motor 1)."""
        return float(pin.computeTotalMass(self.model))

    def body_mass_kg(self, body: str) -> float:
        """Exoskeleton mass of one body (kg), load excluded; ``body`` from ``BODY_NAMES``."""
        if body not in BODY_NAMES:
            raise ValueError(f"body {body!r} is unknown; allowed: {', '.join(BODY_NAMES)}")
        return sum(p.mass_kg for p in self.parts if p.body == body)


def wrist_vertical_force(model: ExoModel, q: ArrayLike, tau_residual: ArrayLike) -> float:
    """Vertical wrist force that statically balances a residual joint torque (N).

    Solves ``J_z(q)^T f_z = tau_residual`` in the least-squares sense, with ``J_z`` the z row of
    the wrist point's world translational Jacobian, i.e. ``f_z = J_z . tau / (J_z . J_z)``. With
    ``tau_residual = G(q) - tau_motors`` this is what a scale under (or a hanging scale at) the
    wrist reads: positive means the wrist is pushed up.

    Parameters
    ----------
    model : the plant
    q : joint angles (rad), shape (4,)
    tau_residual : residual joint torques (N m), shape (4,)

    Raises
    ------
    ValueError
        If an array has the wrong shape, or the wrist cannot move vertically at ``q`` (e.g. the
        arm hanging straight down), where the force is undefined.
    """
    tau = _as_joint_vector(tau_residual, "tau_residual")
    jz = model.wrist_jacobian(q)[2]
    norm2 = float(jz @ jz)
    if norm2 < _MIN_VERTICAL_JACOBIAN_M**2:
        raise ValueError(
            f"q {np.asarray(q).tolist()} leaves the wrist no vertical motion "
            f"(|J_z| = {np.sqrt(norm2):.2e} m/rad); allowed: poses with |J_z| >= "
            f"{_MIN_VERTICAL_JACOBIAN_M:g} m/rad"
        )
    return float(jz @ tau) / norm2


def gravity_test_forces(
    plant: ExoModel,
    compensation: ExoModel | None = None,
    poses_rad: ArrayLike = GRAVITY_TEST_POSES_RAD,
) -> np.ndarray:
    """Wrist forces of the paper's gravity test (Section V-D), one per pose (N).

    Parameters
    ----------
    plant : the true exoskeleton
    compensation : the controller's model whose G(q) the motors apply, or None for the test
        without gravity compensation (motor torques zero)
    poses_rad : poses (rad), shape (n, 4); default ``GRAVITY_TEST_POSES_RAD``

    Returns
    -------
    numpy.ndarray
        ``wrist_vertical_force`` of ``G_plant(q) - G_compensation(q)`` at each pose, shape (n,).
    """
    poses = np.asarray(poses_rad, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != N_JOINTS or poses.shape[0] == 0:
        raise ValueError(
            f"poses_rad has shape {poses.shape}; allowed shape (n, {N_JOINTS}), n >= 1"
        )
    forces = np.empty(poses.shape[0])
    for i, q in enumerate(poses):
        q = np.ascontiguousarray(q)
        residual = plant.gravity(q)
        if compensation is not None:
            residual = residual - compensation.gravity(q)
        forces[i] = wrist_vertical_force(plant, q, residual)
    return forces
