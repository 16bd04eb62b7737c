"""The endpoint accuracy test of Section V-E on the simulated LIMPACT (``limpact sim endpoint``).

In the paper the wrist endpoint is fixed by a ball joint to a linear guidance rail (THK SRS15WN)
placed at various positions and orientations; the LIMPACT runs in zero-impedance mode with gravity
compensation while an operator moves the endpoint along the rail; the endpoint is estimated from
the angle sensors through the kinematic model, a straight line is fitted through the estimates by
SVD, and the standard deviation of the points' distance to that line is 0.7-4.3 mm (mean 2.4 mm)
over 28 rail placements.

Here the same test runs in CLOSED LOOP, through the one controller
(:class:`~controller.control.tick.Controller`, in the station's zero-impedance mode with gravity
compensation) driving the simulated plant (:func:`~controller.sim.runner.build_simulation`):

* rail placements (:func:`rail_placements`): a start pose drawn inside the ROM and a random
  direction, kept only if the whole segment (150-250 mm) is reachable with every joint at least
  10 deg inside its ROM (clear of the safety layer's 5 deg soft walls) and away from singular
  poses; all drawn reproducibly from the seed;
* the rail: each tick the TRUE endpoint's offset from the rail axis is pushed back by a stiff
  spring-damper (the rail, the ball joint and the device's structure in series), the operator's
  hand pulls the carriage along the rail through one cycloid out and one back, and the sum acts
  on the plant's joints as ``J_true^T F`` (``SimBackend.tau_ext_nm``); the controller sees only
  its sensors;
* the TRUE device differs from the NOMINAL model the estimate uses by a seeded model error that
  the lab would not know (:class:`Tolerances`, :func:`draw_device`): segment lengths (the length
  slides' setting), joint axis positions and directions (machining and assembly tolerance),
  joint zero offsets (zero-pose calibration and the potentiometer initialisation of the
  encoders), joint angle scales (the pulley drive between motor and encoder), and the
  compliance of the structure under the rail force. The rigid-body dynamics of the plant keep
  the nominal geometry (mm-level changes of the geometry change the dynamics negligibly); the
  error acts where it matters, in the kinematics of the constraint;
* the estimate: the controller's own joint angle (motor encoder minus spring-deflection encoder,
  :mod:`controller.sim.sensors`: quantised to one of 80 000 pulses, deflection noise) through the
  nominal pinocchio model (:meth:`~controller.control.model.ExoModel.wrist_position`);
* the fit (:func:`fit_line`): an SVD of the centred points; ``deviation_mm`` is the standard
  deviation of the points' distance to the fitted line, the paper's measure.

Nothing is calibrated on this test (``"predicted": true``). What the model leaves out - the elbow
alignment mechanism's passive translations and their two sensors (the paper's q21, q22), the play
of the linkages' bearings, the shoulder alignment - is listed in docs/plant.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from controller.checks import check_int_range, check_range
from controller.control.model import CONTROLLER_MASS_ERROR, JOINT_AXES, ExoModel
from controller.design.experiments import ExperimentTrippedError
from controller.device import DT_S, JOINT_NAMES, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.protocols.signals import cycloid_shape
from controller.sim.runner import Simulation, build_simulation
from controller.sim.sensors import SensorModel

__all__ = [
    "PAPER_ENDPOINT",
    "RAIL_STIFFNESS_N_PER_M",
    "TOLERANCES",
    "DeviceError",
    "LineFit",
    "Rail",
    "Tolerances",
    "TrueKinematics",
    "draw_device",
    "endpoint",
    "fit_line",
    "plot_endpoint",
    "rail_placements",
]

#: Section V-E: standard deviation of the distance to the fitted line over 28 measurements.
PAPER_ENDPOINT = {"deviation_mm_min": 0.7, "deviation_mm_max": 4.3, "deviation_mm_mean": 2.4}
PAPER_LINES = 28

# The rail (THK SRS15WN carriage on its rail) and the ball joint are stiff next to the device:
# the spring that keeps the simulated endpoint on the rail stands for them (1 N/um; the real
# carriage is stiffer, but in series with the structure's compliance the value hardly matters:
# the endpoint's offset it allows under the rail force, reported per line as
# ``true_path_deviation_mm``, is at most about 0.02 mm). The explicit 1 kHz coupling stays
# stable up to at least 3e6 N/m with this damping.
RAIL_STIFFNESS_N_PER_M = 1.0e6
RAIL_DAMPING_N_S_PER_M = 300.0
# The operator's hand pulling the carriage along the rail (a person's hand-arm stiffness while
# guiding, of the order of 0.3-1 N/mm), and the movement: one cycloid out, one back.
HAND_STIFFNESS_N_PER_M = 600.0
HAND_DAMPING_N_S_PER_M = 40.0
MOVE_TIME_S = 1.5
SETTLE_TIME_S = 0.3
RAIL_LENGTH_RANGE_M = (0.150, 0.250)
# Rail placements keep every joint this far inside its ROM (the soft walls act at 5 deg).
ROM_CLEARANCE_RAD = math.radians(10.0)
# ... and the wrist this far from singular poses: smallest singular value of the 3x4 Jacobian.
MIN_SINGULAR_VALUE_M = 0.08
_MAX_PLACEMENT_DRAWS = 20_000


@dataclass(frozen=True)
class Tolerances:
    """Half-widths of the uniform model error of the true device (SI units).

    Attributes
    ----------
    length_m : each segment length (upper arm, forearm) as set on its length slide and entered
        in the model; the slides are read on a mm scale.
    axis_position_m : position of each joint axis (each of x, y, z); ISO 2768-1 class m gives
        +/-0.5 mm for 120-400 mm features.
    axis_direction_rad : direction of each joint axis (two tilts); ISO 2768-1 class m gives
        +/-20' (0.33 deg) for 50-120 mm legs.
    angle_offset_rad : each joint's zero: the zero-pose calibration with an inclinometer
        (0.1-0.2 deg) plus the potentiometer initialisation of the incremental encoder
        (the simulated potentiometer's calibration residual is 0.5-1.2 mrad).
    angle_scale : relative error of each joint's angle scale: the motor encoder reads the motor
        through a pulley drive whose ratio is the ratio of two machined diameters (IT7 on a
        20 mm pulley is 0.1 %; the cable's effective radius adds as much).
    compliance_m_per_n : endpoint compliance of the structure (isotropic, lumped at the
        endpoint), in series with the rail: beam theory for the 40 x 40 x 2 mm aluminium profiles
        over the 0.52 m arm gives 0.009 mm/N; the length slides, bolted joints and bearings are
        taken to triple it (a choice, no measurement is published).
    """

    length_m: float = 1.0e-3
    axis_position_m: float = 0.5e-3
    axis_direction_rad: float = math.radians(20.0 / 60.0)
    angle_offset_rad: float = math.radians(0.25)
    angle_scale: float = 2.0e-3
    compliance_m_per_n: float = 3.0e-5

    def scaled(self, factor: float) -> Tolerances:
        """All tolerances times ``factor`` (0 gives the nominal device, a rigid one)."""
        check_range("error scale", factor, 0.0, 100.0)
        return Tolerances(**{k: v * factor for k, v in asdict(self).items()})


TOLERANCES = Tolerances()


@dataclass(frozen=True)
class DeviceError:
    """One drawn true device: its differences from the nominal model (SI units)."""

    upper_arm_m: float
    forearm_m: float
    axis_offset_m: np.ndarray  # (4, 3): each joint's placement offset in its parent frame
    axis_tilt_rad: np.ndarray  # (4, 2): tilts of each axis about two axes normal to it
    angle_offset_rad: np.ndarray  # (4,): true angle = measured angle * (1 + scale) + offset
    angle_scale: np.ndarray  # (4,)
    compliance_m_per_n: float

    def describe(self) -> dict[str, Any]:
        """JSON-ready summary in mm and deg."""
        return {
            "upper_arm_error_mm": 1000.0 * self.upper_arm_m,
            "forearm_error_mm": 1000.0 * self.forearm_m,
            "axis_offset_mm": (1000.0 * self.axis_offset_m).round(3).tolist(),
            "axis_tilt_deg": np.rad2deg(self.axis_tilt_rad).round(3).tolist(),
            "angle_offset_deg": np.rad2deg(self.angle_offset_rad).round(3).tolist(),
            "angle_scale_pct": (100.0 * self.angle_scale).round(4).tolist(),
            "compliance_mm_per_n": 1000.0 * self.compliance_m_per_n,
        }


def draw_device(rng: np.random.Generator, tol: Tolerances = TOLERANCES) -> DeviceError:
    """A true device drawn uniformly within the tolerances."""

    def u(half: float, shape: tuple[int, ...]) -> np.ndarray:
        out: np.ndarray = rng.uniform(-half, half, shape) if half > 0 else np.zeros(shape)
        return out

    lengths = u(tol.length_m, (2,))
    return DeviceError(
        upper_arm_m=float(lengths[0]),
        forearm_m=float(lengths[1]),
        axis_offset_m=u(tol.axis_position_m, (N_JOINTS, 3)),
        axis_tilt_rad=u(tol.axis_direction_rad, (N_JOINTS, 2)),
        angle_offset_rad=u(tol.angle_offset_rad, (N_JOINTS,)),
        angle_scale=u(tol.angle_scale, (N_JOINTS,)),
        compliance_m_per_n=float(tol.compliance_m_per_n),
    )


def _tilted(axis: np.ndarray, tilt: np.ndarray) -> np.ndarray:
    """``axis`` turned by two small tilts about two unit vectors normal to it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n1 = np.cross(axis, helper)
    n1 /= np.linalg.norm(n1)
    n2 = np.cross(axis, n1)
    rot = pin.exp3(tilt[0] * n1) @ pin.exp3(tilt[1] * n2)
    out: np.ndarray = rot @ axis
    out /= np.linalg.norm(out)
    return out


class TrueKinematics:
    """Kinematics of a true device: the nominal chain of :mod:`controller.control.model` with the
    drawn errors (a kinematics-only pinocchio model; angles are the measured joint angles).
    """

    def __init__(self, upper_arm_m: float, forearm_m: float, error: DeviceError | None) -> None:
        lu, lf = upper_arm_m, forearm_m
        offsets = np.zeros((N_JOINTS, 3))
        tilts = np.zeros((N_JOINTS, 2))
        self.angle_offset_rad = np.zeros(N_JOINTS)
        self.angle_gain = np.ones(N_JOINTS)
        if error is not None:
            lu += error.upper_arm_m
            lf += error.forearm_m
            offsets = error.axis_offset_m
            tilts = error.axis_tilt_rad
            self.angle_offset_rad = np.asarray(error.angle_offset_rad, dtype=float)
            self.angle_gain = 1.0 + np.asarray(error.angle_scale, dtype=float)
        model = pin.Model()
        parent = 0
        for i in range(N_JOINTS):
            base = np.array([0.0, 0.0, -lu]) if i == 3 else np.zeros(3)
            axis = _tilted(JOINT_AXES[i].astype(float), tilts[i])
            placement = pin.SE3(np.eye(3), base + offsets[i])
            parent = model.addJoint(
                parent, pin.JointModelRevoluteUnaligned(axis), placement, JOINT_NAMES[i]
            )
        self.model = model
        self.frame_id = model.addFrame(
            pin.Frame(
                "wrist",
                parent,
                0,
                pin.SE3(np.eye(3), np.array([0.0, 0.0, -lf])),
                pin.FrameType.OP_FRAME,
            )
        )
        self.data = model.createData()

    def wrist(self, q_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True endpoint (m) and its translational Jacobian with respect to the measured angles
        (m/rad, (3, 4)) at the measured angles ``q_rad``."""
        q = np.asarray(q_rad, dtype=float) * self.angle_gain + self.angle_offset_rad
        jac = pin.computeFrameJacobian(
            self.model, self.data, q, self.frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        pos = np.array(self.data.oMf[self.frame_id].translation)
        return pos, np.array(jac[:3]) * self.angle_gain  # d(true angle)/d(measured) = gain


@dataclass(frozen=True)
class Rail:
    """One rail placement: centre (m), unit direction, length (m), and the pose at its start."""

    centre_m: np.ndarray
    direction: np.ndarray
    length_m: float
    q_start_rad: np.ndarray

    def point(self, s_m: float) -> np.ndarray:
        """The point at rail coordinate ``s_m`` (0 at the centre)."""
        out: np.ndarray = self.centre_m + s_m * self.direction
        return out


def _ik_along(
    kin: TrueKinematics, q0: np.ndarray, target: np.ndarray, steps: int = 30
) -> np.ndarray | None:
    """Damped least-squares steps from ``q0`` to put the wrist on ``target``; None if it fails."""
    q = q0.copy()
    for _ in range(steps):
        p, jac = kin.wrist(q)
        err = target - p
        if float(np.linalg.norm(err)) < 1e-7:
            return q
        lam2 = 1e-6
        q = q + jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(3), err)
    p, _ = kin.wrist(q)
    return q if float(np.linalg.norm(target - p)) < 1e-6 else None


def _pose_ok(kin: TrueKinematics, q: np.ndarray) -> bool:
    lo = ROM_MIN_RAD + ROM_CLEARANCE_RAD
    hi = ROM_MAX_RAD - ROM_CLEARANCE_RAD
    if np.any(q < lo) or np.any(q > hi):
        return False
    _, jac = kin.wrist(q)
    return float(np.linalg.svd(jac, compute_uv=False)[-1]) >= MIN_SINGULAR_VALUE_M


def rail_placements(
    n: int, rng: np.random.Generator, kin: TrueKinematics, *, checkpoints: int = 21
) -> list[Rail]:
    """``n`` reachable rail placements drawn from ``rng``.

    Each: a pose uniform in the ROM (shrunk by :data:`ROM_CLEARANCE_RAD`), a direction uniform on
    the sphere, a length uniform in :data:`RAIL_LENGTH_RANGE_M`, the rail centred on the wrist;
    kept only if the wrist can follow the whole rail from the centre outwards (joint paths by
    damped least squares at ``checkpoints`` points) with every pose inside the shrunk ROM and
    away from singular poses. The start pose is the one at the rail's start (s = -length / 2).
    """
    rails: list[Rail] = []
    lo = ROM_MIN_RAD + ROM_CLEARANCE_RAD
    hi = ROM_MAX_RAD - ROM_CLEARANCE_RAD
    for _ in range(_MAX_PLACEMENT_DRAWS):
        if len(rails) == n:
            return rails
        q_mid = rng.uniform(lo, hi)
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        length = float(rng.uniform(*RAIL_LENGTH_RANGE_M))
        if not _pose_ok(kin, q_mid):
            continue
        centre, _ = kin.wrist(q_mid)
        half = checkpoints // 2
        ok = True
        q_start = q_mid
        for sign in (-1.0, 1.0):
            q = q_mid
            for k in range(1, half + 1):
                s = sign * 0.5 * length * k / half
                q_next = _ik_along(kin, q, centre + s * d)
                if q_next is None or not _pose_ok(kin, q_next):
                    ok = False
                    break
                q = q_next
            if not ok:
                break
            if sign < 0:
                q_start = q
        if ok:
            rails.append(Rail(centre, d, length, q_start))
    raise RuntimeError(f"found only {len(rails)} of {n} reachable rail placements")


@dataclass(frozen=True)
class LineFit:
    """A straight line fitted through points by SVD, and the points' distances to it."""

    centre_m: np.ndarray
    direction: np.ndarray
    distances_m: np.ndarray

    @property
    def deviation_m(self) -> float:
        """Standard deviation of the distances to the line (the paper's measure)."""
        return float(np.std(self.distances_m))

    @property
    def rms_m(self) -> float:
        """Root mean square of the distances to the line."""
        return float(np.sqrt(np.mean(self.distances_m**2)))


def fit_line(points_m: np.ndarray) -> LineFit:
    """Least-squares straight line through (n, 3) points: the centroid and the first right
    singular vector of the centred points; distances are perpendicular to that line."""
    pts = np.asarray(points_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError(f"points have shape {pts.shape}; allowed (n, 3) with n >= 2")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain a non-finite value; allowed: finite coordinates")
    centre = pts.mean(axis=0)
    centred = pts - centre
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0] / np.linalg.norm(vt[0])
    along = centred @ direction
    perp = centred - np.outer(along, direction)
    return LineFit(centre, direction, np.linalg.norm(perp, axis=1))


def _cycloid(s0: float, s1: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Rail coordinate (m) and its rate (m/s) along one cycloid from s0 to s1 over n ticks."""
    fraction, rate = cycloid_shape(n)
    h = s1 - s0
    return s0 + h * fraction, (h / (n * DT_S)) * rate


def _hand_profile(length_m: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Carriage reference along the rail (rail coordinate, rate) and the first moving tick."""
    settle = round(SETTLE_TIME_S / DT_S)
    move = round(MOVE_TIME_S / DT_S)
    half = 0.5 * length_m
    out_s, out_v = _cycloid(-half, half, move)
    back_s, back_v = _cycloid(half, -half, move)
    s = np.concatenate([np.full(settle, -half), out_s, back_s[1:], np.full(settle, -half)])
    v = np.concatenate([np.zeros(settle), out_v, back_v[1:], np.zeros(settle)])
    return s, v, settle


def _ideal_sensors(sim: Simulation) -> None:
    """Replace the plant's sensors by noise-free ones (the encoders still quantise)."""
    sim.backend.sensors = SensorModel(
        np.random.default_rng(0),
        encoder_noise_pulses=0.0,
        pot_noise_rad=0.0,
        pot_offset_rad=np.zeros(N_JOINTS),
        pressure_noise_pa=0.0,
    )


def _run_line(
    rail: Rail,
    kin: TrueKinematics,
    compliance_m_per_n: float,
    *,
    upper_arm_m: float,
    forearm_m: float,
    ideal_sensors: bool,
    seed: int,
) -> dict[str, Any]:
    """One rail: the closed loop in zero impedance with the wrist on the rail, logged."""
    sim = build_simulation(
        upper_arm_m=upper_arm_m,
        forearm_m=forearm_m,
        q0_rad=rail.q_start_rad,
        controller_mass_scale=CONTROLLER_MASS_ERROR,
        seed=seed,
    )
    if ideal_sensors:
        _ideal_sensors(sim)
    # Rail, ball joint and structure in series: the perpendicular spring the joints feel.
    k_perp = 1.0 / (1.0 / RAIL_STIFFNESS_N_PER_M + compliance_m_per_n)
    d = rail.direction
    proj = np.eye(3) - np.outer(d, d)
    s_ref, v_ref, first = _hand_profile(rail.length_m)
    n = s_ref.size
    backend = sim.backend
    q_plant = backend.q
    qd_plant = backend.qd
    q_meas = sim.controller.state.q_rad
    meas = np.empty((n, N_JOINTS))
    true_pts = np.empty((n, 3))
    rail_force = np.empty((n, 3))
    t_loop = time.perf_counter()
    for i in range(n):
        p, jac = kin.wrist(q_plant)
        v = jac @ qd_plant
        rel = p - rail.centre_m
        s = float(rel @ d)
        f_perp = proj @ (-k_perp * rel - RAIL_DAMPING_N_S_PER_M * v)
        f_hand = (
            HAND_STIFFNESS_N_PER_M * (s_ref[i] - s) + HAND_DAMPING_N_S_PER_M * (v_ref[i] - v @ d)
        ) * d
        backend.tau_ext_nm[:] = jac.T @ (f_perp + f_hand)
        true_pts[i] = p
        rail_force[i] = f_perp
        sim.step()  # the sensors read the state above; the controller measures it
        meas[i] = q_meas
        if sim.station.safety.latched_bits:
            raise ExperimentTrippedError(sim.station.describe_faults())
    wall_s = time.perf_counter() - t_loop
    moving = slice(first, n - first)
    # The endpoint where the structure's compliance has put it (what the rail holds): the rigid
    # chain's endpoint plus C F; the angles see only the rigid chain.
    return {
        "q_meas_rad": meas[moving],
        "true_rigid_m": true_pts[moving],
        "rail_force_n": rail_force[moving],
        "s_m": (true_pts[moving] - rail.centre_m) @ d,
        "ticks": n,
        "wall_s": wall_s,
    }


def endpoint(
    *,
    lines: int = PAPER_LINES,
    seed: int = 0,
    upper_arm_m: float = 0.30,
    forearm_m: float = 0.22,
    tolerances: Tolerances = TOLERANCES,
    ideal_sensors: bool = False,
    keep_points: bool = False,
) -> dict[str, Any]:
    """The endpoint accuracy test (Section V-E) in closed loop; a JSON-ready dict.

    Parameters
    ----------
    lines : rail placements, 2-100 (the paper's 28 by default)
    seed : seed of the true device's model error, the rail placements and the sensor noise
    upper_arm_m, forearm_m : nominal segment lengths (as the lab would enter them)
    tolerances : half-widths of the true device's model error (:class:`Tolerances`)
    ideal_sensors : noise-free sensors (the encoders still quantise), for the tests
    keep_points : also return the estimated points per line (``points_mm``), for the plot
    """
    lines = check_int_range("lines", lines, 2, 100)
    seed = check_int_range("seed", seed, 0, 2**31 - 1)
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, 0xE2D])
    device = draw_device(rng, tolerances)
    kin = TrueKinematics(upper_arm_m, forearm_m, device)
    nominal = ExoModel(upper_arm_m, forearm_m)
    rails = rail_placements(lines, rng, kin)
    rows: list[dict[str, Any]] = []
    sim_ticks, loop_wall_s = 0, 0.0
    paths: list[dict[str, Any]] = []
    for i, rail in enumerate(rails):
        run = _run_line(
            rail,
            kin,
            device.compliance_m_per_n,
            upper_arm_m=upper_arm_m,
            forearm_m=forearm_m,
            ideal_sensors=ideal_sensors,
            seed=seed * 1000 + i,
        )
        sim_ticks += run["ticks"]
        loop_wall_s += run["wall_s"]
        est = np.array([nominal.wrist_position(q) for q in run["q_meas_rad"]])
        fit = fit_line(est)
        # Where the endpoint truly was: the rigid chain's point plus the structure's deflection.
        true_pts = run["true_rigid_m"] + device.compliance_m_per_n * run["rail_force_n"]
        true_fit = fit_line(true_pts)
        force = np.linalg.norm(run["rail_force_n"], axis=1)
        miss = np.linalg.norm(est - true_pts, axis=1)
        cos = abs(float(fit.direction @ rail.direction))
        row = {
            "line": i + 1,
            "deviation_mm": 1000.0 * fit.deviation_m,
            "rms_mm": 1000.0 * fit.rms_m,
            "max_distance_mm": 1000.0 * float(fit.distances_m.max()),
            "true_path_deviation_mm": 1000.0 * true_fit.deviation_m,
            "max_estimate_error_mm": 1000.0 * float(miss.max()),
            "stroke_mm": 1000.0 * rail.length_m,
            "travel_mm": 1000.0 * float(np.ptp(run["s_m"])),
            "centre_mm": (1000.0 * rail.centre_m).round(1).tolist(),
            "direction": rail.direction.round(4).tolist(),
            "fit_angle_deg": math.degrees(math.acos(min(1.0, cos))),
            "start_deg": np.rad2deg(rail.q_start_rad).round(1).tolist(),
            "max_rail_force_n": float(force.max()),
            "samples": int(est.shape[0]),
        }
        rows.append(row)
        if keep_points:
            paths.append(
                {
                    "points_mm": (1000.0 * est).tolist(),
                    "centre_mm": (1000.0 * fit.centre_m).tolist(),
                    "direction": fit.direction.tolist(),
                }
            )
    dev = np.array([r["deviation_mm"] for r in rows])
    lo, hi = PAPER_ENDPOINT["deviation_mm_min"], PAPER_ENDPOINT["deviation_mm_max"]
    result: dict[str, Any] = {
        "lines": rows,
        "deviation_mm": {
            "mean": float(dev.mean()),
            "min": float(dev.min()),
            "max": float(dev.max()),
        },
        "paper": {**PAPER_ENDPOINT, "lines": PAPER_LINES},
        "in_paper_band": bool(dev.min() >= lo and dev.max() <= hi),
        "mean_in_paper_band": bool(lo <= dev.mean() <= hi),
        "predicted": True,
        "closed_loop": True,
        "seed": seed,
        "tolerances": {
            "length_mm": 1000.0 * tolerances.length_m,
            "axis_position_mm": 1000.0 * tolerances.axis_position_m,
            "axis_direction_deg": math.degrees(tolerances.axis_direction_rad),
            "angle_offset_deg": math.degrees(tolerances.angle_offset_rad),
            "angle_scale_pct": 100.0 * tolerances.angle_scale,
            "compliance_mm_per_n": 1000.0 * tolerances.compliance_m_per_n,
        },
        "device_error": device.describe(),
        "ideal_sensors": ideal_sensors,
        "controller_mass_error": CONTROLLER_MASS_ERROR,
        "runtime_s": time.perf_counter() - t0,
        # simulated time over the wall time of the closed-loop ticks (station, plant, rail)
        "realtime_factor": sim_ticks * DT_S / max(loop_wall_s, 1e-9),
    }
    if keep_points:
        result["paths"] = paths
    return result


def plot_endpoint(result: dict[str, Any], path: str) -> None:
    """Three panels: the estimated paths and their fitted lines in 3D, each path's distance to
    its line along the line, and the deviation per line against the paper's band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = result.get("paths")
    if not paths:
        raise ValueError("the result has no paths; run endpoint(keep_points=True)")
    fig = plt.figure(figsize=(15, 5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax_d = fig.add_subplot(1, 3, 2)
    every = max(1, len(paths[0]["points_mm"]) // 400)
    for k, pth in enumerate(paths):
        pts = np.asarray(pth["points_mm"])[::every]
        c = np.asarray(pth["centre_mm"])
        d = np.asarray(pth["direction"])
        along = (pts - c) @ d
        ends = c + np.outer([along.min(), along.max()], d)
        (line,) = ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], lw=1.2)
        ax.plot(ends[:, 0], ends[:, 1], ends[:, 2], "--", color="black", lw=0.7)
        ax.text(*ends[1], str(k + 1), fontsize=7, color=line.get_color())
        dist = np.linalg.norm(pts - c - np.outer(along, d), axis=1)
        ax_d.plot(along, dist, lw=0.8, color=line.get_color())
    ax.set_xlabel("x forward [mm]")
    ax.set_ylabel("y left [mm]")
    ax.set_zlabel("z up [mm]")
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.set_title("Estimated endpoint paths (solid), SVD lines (dashed)")
    ax_d.set_xlabel("position along the fitted line [mm]")
    ax_d.set_ylabel("distance to the fitted line [mm]")
    ax_d.set_title("Distance of each estimated path to its line")
    ax_d.grid(True, alpha=0.3)
    ax2 = fig.add_subplot(1, 3, 3)
    dev = [r["deviation_mm"] for r in result["lines"]]
    idx = np.arange(1, len(dev) + 1)
    ax2.bar(idx, dev, color="tab:blue", label="simulated (predicted)")
    paper = result["paper"]
    ax2.axhspan(
        paper["deviation_mm_min"],
        paper["deviation_mm_max"],
        color="tab:orange",
        alpha=0.2,
        label=f"paper {paper['deviation_mm_min']}-{paper['deviation_mm_max']} mm",
    )
    ax2.axhline(
        paper["deviation_mm_mean"],
        color="tab:orange",
        ls="--",
        label=f"paper mean {paper['deviation_mm_mean']} mm",
    )
    ax2.axhline(float(np.mean(dev)), color="tab:blue", ls=":", label="simulated mean")
    ax2.set_xlabel("rail placement")
    ax2.set_ylabel("std of distance to the fitted line [mm]")
    ax2.set_title(f"Deviation per line (seed {result['seed']})")
    ax2.set_xticks(idx[:: max(1, len(idx) // 14)])
    ax2.legend(fontsize=8, loc="upper right")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
