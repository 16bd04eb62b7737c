"""The simulated LIMPACT: rigid-body exoskeleton (pinocchio) driven by four hydraulic SEA motors.

:class:`SimBackend` implements the :class:`~controller.backend.Backend` protocol. ``read`` reports
the sensors of the current state; ``write`` applies the valve commands and advances the plant by
one tick:

* the hydraulic motors (valve, hoses, chambers, stick-slip motor, spring) give the spring torque
  from the valve command and the link angle (:mod:`controller.sim.hydraulics`);
* the links follow ``M(q) qdd + C(q, qd) qd + G(q) = tau_spring + tau_ext + tau_stop`` (ABA from
  pinocchio) with a little joint damping, integrated semi-implicitly at the tick;
* the mechanical end stops are stiff spring-dampers just outside the device ROM;
* joints can be locked (the test bench of Fig. 11, the wrist-force test of Section V-D);
* the weight-support linkage of Section II-B (:mod:`controller.sim.support`), if set, carries the
  base: it puts no torque on the joints (derived there) and changes the load on the patient's
  shoulder (:attr:`SimBackend.shoulder_load_n`).

The safe state of the hardware (power enable off) is simulated as the valve amplifiers losing
power: the spools spring back to centre whatever the command, the closed-centre valves trap the
oil in the motors, and the arm is left to the springs on motors that hold their position. The
pump keeps its supply pressure.
"""

from __future__ import annotations

import numba
import numpy as np

from controller.backend import ActuatorCommand, SensorFrame
from controller.control.model import ExoModel
from controller.device import DT_S, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.sim.hydraulics import HydraulicMotors, HydraulicParams
from controller.sim.sensors import SensorModel
from controller.sim.support import SupportLinkage, shoulder_load_n

__all__ = ["SimBackend"]

END_STOP_MARGIN_RAD = np.deg2rad(3.0)
END_STOP_STIFFNESS_NM_PER_RAD = 2000.0
END_STOP_DAMPING_NM_S_PER_RAD = 20.0
# Link-side losses per joint (bearings, the self-aligning linkages, the hoses dragged along).
# They sit after the torque sensor, so the torque loop cannot compensate them: with the
# impedance controller's finite stiffness they leave static errors like those of Table V's
# experiments (12-46 mrad at K = 90-160 N m/rad means several N m of friction on the device).
# Values are a choice, documented in docs/plant.md with the tracking results they give.
JOINT_DAMPING_NM_S_PER_RAD = np.array([1.0, 1.6, 1.0, 0.6])
JOINT_COULOMB_NM = np.array([2.5, 2.0, 1.5, 0.8])


@numba.njit(cache=True, nogil=True)
def _link_torques(
    q: np.ndarray,
    qd: np.ndarray,
    ext: np.ndarray,
    spring: np.ndarray,
    coef: np.ndarray,
    tau: np.ndarray,
    stop_damped: np.ndarray,
) -> None:
    """Torques on the links: spring + external - viscous, plus the end-stop springs."""
    n = q.shape[0]
    k_stop = coef[4 * n]
    for j in range(n):
        v = qd[j]
        x = q[j]
        t_j = spring[j] + ext[j] - coef[2 * n + j] * v
        lo = coef[j]
        hi = coef[n + j]
        if x < lo:
            t_j += k_stop * (lo - x)
            stop_damped[j] = True
        elif x > hi:
            t_j += k_stop * (hi - x)
            stop_damped[j] = True
        else:
            stop_damped[j] = False
        tau[j] = t_j


@numba.njit(cache=True, nogil=True)
def _link_velocity(
    q: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    inertia: np.ndarray,
    locked: np.ndarray,
    stop_damped: np.ndarray,
    coef: np.ndarray,
    dt: float,
) -> None:
    """Integrate one tick: velocity with the implicit end-stop damping and Coulomb friction,
    then the angle (semi-implicit Euler)."""
    n = q.shape[0]
    c_stop = coef[4 * n + 1]
    for j in range(n):
        if locked[j]:
            qd[j] = 0.0
            continue
        mj = inertia[j]
        v = qd[j] + dt * qdd[j]
        if stop_damped[j]:
            v /= 1.0 + dt * c_stop / mj
        dv = dt * coef[3 * n + j] / mj
        if v > dv:
            v -= dv
        elif v < -dv:
            v += dv
        else:
            v = 0.0
        qd[j] = v
    for j in range(n):
        q[j] += qd[j] * dt


def _per_joint(name: str, value: np.ndarray | None, default: np.ndarray) -> np.ndarray:
    """``value`` as four finite values >= 0 (``default`` if None), or a ValueError naming it."""
    if value is None:
        return np.array(default, dtype=float)
    arr = np.asarray(value, dtype=float)
    if arr.shape != (N_JOINTS,) or not bool(np.all(np.isfinite(arr) & (arr >= 0.0))):
        raise ValueError(
            f"{name} {np.asarray(value).tolist()!r} is out of range; allowed: {N_JOINTS} finite "
            "values >= 0, one per joint"
        )
    return arr


class SimBackend:
    """Simulated exoskeleton plant and sensors.

    Parameters
    ----------
    model : ExoModel
        The true plant model (exoskeleton plus optional attached arm).
    params : HydraulicParams
        Hydraulic parameters of the motors.
    q0_rad : array_like
        Initial joint angles; the arm starts at rest with relaxed springs.
    seed : int
        Seed of the sensor noise.
    support : SupportLinkage or None
        The weight-support linkage carrying the base (None: none, as in the paper's table
        experiments with the dummy arm).
    joint_coulomb_nm, joint_damping_nm_s_per_rad : array_like or None
        Link-side Coulomb friction (N m) and viscous damping (N m s/rad) per joint; None for
        :data:`JOINT_COULOMB_NM` and :data:`JOINT_DAMPING_NM_S_PER_RAD` (a sensitivity
        analysis perturbs them).

    Raises
    ------
    ValueError
        If ``support`` would carry a body that moves with the joints (its torque would have to
        enter the dynamics; :class:`ExoModel`'s base does not move), or a link friction is not
        four finite values >= 0.
    """

    def __init__(
        self,
        model: ExoModel,
        params: HydraulicParams | None = None,
        *,
        q0_rad: np.ndarray | None = None,
        seed: int = 0,
        dt_s: float = DT_S,
        support: SupportLinkage | None = None,
        joint_coulomb_nm: np.ndarray | None = None,
        joint_damping_nm_s_per_rad: np.ndarray | None = None,
    ) -> None:
        coulomb = _per_joint("joint_coulomb_nm", joint_coulomb_nm, JOINT_COULOMB_NM)
        viscous = _per_joint(
            "joint_damping_nm_s_per_rad", joint_damping_nm_s_per_rad, JOINT_DAMPING_NM_S_PER_RAD
        )
        if support is not None and not support.acts_on_fixed_base(model):
            raise ValueError(
                "support linkage on a moving body is not simulated; allowed: a model whose "
                "base is fixed (ExoModel)"
            )
        self.model = model
        self.support = support
        self.motors = HydraulicMotors(params, dt_s)
        self.sensors = SensorModel(np.random.default_rng(seed))
        self.dt_s = dt_s
        self.q = np.zeros(N_JOINTS) if q0_rad is None else np.array(q0_rad, dtype=float)
        self.qd = np.zeros(N_JOINTS)
        self.tau_ext_nm = np.zeros(N_JOINTS)
        self.locked = np.zeros(N_JOINTS, dtype=bool)
        self.tau_spring_nm = np.zeros(N_JOINTS)
        self.estop_pressed = False
        self._stop_lo_l = (ROM_MIN_RAD - END_STOP_MARGIN_RAD).tolist()
        self._stop_hi_l = (ROM_MAX_RAD + END_STOP_MARGIN_RAD).tolist()
        self._coulomb = coulomb.tolist()
        self._viscous = viscous.tolist()
        self._inertia_age = 0
        self._tau = np.zeros(N_JOINTS)
        self._stop_damped_arr = np.zeros(N_JOINTS, dtype=np.bool_)
        self._inertia_arr = np.ones(N_JOINTS)
        # per joint: end-stop low, high, viscous, Coulomb; then stiffness and damping of stops
        self._link_coef = np.array(
            [
                *self._stop_lo_l,
                *self._stop_hi_l,
                *self._viscous,
                *self._coulomb,
                END_STOP_STIFFNESS_NM_PER_RAD,
                END_STOP_DAMPING_NM_S_PER_RAD,
            ],
            dtype=float,
        )
        self._truth = np.zeros((len(SensorFrame.ROWS), N_JOINTS))

        self.motors.reset(self.q)
        # Start with the springs carrying gravity, as after a powered start-up in that pose.
        self._prestress()

    def _prestress(self) -> None:
        g = self.model.gravity(self.q)
        self.motors.motor_angle_rad[:] = self.q + g / self.motors.k_spring
        self.motors.set_load_pressure(g / self.motors.p.displacement_m3_per_rad)
        self.tau_spring_nm[:] = g

    def attach_arm(self, model: ExoModel) -> None:
        """Strap the arm of ``model`` (the controller's new model) to the simulated exoskeleton.

        The plant gets its own copy of the model (the controller's is never shared). Unpowered,
        the springs settle at once on the new weight, as after the arm was strapped in and
        hung on the locked motors; powered, the arm's weight comes on at once and the
        controller's compensation follows at its blend rate.
        """
        self.model = ExoModel(model.upper_arm_m, model.forearm_m, load=model.load)
        self._inertia_age = 0
        if not self.motors.powered:
            self.qd[:] = 0.0
            self._prestress()

    @property
    def shoulder_load_n(self) -> float:
        """Static vertical force on the patient's shoulder: the weight of the exoskeleton and
        the arm less the linkage's F_g, N (:func:`controller.sim.support.shoulder_load_n`)."""
        return shoulder_load_n(self.model, self.support)

    def lock(self, joints: np.ndarray | list[bool] | bool = True) -> None:
        """Lock joints at their current angle (a fixture holds them)."""
        self.locked[:] = joints
        self.qd[self.locked] = 0.0

    def read(self, frame: SensorFrame) -> None:
        m = self.motors
        t = self._truth  # rows as SensorFrame.ROWS
        theta = m.motor_angle_rad
        t[0] = theta
        t[1] = theta
        ps = m.supply_pressure_pa
        pl = m.load_pressure_pa
        np.add(pl, ps, out=t[2])
        np.subtract(ps, pl, out=t[3])
        t[2:4] *= 0.5
        np.subtract(theta, self.q, out=t[4])
        self.sensors.fill(frame, t, ps)
        frame.estop_pressed = self.estop_pressed

    def write(self, command: ActuatorCommand) -> None:
        m = self.motors
        m.powered = bool(command.power_enable)
        q, qd = self.q, self.qd
        tau_s = m.step(command.valve_command_v, q, qd)
        self.tau_spring_nm[:] = tau_s
        # Link side, per joint in compiled loops (_link_torques, _link_velocity): the spring,
        # external and viscous torques and the end-stop springs go through the dynamics
        # explicitly; the end-stop damping and the Coulomb friction are applied implicitly at
        # the velocity level with each joint's own inertia (the diagonal of M(q)), which is
        # stable for any inertia and makes a joint truly stick while the friction can hold it
        # (the static errors of Table V's experiments). The support linkage adds nothing here:
        # it carries the fixed base, J_base^T F_g = 0 (checked in __init__).
        tau = self._tau
        stop_damped = self._stop_damped_arr
        _link_torques(q, qd, self.tau_ext_nm, tau_s, self._link_coef, tau, stop_damped)
        qdd = self.model.forward_dynamics(q, qd, tau)
        # Each joint's inertia changes slowly with the pose: refresh it every 10 ticks.
        if self._inertia_age <= 0:
            self._inertia_arr[:] = self.model.mass_matrix(q).diagonal()
            self._inertia_age = 10
        self._inertia_age -= 1
        _link_velocity(
            q, qd, qdd, self._inertia_arr, self.locked, stop_damped, self._link_coef, self.dt_s
        )

    def safe_state(self) -> None:
        self.motors.powered = False

    def close(self) -> None:
        """Nothing to release in the simulation."""
