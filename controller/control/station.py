"""One exoskeleton's control core: safety layer, controller, program playback and commands.

A :class:`Station` is what runs every tick, in the real-time controller process and in the
offline runner alike (dry-runs and experiments go through exactly this code)::

    sensors -> controller.measure -> safety.check -> (mode from the safety state,
    program sample, soft walls) -> controller.compute -> safety.enforce -> actuators

Operator commands arrive as (kind, payload) pairs (:class:`~controller.commands.CommandKind` and a
float64 payload, as the shared-memory mailbox carries them) through :meth:`Station.handle`,
which validates them, asks the safety layer, and answers ``(accepted, reason)``; it never raises.
What the station does in each safety state:

* OFF, FAULT, ESTOP: controller off (valves 0 V), power enable off (``safety.enforce``).
* IDLE: zero impedance (gravity compensation only) by default, or hold (``SET_MODE``). After
  ``RETURN_TO_RANGE``: position control of a reference slewed at ``RETURN_SPEED_RAD_S`` from the
  pose to just inside the patient's range, then hold there.
* ARMED: a program is loaded; hold the pose.
* RUNNING: the program plays sample by sample (position mode: reference angle, velocity and a
  torque feed-forward; torque mode: reference torque), every sample limited again to the
  patient's range of motion and torque limit; at its end the station goes back to IDLE and
  holds the last pose.

Every tick the station fills :attr:`Station.sample` (the telemetry channels of
:data:`CHANNELS`), which the runtime publishes through the link and the offline runner logs.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from controller.anthropometry import patient_arm
from controller.backend import ActuatorCommand, SensorFrame
from controller.commands import REQUEST_OF, CommandKind, Request
from controller.control.model import ExoModel
from controller.control.safety import BlackBox, SafetyInputs, SafetyLayer, SafetyLimits, SafetyState
from controller.control.tick import MODEL_BLEND_S, Controller, ControllerState, Mode
from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS

__all__ = [
    "CHANNELS",
    "CHANNEL_INDEX",
    "SET_ARM_BLENDING",
    "LocalProgram",
    "ProgramSource",
    "Station",
    "channel_slice",
    "device_limits",
]

# The order is chosen so that the safety layer's inputs (q .. pressure_b, the order of
# SafetyInputs.ROWS) and the sensor frame (motor_angle .. spring_deflection, the order of
# SensorFrame.ROWS) are both contiguous blocks of the sample: the tick fills them in place.
_PER_JOINT = (
    ("q", "rad"),
    ("qd", "rad/s"),
    ("tau_meas", "N m"),
    ("tau_ref", "N m"),
    ("ref_q", "rad"),
    ("motor_angle", "rad"),
    ("pot_angle", "rad"),
    ("pressure_a", "Pa"),
    ("pressure_b", "Pa"),
    ("spring_deflection", "rad"),
    ("gravity", "N m"),
    ("valve", "V"),
    ("ref_qd", "rad/s"),
    ("ref_tau", "N m"),
)
_SCALARS = (
    ("utc_s", "s"),
    ("safety_state", "enum"),
    ("mode", "enum"),
    ("faults_latched", "bits"),
    ("faults_active", "bits"),
    ("program_id", "id"),
    ("program_index", "samples"),
    ("supply_pressure", "Pa"),
    ("estop_input", "bool"),
    ("lateness_us", "us"),
    ("compute_us", "us"),
)

#: Telemetry channels: (name, unit). Per-joint channels are named ``<name>_q1`` ... ``_q4``. The
#: controller's state arrays, its references, the safety inputs and the sensor frame are all
#: views into the sample, so a tick fills the telemetry without copies.
CHANNELS: tuple[tuple[str, str], ...] = (
    tuple((f"{name}_q{j + 1}", unit) for name, unit in _PER_JOINT for j in range(N_JOINTS))
    + _SCALARS
)
CHANNEL_INDEX = {name: i for i, (name, _) in enumerate(CHANNELS)}


def channel_slice(name: str) -> slice:
    """Columns of a per-joint channel group (e.g. ``"q"``) or of one scalar channel."""
    if f"{name}_q1" in CHANNEL_INDEX:
        i = CHANNEL_INDEX[f"{name}_q1"]
        return slice(i, i + N_JOINTS)
    if name in CHANNEL_INDEX:
        i = CHANNEL_INDEX[name]
        return slice(i, i + 1)
    raise ValueError(f"channel {name!r} is unknown")


class ProgramSource(Protocol):
    """A compiled trial: per-sample (n, 4) reference arrays."""

    @property
    def n_samples(self) -> int: ...
    @property
    def ref_angle_rad(self) -> np.ndarray: ...
    @property
    def ref_velocity_rad_s(self) -> np.ndarray: ...
    @property
    def ref_torque_nm(self) -> np.ndarray: ...

    def intact(self) -> bool:
        """True while the arrays still hold this program."""
        ...


@dataclass(frozen=True)
class LocalProgram:
    """A program held in process memory (offline runner, tests)."""

    ref_angle_rad: np.ndarray
    ref_velocity_rad_s: np.ndarray
    ref_torque_nm: np.ndarray

    def __post_init__(self) -> None:
        shapes = {
            a.shape for a in (self.ref_angle_rad, self.ref_velocity_rad_s, self.ref_torque_nm)
        }
        if len(shapes) != 1:
            raise ValueError(f"program arrays must have one shape; got {sorted(shapes)}")
        shape = shapes.pop()
        if len(shape) != 2 or shape[1] != N_JOINTS or shape[0] < 1:
            raise ValueError(f"program arrays must have shape (n >= 1, {N_JOINTS}); got {shape}")
        for a in (self.ref_angle_rad, self.ref_velocity_rad_s, self.ref_torque_nm):
            if not np.all(np.isfinite(a)):
                raise ValueError("program arrays must be finite")

    @property
    def n_samples(self) -> int:
        return int(self.ref_angle_rad.shape[0])

    def intact(self) -> bool:
        return True


#: Largest distance between the current pose and a position program's first sample at ARM.
ARM_POSE_TOLERANCE_RAD = 0.05

_IDLE_MODES = (Mode.ZERO_IMPEDANCE, Mode.HOLD)
_POWERED_STATES = frozenset({SafetyState.IDLE, SafetyState.ARMED, SafetyState.RUNNING})
_PROGRAM_MODES = (Mode.POSITION, Mode.TORQUE)
_LIMITS_PAYLOAD = 13  # 4 torque limits, power limit, 4 ROM minima, 4 ROM maxima
_ARM_PAYLOAD = 3  # body mass (kg; 0: no arm), upper-arm and forearm settings (m)
#: In the reason of a SET_ARM accepted while powered: the new model is blended in over
#: MODEL_BLEND_S, and ARM waits for it (the trial runner reads this to know it must wait).
SET_ARM_BLENDING = "blending in over"
#: Speed of the reference that ``RETURN_TO_RANGE`` slews into the patient range, rad/s (about
#: 5.7 deg/s: slow enough to be watched and stopped, fast enough to end in a few seconds).
RETURN_SPEED_RAD_S = 0.1


def _arm_text(arm: tuple[float, float, float] | None, upper_m: float, fore_m: float) -> str:
    lengths = f"upper arm {upper_m:.3f} m, forearm {fore_m:.3f} m"
    return f"no arm, {lengths}" if arm is None else f"{arm[0]:g} kg, {lengths}"


def _payload_error(kind: CommandKind, payload: np.ndarray, size: int) -> str | None:
    if payload.shape != (size,):
        return f"{kind.name} needs {size} payload values; got {payload.size}"
    bad = np.nonzero(~np.isfinite(payload))[0]
    if bad.size:
        return f"{kind.name} payload[{int(bad[0])}] is {float(payload[bad[0]])}; allowed: finite"
    return None


class Station:
    """The per-tick core of one exoskeleton (see the module docstring).

    Parameters
    ----------
    controller : Controller
        The control stack; its state arrays are rebound as views into :attr:`sample`.
    limits : SafetyLimits
        Initial safety limits (the controller's torque limit follows them).
    programs : callable, optional
        ``programs(program_id) -> ProgramSource``; raises ``LookupError`` (or any error with a
        message) when the program is not available. The runtime passes the link's program
        buffer; the offline runner a dictionary lookup.
    """

    def __init__(
        self,
        controller: Controller,
        limits: SafetyLimits | None = None,
        programs: Callable[[int], ProgramSource] | None = None,
    ) -> None:
        self.sample = np.zeros(len(CHANNELS))
        s = self.sample
        self.controller = controller
        # Rebind the controller's telemetry arrays to the sample (values carried over).
        old = controller.state
        groups = {
            "q_rad": "q",
            "qd_rad_s": "qd",
            "tau_meas_nm": "tau_meas",
            "tau_ref_nm": "tau_ref",
            "gravity_nm": "gravity",
            "valve_v": "valve",
        }
        controller.state = ControllerState({f: s[channel_slice(g)] for f, g in groups.items()})
        for name in ControllerState.FIELDS:
            getattr(controller.state, name)[:] = getattr(old, name)
        self.black_box = BlackBox(len(CHANNELS))
        self.safety = SafetyLayer(limits or SafetyLimits(), self.black_box)
        self._apply_torque_limit()
        i_q = channel_slice("q").start
        rows = len(SafetyInputs.ROWS)
        self._neg_lim = np.zeros(N_JOINTS)
        self.inputs = SafetyInputs(s[i_q : i_q + rows * N_JOINTS].reshape(rows, N_JOINTS))
        self.programs = programs
        self.idle_mode = Mode.ZERO_IMPEDANCE
        self.program: ProgramSource | None = None
        self.program_id = 0
        self.program_mode = Mode.POSITION
        self.program_index = 0
        self.program_finished = 0  # id of the last program that played to its end
        self.last_state = self.safety.state
        # The controller's references live in the sample too.
        for attr, name in (
            ("ref_q_rad", "ref_q"),
            ("ref_qd_rad_s", "ref_qd"),
            ("ref_tau_nm", "ref_tau"),
        ):
            view = s[channel_slice(name)]
            view[:] = getattr(controller, attr)
            setattr(controller, attr, view)
        # The sensor frame lives inside the sample: the five sensor rows are consecutive
        # channel groups, so a backend filling the frame fills the telemetry too.
        i0 = channel_slice("motor_angle").start
        rows = len(SensorFrame.ROWS)
        self.frame = SensorFrame(buffer=s[i0 : i0 + rows * N_JOINTS].reshape(rows, N_JOINTS))
        self._i_utc = CHANNEL_INDEX["utc_s"]
        self._rom_lo = np.array(self.safety.limits.rom_min_rad)
        self._rom_hi = np.array(self.safety.limits.rom_max_rad)
        self.returning = False  # the station is slewing the arm into range (RETURN_TO_RANGE)
        #: The patient's arm the gravity model carries, ``(body_mass_kg, upper_arm_m,
        #: forearm_m)`` as SET_ARM gave it (None: the exoskeleton alone, as built).
        self.arm: tuple[float, float, float] | None = None
        #: Called with the new model after SET_ARM changed it (the simulated backend straps
        #: the same arm to its plant); None: nobody is told.
        self.on_model_change: Callable[[ExoModel], None] | None = None
        self._return_target = np.zeros(N_JOINTS)
        self._return_step = np.zeros(N_JOINTS)
        self._return_moving = np.zeros(N_JOINTS, dtype=bool)
        controller.set_mode(Mode.OFF)

    # ------------------------------------------------------------------ limits and commands
    def _apply_torque_limit(self) -> None:
        lim = np.minimum(np.asarray(self.safety.limits.torque_limit_nm, dtype=float), MAX_TORQUE_NM)
        self.controller.torque_limit_nm[:] = lim

    def handle(self, kind: CommandKind | int, payload: np.ndarray, tick: int) -> tuple[bool, str]:
        """Carry out an operator command; return ``(accepted, reason)``. Never raises."""
        try:
            return self._handle(CommandKind(int(kind)), np.asarray(payload, dtype=float), tick)
        except ValueError as exc:
            return False, str(exc)
        except Exception as exc:  # a command must never take the tick down
            return False, f"command failed: {type(exc).__name__}: {exc}"

    def _handle(self, kind: CommandKind, payload: np.ndarray, tick: int) -> tuple[bool, str]:
        saf = self.safety
        ctl = self.controller
        K = CommandKind
        if kind in REQUEST_OF:
            if payload.size:
                err = _payload_error(kind, payload, 0)
                if err:
                    return False, err
            ok, reason = saf.request(REQUEST_OF[kind], tick)
            if ok:
                self._follow_state(tick)
            return ok, reason
        if kind == K.SET_MODE:
            err = _payload_error(kind, payload, 1)
            if err:
                return False, err
            value = float(payload[0])
            allowed = ", ".join(f"{int(m)} ({m.name})" for m in _IDLE_MODES)
            if not value.is_integer() or int(value) not in [int(m) for m in _IDLE_MODES]:
                return False, f"SET_MODE mode {value:g} is not allowed; allowed: {allowed}"
            if saf.state != SafetyState.IDLE:
                return False, (
                    f"SET_MODE refused in {saf.state.name}: the idle mode can be "
                    "chosen in IDLE only"
                )
            self.idle_mode = Mode(int(value))
            ctl.set_mode(self.idle_mode)
            return True, f"idle mode {self.idle_mode.name}"
        if kind == K.ARM:
            return self._arm(payload, tick)
        if kind == K.SET_LIMITS:
            return self._set_limits(payload)
        if kind == K.SET_ARM:
            return self._set_arm(payload)
        if kind == K.LOAD_PROGRAM:
            return False, "LOAD_PROGRAM is not used: write the program, then ARM [program_id, mode]"
        return False, f"command {kind.name} is not handled"

    def _arm(self, payload: np.ndarray, tick: int) -> tuple[bool, str]:
        err = _payload_error(CommandKind.ARM, payload, 2)
        if err:
            return False, err
        pid, mode_value = float(payload[0]), float(payload[1])
        if not pid.is_integer() or pid < 1:
            return False, f"ARM program_id {pid:g} is not allowed; allowed: an integer >= 1"
        allowed = ", ".join(f"{int(m)} ({m.name})" for m in _PROGRAM_MODES)
        if not mode_value.is_integer() or int(mode_value) not in [int(m) for m in _PROGRAM_MODES]:
            return False, f"ARM mode {mode_value:g} is not allowed; allowed: {allowed}"
        if self.safety.state != SafetyState.IDLE:
            return False, f"ARM refused in {self.safety.state.name}: power on (IDLE) first"
        blend_left_s = self.controller.model_blend_left_s
        if blend_left_s > 0.0:
            return False, (
                f"ARM refused: the new arm model is still blending in ({blend_left_s:.2f} s "
                "left); arm when it is in full use"
            )
        if self.programs is None:
            return False, "ARM refused: this station has no program buffer"
        try:
            program = self.programs(int(pid))
        except Exception as exc:
            return False, f"ARM refused: {exc}"
        if program.n_samples < 1:
            return False, f"ARM refused: program {int(pid)} is empty"
        mode = Mode(int(mode_value))
        if mode == Mode.POSITION:
            first = program.ref_angle_rad[0]
            gap = np.abs(first - self.controller.state.q_rad)
            j = int(np.argmax(gap))
            if not program.intact() or float(gap[j]) > ARM_POSE_TOLERANCE_RAD:
                return False, (
                    f"ARM refused: program {int(pid)} starts {float(gap[j]):.3f} rad from the "
                    f"current pose on q{j + 1}; allowed <= {ARM_POSE_TOLERANCE_RAD} rad"
                )
        ok, reason = self.safety.request(Request.ARM, tick, program_checked=True)
        if not ok:
            return False, reason
        self.program = program
        self.program_id = int(pid)
        self.program_mode = mode
        self.program_index = 0
        self._follow_state(tick)
        return True, f"program {int(pid)} armed ({program.n_samples} samples, {mode.name})"

    def _set_arm(self, payload: np.ndarray) -> tuple[bool, str]:
        err = _payload_error(CommandKind.SET_ARM, payload, _ARM_PAYLOAD)
        if err:
            return False, err
        state = self.safety.state
        if state not in (SafetyState.OFF, SafetyState.IDLE):
            return False, f"SET_ARM refused in {state.name}: allowed in OFF or IDLE"
        mass, upper, fore = (float(x) for x in payload)
        arm = None if mass == 0.0 else (mass, upper, fore)
        if arm == self.arm and (arm is not None or self._exo_lengths() == (upper, fore)):
            return True, f"arm model unchanged ({_arm_text(arm, upper, fore)})"
        blend_left_s = self.controller.model_blend_left_s
        if blend_left_s > 0.0:  # a second change now would step what the first one ramps
            return False, (
                f"SET_ARM refused: the last arm model is still blending in ({blend_left_s:.2f} s "
                "left)"
            )
        try:
            load = None if arm is None else patient_arm(mass, upper, fore)
            model = ExoModel(upper, fore, load=load)
        except ValueError as exc:
            return False, f"SET_ARM refused: {exc} (body_mass_kg 0 means no arm)"
        ctl = self.controller
        powered = ctl.mode != Mode.OFF
        ctl.set_model(model)
        self.arm = arm
        if self.on_model_change is not None:
            self.on_model_change(model)
        text = _arm_text(arm, upper, fore)
        if powered:
            return True, f"arm model {text}, {SET_ARM_BLENDING} {MODEL_BLEND_S:g} s"
        return True, f"arm model {text}"

    def _exo_lengths(self) -> tuple[float, float]:
        m = self.controller.model
        return (float(m.upper_arm_m), float(m.forearm_m))

    def _set_limits(self, payload: np.ndarray) -> tuple[bool, str]:
        err = _payload_error(CommandKind.SET_LIMITS, payload, _LIMITS_PAYLOAD)
        if err:
            return False, err
        if self.safety.state not in (SafetyState.OFF, SafetyState.IDLE):
            return False, f"SET_LIMITS refused in {self.safety.state.name}: allowed in OFF or IDLE"
        p = [float(x) for x in payload]
        try:
            new = replace(
                self.safety.limits,
                torque_limit_nm=tuple(p[0:4]),
                power_limit_w=p[4],
                rom_min_rad=tuple(p[5:9]),
                rom_max_rad=tuple(p[9:13]),
            )
        except ValueError as exc:
            return False, f"SET_LIMITS refused: {exc}"
        ok, reason = self.safety.set_limits(new)
        if ok:
            self._apply_torque_limit()
            self._rom_lo[:] = new.rom_min_rad
            self._rom_hi[:] = new.rom_max_rad
        return ok, reason

    # ------------------------------------------------------------------ per tick
    def _follow_state(self, tick: int) -> None:
        """Put the controller in the mode the safety state allows."""
        state = self.safety.state
        ctl = self.controller
        if state in (SafetyState.OFF, SafetyState.FAULT, SafetyState.ESTOP):
            if ctl.mode != Mode.OFF:
                ctl.set_mode(Mode.OFF)
            self.program = None
            self.returning = False
        elif state == SafetyState.IDLE:
            if self.safety.returning and not self.returning:
                self._begin_return()
            elif self.last_state in (SafetyState.ARMED, SafetyState.RUNNING):
                ctl.set_mode(Mode.HOLD)  # after a program: hold where it ended
                self.program = None
            elif ctl.mode not in _IDLE_MODES:
                ctl.set_mode(self.idle_mode)
        elif state == SafetyState.ARMED:
            if ctl.mode != Mode.HOLD:
                ctl.set_mode(Mode.HOLD)
        elif state == SafetyState.RUNNING and self.last_state != SafetyState.RUNNING:
            self.program_index = 0
            ctl.set_mode(self.program_mode)
        self.last_state = state

    def _begin_return(self) -> None:
        """Track a reference from the current pose to just inside the soft walls."""
        ctl = self.controller
        lim = self.safety.limits
        margin = lim.soft_wall_margin_rad
        lo = self._rom_lo + margin
        hi = self._rom_hi - margin
        mid = 0.5 * (self._rom_lo + self._rom_hi)
        target = np.clip(ctl.state.q_rad, np.minimum(lo, mid), np.maximum(hi, mid))
        self._return_target[:] = target
        np.not_equal(target, ctl.state.q_rad, out=self._return_moving)
        ctl.set_mode(Mode.HOLD)  # reference = the measured pose, velocity 0
        ctl.ref_tau_nm[:] = 0.0
        ctl.set_mode(Mode.POSITION)
        self.returning = True

    def _slew_return(self) -> bool:
        """One tick of the return: move the reference towards the target at the return speed.

        Returns False (and changes nothing) once the reference is at the target.
        """
        ctl = self.controller
        step = self._return_step
        np.subtract(self._return_target, ctl.ref_q_rad, out=step)
        if float(np.max(np.abs(step))) < 1e-9:
            return False
        dmax = RETURN_SPEED_RAD_S * DT_S
        np.clip(step, -dmax, dmax, out=step)
        ctl.ref_q_rad += step
        np.multiply(step, 1.0 / DT_S, out=ctl.ref_qd_rad_s)
        return True

    def step(
        self,
        frame: SensorFrame,
        command: ActuatorCommand,
        tick: int,
        *,
        heartbeat_age_s: float = 0.0,
        late: bool = False,
        lateness_us: float = 0.0,
        compute_us: float = 0.0,
    ) -> SafetyState:
        """Run one tick: sensors in ``frame``, actuator commands out in ``command``.

        ``frame`` should be :attr:`frame` (then the sensors are in the telemetry without a
        copy); another frame is copied in.
        """
        ctl = self.controller
        st = ctl.state
        ctl.measure(frame)
        if frame is not self.frame:
            self.frame.values[:] = frame.values
        # q, qd, torque, commanded torque (last tick's), reference and the sensor rows are
        # already in place: the safety inputs are a view of the same sample.
        inp = self.inputs
        inp.supply_pressure_pa = frame.supply_pressure_pa
        inp.estop_pressed = frame.estop_pressed
        inp.heartbeat_age_s = heartbeat_age_s
        inp.tick_late = late
        state = self.safety.check(inp, tick)
        if state is not self.last_state:  # enum members are singletons
            self._follow_state(tick)
        if state is SafetyState.RUNNING:
            self._play(tick)
        elif self.returning:
            # The safety layer ends the return once every joint is inside the range; the
            # reference goes on to its target, just inside the soft walls, and holds there.
            tracking = state is SafetyState.IDLE and ctl.mode == Mode.POSITION
            if not (tracking and self._slew_return()):
                # at the target, another idle mode chosen, or the power went off
                self.returning = False
                if tracking:
                    ctl.set_mode(Mode.HOLD)
                    ctl.ref_q_rad[:] = self._return_target  # hold the target: no step
        if state in _POWERED_STATES:
            self.safety.soft_wall_torque(st.q_rad, st.qd_rad_s, ctl.tau_extra_nm)
            if self.returning:  # the slow reference brings these joints in, not the wall
                ctl.tau_extra_nm[self._return_moving] = 0.0
        else:
            ctl.tau_extra_nm[:] = 0.0
        ctl.compute(command)
        self.safety.enforce(command)
        self._pack(frame, tick, lateness_us, compute_us)
        return self.safety.state

    def _play(self, tick: int) -> None:
        prog = self.program
        ctl = self.controller
        i = self.program_index
        if prog is None or i >= prog.n_samples:
            ok, _ = self.safety.request(Request.FINISH, tick)
            if ok:
                self.program_finished = self.program_id
            self._follow_state(tick)
            return
        q = prog.ref_angle_rad[i]
        qd = prog.ref_velocity_rad_s[i]
        tau = prog.ref_torque_nm[i]
        if not prog.intact():
            # The buffer was overwritten under us: hold and latch a fault.
            self.safety.request(Request.ABORT, tick)
            self._follow_state(tick)
            return
        if self.program_mode == Mode.TORQUE:
            # The angle reference means nothing in torque mode; following the arm keeps the
            # jam check's position error at zero.
            ctl.ref_q_rad[:] = ctl.state.q_rad
        else:
            np.minimum(
                np.maximum(q, self._rom_lo, out=ctl.ref_q_rad), self._rom_hi, out=ctl.ref_q_rad
            )
        ctl.ref_qd_rad_s[:] = qd
        lim = ctl.torque_limit_nm
        neg = np.negative(lim, out=self._neg_lim)
        np.minimum(np.maximum(tau, neg, out=ctl.ref_tau_nm), lim, out=ctl.ref_tau_nm)
        self.program_index = i + 1

    def _pack(self, frame: SensorFrame, tick: int, lateness_us: float, compute_us: float) -> None:
        ctl = self.controller
        s = self.sample
        i = self._i_utc
        saf = self.safety
        s[i : i + 11] = (
            time.time(),
            saf.state,
            ctl.mode,
            saf.latched_bits,
            saf.active_bits,
            self.program_id if self.program is not None else 0,
            self.program_index,
            frame.supply_pressure_pa,
            1.0 if frame.estop_pressed else 0.0,
            lateness_us,
            compute_us,
        )
        self.black_box.push(tick, s)

    # ------------------------------------------------------------------ reporting
    def describe_faults(self) -> str:
        """The safety layer's one-line account of the state and its faults."""
        return self.safety.describe()

    @property
    def tripped(self) -> bool:
        """True when a fault is latched (FAULT or ESTOP)."""
        return self.safety.latched_bits != 0


def device_limits() -> SafetyLimits:
    """The widest limits the device allows (36 N m, 3.2 kW, the device ROM): experiments."""
    return SafetyLimits(torque_limit_nm=(MAX_TORQUE_NM,) * N_JOINTS, power_limit_w=3200.0)
