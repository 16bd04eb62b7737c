"""The control stack of one 1 kHz tick: the only implementation of the LIMPACT controller.

Per tick (Fig. 10 and Fig. 9 of the paper)::

    sensors -> joint angle q = motor angle - spring deflection, torque = K_s * deflection
            -> velocity: differentiated angle through a 10 Hz low-pass
            -> mode:  zero impedance  tau_ref = G_r(q)
                      hold / position tau_ref = K (r_q - q) + D (r_qd - qd) + G_r(q)
                      torque          tau_ref = r_tau + G_r(q)
            -> reference torque limited to the torque limit (never above 36 N m)
            -> per-joint torque loop (lead-lag + Smith predictor) -> valve command (V)

The same :class:`Controller` runs in the offline runner (experiments, dry-runs, tests) and in the
real-time controller process; it never knows which backend feeds it. The gravity model is the
controller's own :class:`~controller.control.model.ExoModel`, which may deliberately differ from the
simulated plant's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import pinocchio as pin

from controller import device
from controller.backend import ActuatorCommand, SensorFrame
from controller.control.model import ExoModel
from controller.control.torque_loop import SmithPredictorDesign, TorqueLoop
from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS

__all__ = ["MODEL_BLEND_S", "TABLE_IV_GAINS", "Controller", "ImpedanceGains", "Mode"]


class Mode(IntEnum):
    """What the controller does with the joints.

    OFF: valves neutral (0 V), nothing controlled.
    ZERO_IMPEDANCE: gravity compensation only; the arm moves freely.
    HOLD: impedance control around the angle held when the mode was entered.
    POSITION: impedance tracking of the reference angle and velocity.
    TORQUE: reference torque plus gravity compensation.
    """

    OFF = 0
    ZERO_IMPEDANCE = 1
    HOLD = 2
    POSITION = 3
    TORQUE = 4


@dataclass(frozen=True)
class ImpedanceGains:
    """Diagonal virtual stiffness (N m/rad) and damping (N m s/rad) of Eq. 13."""

    stiffness_nm_per_rad: tuple[float, float, float, float]
    damping_nm_s_per_rad: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        for name, vals in (
            ("stiffness_nm_per_rad", self.stiffness_nm_per_rad),
            ("damping_nm_s_per_rad", self.damping_nm_s_per_rad),
        ):
            if len(vals) != N_JOINTS:
                raise ValueError(f"{name} needs {N_JOINTS} values; got {len(vals)}")
            for i, v in enumerate(vals):
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"{name}[q{i + 1}] {v!r} must be finite and >= 0")
        # Section IV-D: the virtual stiffness must stay below the mechanical spring stiffness.
        for i, k in enumerate(self.stiffness_nm_per_rad):
            ks = float(device.SPRING_STIFFNESS_NM_PER_RAD[i])
            if k >= ks:
                raise ValueError(
                    f"stiffness_nm_per_rad[q{i + 1}] {k:g} is out of range; allowed 0 <= "
                    f"stiffness < {ks:g} N m/rad (the series spring)"
                )


# Table IV of the paper.
TABLE_IV_GAINS = ImpedanceGains((160.0, 160.0, 160.0, 90.0), (5.0, 5.0, 5.0, 1.0))

#: How long a powered controller takes to move its gravity compensation to a new model, s.
MODEL_BLEND_S = 2.0


class ControllerState:
    """What the tick computed, for telemetry; the arrays are reused every tick.

    ``views`` may give, per field name of :attr:`FIELDS`, a float64 (4,) array to use (views
    into a telemetry sample, so that publishing it costs no copy); missing fields get their own.
    """

    __slots__ = ("gravity_nm", "q_rad", "qd_rad_s", "tau_meas_nm", "tau_ref_nm", "valve_v")
    FIELDS = ("q_rad", "qd_rad_s", "tau_meas_nm", "tau_ref_nm", "gravity_nm", "valve_v")
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    tau_meas_nm: np.ndarray
    tau_ref_nm: np.ndarray
    gravity_nm: np.ndarray
    valve_v: np.ndarray

    def __init__(self, views: dict[str, np.ndarray] | None = None) -> None:
        views = views or {}
        for name in self.FIELDS:
            arr = views.get(name)
            if arr is None:
                arr = np.zeros(N_JOINTS)
            elif arr.shape != (N_JOINTS,) or arr.dtype != np.float64:
                raise ValueError(f"{name} must be a float64 array of shape ({N_JOINTS},)")
            setattr(self, name, arr)


class Controller:
    """Impedance controller with gravity compensation over four torque loops.

    Parameters
    ----------
    model : ExoModel
        The controller's model for gravity compensation (G_r).
    design : SmithPredictorDesign
        Torque-loop design shared by the joints.
    gains : ImpedanceGains
        Virtual stiffness and damping (Table IV by default).
    velocity_cutoff_hz : float
        Low-pass on the differentiated angle (10 Hz in the paper).
    """

    def __init__(
        self,
        model: ExoModel,
        design: SmithPredictorDesign,
        gains: ImpedanceGains = TABLE_IV_GAINS,
        *,
        velocity_cutoff_hz: float = 10.0,
        torque_limit_nm: np.ndarray | float = MAX_TORQUE_NM,
        dt_s: float = DT_S,
        state_views: dict[str, np.ndarray] | None = None,
    ) -> None:
        self.model = model
        self.loop = TorqueLoop(design)
        self.stiffness = np.asarray(gains.stiffness_nm_per_rad, dtype=float)
        self.damping = np.asarray(gains.damping_nm_s_per_rad, dtype=float)
        self.spring_stiffness = device.SPRING_STIFFNESS_NM_PER_RAD.astype(float).copy()
        self.dt_s = dt_s
        self._vel_alpha = math.exp(-2.0 * math.pi * velocity_cutoff_hz * dt_s)
        self._vel_gain = (1.0 - self._vel_alpha) / dt_s
        self._dq = np.zeros(N_JOINTS)
        self.torque_limit_nm = np.minimum(
            np.broadcast_to(np.asarray(torque_limit_nm, dtype=float), (N_JOINTS,)),
            MAX_TORQUE_NM,
        ).copy()
        self.mode = Mode.OFF
        # Model-based gravity compensation (Fig. 10); off only for the wrist-force test.
        self.gravity_compensation = True
        self.ref_q_rad = np.zeros(N_JOINTS)
        self.ref_qd_rad_s = np.zeros(N_JOINTS)
        self.ref_tau_nm = np.zeros(N_JOINTS)
        self.state = ControllerState(state_views)
        # Extra joint torque added to the reference (the safety layer's soft walls), N m.
        self.tau_extra_nm = np.zeros(N_JOINTS)
        self._q_prev = np.zeros(N_JOINTS)
        self._started = False
        self._feedback = np.zeros(N_JOINTS)
        self._tmp = np.zeros(N_JOINTS)
        # The tick calls pinocchio directly: its angles are already a float64 (4,) array,
        # so ExoModel.gravity's argument conversion is not needed at 1 kHz.
        self._gravity = pin.computeGeneralizedGravity
        self._pin_model = model.model
        self._pin_data = model.data
        # A model change while powered is blended in (set_model): the old model's data, and
        # how many ticks of the blend are left of how many.
        self._old_pin_model = model.model
        self._old_pin_data = model.data
        self._blend_left = 0
        self._blend_ticks = 0
        self._g_old = np.zeros(N_JOINTS)

    def set_model(self, model: ExoModel, *, blend_s: float = MODEL_BLEND_S) -> None:
        """Use ``model`` for the gravity compensation from the next tick on.

        Unpowered (OFF) the change is immediate. Powered, the compensation moves from the old
        model's torque to the new one's linearly over ``blend_s`` seconds, so that a changed
        arm model never steps the torque on the patient's arm.
        """
        blend_ticks = 0 if self.mode == Mode.OFF else max(0, round(float(blend_s) / self.dt_s))
        if blend_ticks:
            self._old_pin_model = self._pin_model
            self._old_pin_data = self._pin_data
        self.model = model
        self._pin_model = model.model
        self._pin_data = model.data
        self._blend_ticks = blend_ticks
        self._blend_left = blend_ticks

    @property
    def model_blend_left_s(self) -> float:
        """Time left of a powered model change's blend (0 when the model is in full use), s."""
        return self._blend_left * self.dt_s

    def set_mode(self, mode: Mode) -> None:
        """Change mode; HOLD holds the last measured angle, the torque loop restarts from OFF
        at rest on the last measured torque (no jolt at power-on)."""
        mode = Mode(mode)
        if mode == Mode.HOLD:
            self.ref_q_rad[:] = self.state.q_rad
            self.ref_qd_rad_s[:] = 0.0
        if self.mode == Mode.OFF and mode != Mode.OFF:
            # bumpless: the loop starts at rest on the torque the springs hold now
            self.loop.reset(self.state.tau_meas_nm)
        self.mode = mode

    def set_reference(
        self,
        q_rad: np.ndarray | None = None,
        qd_rad_s: np.ndarray | None = None,
        tau_nm: np.ndarray | None = None,
    ) -> None:
        """Copy new references in place (no allocation); ``None`` leaves one unchanged."""
        if q_rad is not None:
            self.ref_q_rad[:] = q_rad
        if qd_rad_s is not None:
            self.ref_qd_rad_s[:] = qd_rad_s
        if tau_nm is not None:
            self.ref_tau_nm[:] = tau_nm

    def tick(self, frame: SensorFrame, command: ActuatorCommand) -> None:
        """Compute one sample: read ``frame``, write ``command`` (measure, then compute)."""
        self.measure(frame)
        self.compute(command)

    def measure(self, frame: SensorFrame) -> None:
        """Derive angle, velocity and torque from the sensors into :attr:`state`."""
        st = self.state
        q = frame.joint_angle_rad(st.q_rad)
        np.multiply(self.spring_stiffness, frame.spring_deflection_rad, out=st.tau_meas_nm)
        if self._started:
            # qd <- a qd + (1 - a) (q - q_prev) / dt : first-order low-pass of the difference
            step = np.subtract(q, self._q_prev, out=self._dq)
            step *= self._vel_gain
            qd = st.qd_rad_s
            qd *= self._vel_alpha
            qd += step
        else:
            self._started = True
        self._q_prev[:] = q

    def compute(self, command: ActuatorCommand) -> None:
        """Compute the valve commands of this sample from :attr:`state` and the references.

        POSITION: ``K (r_q - q) + D (r_qd - q_dot) + r_tau + G``; TORQUE: ``r_tau + G``; the
        extra torque (soft walls) is added in every powered mode, and the sum is limited to the
        torque limit.
        """
        st = self.state
        q = st.q_rad
        mode = self.mode
        if mode == Mode.OFF:
            st.tau_ref_nm[:] = 0.0
            st.valve_v[:] = 0.0
            command.valve_command_v[:] = 0.0
            return
        g = st.gravity_nm
        if self.gravity_compensation:
            g[:] = self._gravity(self._pin_model, self._pin_data, q)
            if self._blend_left > 0:  # g = g_old + (1 - left / n) (g_new - g_old)
                g_old = self._g_old
                g_old[:] = self._gravity(self._old_pin_model, self._old_pin_data, q)
                self._blend_left -= 1
                g -= g_old
                g *= 1.0 - self._blend_left / self._blend_ticks
                g += g_old
        else:
            g[:] = 0.0
        ref = st.tau_ref_nm
        if mode == Mode.HOLD or mode == Mode.POSITION:
            fb = self._feedback
            tmp = self._tmp
            np.subtract(self.ref_q_rad, q, out=fb)
            fb *= self.stiffness
            np.subtract(self.ref_qd_rad_s, st.qd_rad_s, out=tmp)
            tmp *= self.damping
            fb += tmp
            np.add(fb, g, out=ref)
            if mode == Mode.POSITION:
                ref += self.ref_tau_nm
        elif mode == Mode.TORQUE:
            np.add(self.ref_tau_nm, g, out=ref)
        else:
            ref[:] = g
        ref += self.tau_extra_nm
        lim = self.torque_limit_nm
        np.negative(lim, out=self._tmp)
        np.minimum(np.maximum(ref, self._tmp, out=ref), lim, out=ref)
        u = self.loop.update(ref, st.tau_meas_nm)
        st.valve_v[:] = u
        command.valve_command_v[:] = u
