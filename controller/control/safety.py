"""The software safety layer of the LIMPACT controller (paper Section II-F, first layer).

It runs inside the 1 kHz tick: :meth:`SafetyLayer.check` takes one :class:`SafetyInputs` sample
and the tick index, evaluates every trip and returns the safety state; the tick then asks
:attr:`SafetyLayer.power_enabled` / :attr:`SafetyLayer.actuators_allowed` (or calls
:meth:`SafetyLayer.enforce` on its :class:`~controller.backend.ActuatorCommand`) before it writes
to the hardware. Operator commands go through :meth:`SafetyLayer.request`, which answers
``(accepted, reason)`` and never raises.

The clock is an argument (the tick index, 1 ms; seconds are ``tick * DT_S``), so tests drive the
state machine tick by tick, as PX4 tests its failsafe logic. The per-tick path allocates nothing
beyond small Python floats and never lets an exception out: an internal error latches
``Fault.INTERNAL_ERROR`` and goes to the safe state.

Design choices (also in docs/safety.md):

* The per-joint checks are plain Python over the 4 joints, not numpy: with arrays of four
  elements a ufunc call costs more than the scalar arithmetic it replaces.
* Faults are the named flags of :class:`Fault` (as libfranka's reflex flags). The first fault
  since the last reset and every fault that has tripped since are kept as :class:`FaultRecord`
  (joint, sensor channel, measured value, threshold, tick). When several trip in the same tick,
  the lowest bit (the order of :class:`Fault`, sensor faults before motion faults) is first.
* A reset goes to OFF, never straight back to power: the operator powers on again, and power on
  is only granted when every interlock is clear (the paper's "power enable function which
  ensures only a power on when all is in order").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from controller.backend import ActuatorCommand
from controller.checks import check_int_range, check_positive, check_range
from controller.commands import REQUEST_KINDS, Request
from controller.device import (
    DT_S,
    JOINT_LABELS,
    JOINT_NAMES,
    MAX_TORQUE_NM,
    MOTOR_DISPLACEMENT_M3_PER_RAD,
    N_JOINTS,
    RATE_HZ,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
    SPRING_STIFFNESS_NM_PER_RAD,
    SUPPLY_PRESSURE_HIGH_PA,
)

__all__ = [
    "BLACK_BOX_SAMPLES",
    "DEVICE_MAX_POWER_W",
    "RETURN_TIMEOUT_S",
    "RETURN_TOLERANCE_RAD",
    "BlackBox",
    "Fault",
    "FaultRecord",
    "SafetyInputs",
    "SafetyLayer",
    "SafetyLimits",
    "SafetyState",
]

#: Table I: the controlled motor power of one joint reaches 3.2 kW; no limit may exceed it.
DEVICE_MAX_POWER_W = 3200.0
#: Two seconds at 1 kHz.
BLACK_BOX_SAMPLES = 2 * RATE_HZ
#: While the arm is brought back into the patient's range (``return_to_range``), how much
#: further out than it has already been a returning joint may go before the ROM stop trips, rad.
RETURN_TOLERANCE_RAD = 0.02
#: A return into range that has not ended after this long trips the ROM stop, s.
RETURN_TIMEOUT_S = 20.0


class SafetyState(IntEnum):
    """The states of the safety layer and what each allows.

    OFF
        Sensors are read and checked (sensor faults and the e-stop still latch), valves neutral
        (0 V), power enable off. The only way forward is ``power_on``, granted when the last
        checked sample shows no active condition, the e-stop is released and every joint is
        inside the patient range of motion.
    IDLE
        Power on; the controller may only render zero impedance (gravity compensation) or hold
        the current pose, or, after ``return_to_range``, bring the joints that are outside the
        patient range slowly back inside it. All trips except the heartbeat are live.
    ARMED
        A program has been loaded and checked by the server and waits for ``start``; the tick
        still holds. The server heartbeat must stay fresh.
    RUNNING
        The program plays. Reached only from ARMED. ``finish`` (end of the program) or ``stop``
        returns to IDLE; ``abort`` latches FAULT.
    FAULT
        Safe state (power enable off, valves neutral), latched. Left only by ``reset``, which is
        granted once the conditions of the latched faults are gone, and leads to OFF.
    ESTOP
        Safe state entered by the hardware e-stop input or an ``estop`` request. Left only by
        ``reset`` once the e-stop input is released, and leads to OFF.
    """

    OFF = 0
    IDLE = 1
    ARMED = 2
    RUNNING = 3
    FAULT = 4
    ESTOP = 5


class Fault(IntFlag):
    """Named trip flags. The bit order is the priority when several trip in one tick."""

    NONE = 0
    ESTOP = 1 << 0
    NON_FINITE_SENSOR = 1 << 1
    SENSOR_OUT_OF_RANGE = 1 << 2
    STUCK_SENSOR = 1 << 3
    POT_MISMATCH = 1 << 4
    TORQUE_LIMIT = 1 << 5
    POWER_LIMIT = 1 << 6
    ROM_LIMIT = 1 << 7
    JAM = 1 << 8
    HEARTBEAT_LOST = 1 << 9
    OVERRUN_STREAK = 1 << 10
    OPERATOR_ABORT = 1 << 11
    INTERNAL_ERROR = 1 << 12


_N_FAULT_BITS = 13
_FAULT_BY_INDEX = tuple(Fault(1 << i) for i in range(_N_FAULT_BITS))
# Bit indices (slots of the per-fault records).
(
    _I_ESTOP,
    _I_NON_FINITE,
    _I_RANGE,
    _I_STUCK,
    _I_POT,
    _I_TORQUE,
    _I_POWER,
    _I_ROM,
    _I_JAM,
    _I_HEARTBEAT,
    _I_OVERRUN,
    _I_ABORT,
    _I_INTERNAL,
) = range(_N_FAULT_BITS)

# Plain ints for the hot path (IntFlag arithmetic goes through Python-level enum code).
_ESTOP = int(Fault.ESTOP)
_NON_FINITE = int(Fault.NON_FINITE_SENSOR)
_RANGE = int(Fault.SENSOR_OUT_OF_RANGE)
_STUCK = int(Fault.STUCK_SENSOR)
_POT = int(Fault.POT_MISMATCH)
_TORQUE = int(Fault.TORQUE_LIMIT)
_POWER = int(Fault.POWER_LIMIT)
_ROM = int(Fault.ROM_LIMIT)
_JAM = int(Fault.JAM)
_HEARTBEAT = int(Fault.HEARTBEAT_LOST)
_OVERRUN = int(Fault.OVERRUN_STREAK)
_ABORT = int(Fault.OPERATOR_ABORT)
_INTERNAL = int(Fault.INTERNAL_ERROR)

_SENSOR_FAULTS = _NON_FINITE | _RANGE | _STUCK | _POT | _INTERNAL
_MOTION_FAULTS = _TORQUE | _POWER | _ROM | _JAM | _OVERRUN
# Which conditions trip (latch) in which state, indexed by SafetyState. In a safe state new
# conditions are still recorded: they explain what followed the trip.
_TRIPS_IN_STATE = (
    _ESTOP | _SENSOR_FAULTS,  # OFF
    _ESTOP | _SENSOR_FAULTS | _MOTION_FAULTS,  # IDLE
    _ESTOP | _SENSOR_FAULTS | _MOTION_FAULTS | _HEARTBEAT,  # ARMED
    _ESTOP | _SENSOR_FAULTS | _MOTION_FAULTS | _HEARTBEAT,  # RUNNING
    _ESTOP | _SENSOR_FAULTS | _TORQUE | _POWER | _ROM,  # FAULT
    _ESTOP | _SENSOR_FAULTS | _TORQUE | _POWER | _ROM,  # ESTOP
)
# Conditions that refuse power_on / arm / start (the heartbeat is checked apart for arm/start).
_BLOCKS_POWER = _ESTOP | _SENSOR_FAULTS | _MOTION_FAULTS
_POWERED = (SafetyState.IDLE, SafetyState.ARMED, SafetyState.RUNNING)
_RETURN_HINT = "; return_to_range brings the arm back inside the range under supervision"

# Rows of SafetyInputs.values.
_N_ROWS = 9
_ROW_Q, _ROW_QD, _ROW_TAU, _ROW_TAU_CMD, _ROW_Q_REF = range(5)
_ROW_MOTOR, _ROW_POT, _ROW_PA, _ROW_PB = range(5, _N_ROWS)
_ROW_CHANNELS = (
    "joint angle",
    "joint velocity",
    "spring torque",
    "commanded torque",
    "reference angle",
    "motor encoder angle",
    "potentiometer angle",
    "chamber A pressure",
    "chamber B pressure",
)
# Stuck-sensor channels and their redundant partners (index into this tuple).
_STUCK_CHANNELS = (
    "motor encoder angle",
    "potentiometer angle",
    "spring torque",
    "hydraulic torque",
)
_STUCK_PARTNER = (1, 0, 3, 2)
_UNITS = {
    "joint angle": "rad",
    "motor encoder angle": "rad",
    "potentiometer angle": "rad",
    "reference angle": "rad",
    "joint velocity": "rad/s",
    "spring torque": "N m",
    "commanded torque": "N m",
    "hydraulic torque": "N m",
    "chamber A pressure": "Pa",
    "chamber B pressure": "Pa",
    "supply pressure": "Pa",
    "heartbeat age": "s",
}


def _device_tuple(values: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in values)


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of every trip; nothing may reach beyond the device (see :meth:`validate`).

    Per-joint values are tuples in joint order q1..q4. The defaults are documented in
    docs/safety.md; protocol and patient limits are meant to narrow them.

    Parameters
    ----------
    torque_limit_nm : tuple of 4 float
        Trip when |measured spring torque| exceeds it, N m. 0 < x <= MAX_TORQUE_NM (36).
        Default 20 N m (the Table I target; the low supply setting gives about 21 N m).
    power_limit_w : float
        Trip when |tau * qdot| of one joint exceeds it, W. 0 < x <= 3200 (Table I). Default 250.
    rom_min_rad, rom_max_rad : tuple of 4 float
        Patient range of motion, rad; hard trip when a joint passes it. Inside the device ROM.
        Default: the device ROM.
    soft_wall_margin_rad : float
        Width of the virtual wall inside each patient limit, rad. Default 0.087 (5 deg).
    soft_wall_stiffness_nm_per_rad : float
        Wall stiffness, N m/rad; at most the smallest spring stiffness (a rendered stiffness
        above the series spring's is not passive, paper Section IV-D). Default 60.
    soft_wall_damping_nm_s_per_rad : float
        Wall damping against motion into the wall, N m s/rad. Default 2.
    soft_wall_max_torque_nm : float
        Bound on the wall torque, N m. Default 10.
    pot_window_rad : float
        Allowed |potentiometer - motor encoder|, rad. Default 0.05 (2.9 deg).
    heartbeat_timeout_s : float
        Longest allowed server silence in ARMED / RUNNING, s. Default 0.1.
    overrun_streak : int
        Late ticks in a row that trip. Default 20 (libfranka's figure).
    jam_torque_nm, jam_velocity_rad_s, jam_error_rad, jam_error_growth_rad, jam_window_s
        Jam: |torque| and |commanded torque| >= 10 N m, |velocity| <= 0.05 rad/s and
        |reference - angle| >= 0.05 rad on every tick of a window longer than 0.15 s, while the
        error grew by more than 0.02 rad over the last 0.15 s.
    stuck_ticks, stuck_motion_rad, stuck_motion_nm
        Stuck sensor: a value unchanged for >= 100 ticks while its redundant partner moved more
        than 0.02 rad (angles) or 2 N m (torques) since the value last changed.
    sensor_range_margin_rad : float
        An angle reading further than this outside the device ROM is a sensor fault, rad.
        Default 0.35 (20 deg, more than the spring deflection at the 50 N m stall torque).
    pressure_min_pa, pressure_max_pa : float
        Physical range of every pressure reading, Pa. Default -0.2 MPa to 9 MPa (the pump
        unit's 8 MPa plus the relief valve's overshoot).
    """

    torque_limit_nm: tuple[float, ...] = (20.0, 20.0, 20.0, 20.0)
    power_limit_w: float = 250.0
    rom_min_rad: tuple[float, ...] = field(default_factory=lambda: _device_tuple(ROM_MIN_RAD))
    rom_max_rad: tuple[float, ...] = field(default_factory=lambda: _device_tuple(ROM_MAX_RAD))
    soft_wall_margin_rad: float = 0.087
    soft_wall_stiffness_nm_per_rad: float = 60.0
    soft_wall_damping_nm_s_per_rad: float = 2.0
    soft_wall_max_torque_nm: float = 10.0
    pot_window_rad: float = 0.05
    heartbeat_timeout_s: float = 0.1
    overrun_streak: int = 20
    jam_torque_nm: float = 10.0
    jam_velocity_rad_s: float = 0.05
    jam_error_rad: float = 0.05
    jam_error_growth_rad: float = 0.02
    jam_window_s: float = 0.15
    stuck_ticks: int = 100
    stuck_motion_rad: float = 0.02
    stuck_motion_nm: float = 2.0
    sensor_range_margin_rad: float = 0.35
    pressure_min_pa: float = -0.2e6
    pressure_max_pa: float = 9.0e6

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list | np.ndarray):
                object.__setattr__(self, f.name, tuple(float(v) for v in value))
        self.validate()

    @property
    def jam_window_ticks(self) -> int:
        """The jam window in ticks (at least 1)."""
        return max(1, round(self.jam_window_s * RATE_HZ))

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field, its value and the allowed range."""
        check_positive("soft_wall_margin_rad", self.soft_wall_margin_rad, "rad", hi=0.5)
        for name in ("torque_limit_nm", "rom_min_rad", "rom_max_rad"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) != N_JOINTS:
                raise ValueError(f"{name} {value!r} must have {N_JOINTS} values (q1..q4)")
        for j in range(N_JOINTS):
            check_positive(
                f"torque_limit_nm[{j}]", self.torque_limit_nm[j], "N m", hi=MAX_TORQUE_NM
            )
            lo_dev, hi_dev = float(ROM_MIN_RAD[j]), float(ROM_MAX_RAD[j])
            lo = check_range(f"rom_min_rad[{j}]", self.rom_min_rad[j], lo_dev, hi_dev, "rad")
            hi = check_range(f"rom_max_rad[{j}]", self.rom_max_rad[j], lo_dev, hi_dev, "rad")
            span = hi - lo
            if span <= 2.0 * self.soft_wall_margin_rad:
                raise ValueError(
                    f"rom_max_rad[{j}] - rom_min_rad[{j}] {span:g} rad is out of range; allowed "
                    f"> 2 * soft_wall_margin_rad = {2.0 * self.soft_wall_margin_rad:g} rad"
                )
        check_positive("power_limit_w", self.power_limit_w, "W", hi=DEVICE_MAX_POWER_W)
        check_positive(
            "soft_wall_stiffness_nm_per_rad",
            self.soft_wall_stiffness_nm_per_rad,
            "N m/rad",
            hi=float(np.min(SPRING_STIFFNESS_NM_PER_RAD)),
        )
        check_range(
            "soft_wall_damping_nm_s_per_rad",
            self.soft_wall_damping_nm_s_per_rad,
            0.0,
            20.0,
            "N m s/rad",
        )
        check_positive(
            "soft_wall_max_torque_nm", self.soft_wall_max_torque_nm, "N m", hi=MAX_TORQUE_NM
        )
        check_positive("pot_window_rad", self.pot_window_rad, "rad", hi=0.35)
        check_positive("heartbeat_timeout_s", self.heartbeat_timeout_s, "s", hi=1.0)
        check_int_range("overrun_streak", self.overrun_streak, 1, 1000)
        check_positive("jam_torque_nm", self.jam_torque_nm, "N m", hi=MAX_TORQUE_NM)
        check_positive("jam_velocity_rad_s", self.jam_velocity_rad_s, "rad/s", hi=1.0)
        check_positive("jam_error_rad", self.jam_error_rad, "rad", hi=1.0)
        check_positive("jam_error_growth_rad", self.jam_error_growth_rad, "rad", hi=1.0)
        check_range("jam_window_s", self.jam_window_s, 0.01, 1.0, "s")
        check_int_range("stuck_ticks", self.stuck_ticks, 2, 10_000)
        check_positive("stuck_motion_rad", self.stuck_motion_rad, "rad", hi=0.5)
        check_positive("stuck_motion_nm", self.stuck_motion_nm, "N m", hi=MAX_TORQUE_NM)
        check_positive("sensor_range_margin_rad", self.sensor_range_margin_rad, "rad", hi=math.pi)
        check_range("pressure_min_pa", self.pressure_min_pa, -1.0e6, 0.0, "Pa")
        check_range(
            "pressure_max_pa",
            self.pressure_max_pa,
            SUPPLY_PRESSURE_HIGH_PA,
            2.0 * SUPPLY_PRESSURE_HIGH_PA,
            "Pa",
        )


class SafetyInputs:
    """One sample of everything the safety layer checks, preallocated and filled in place.

    Per-joint values are views into one (9, 4) float64 array, so that one call checks them all
    for non-finite values; write into them (``inputs.q_rad[:] = q``), do not rebind them.
    ``heartbeat_age_s`` may be ``math.inf`` ("no heartbeat heard yet"); NaN there is a sensor
    fault.
    """

    __slots__ = (
        "_rows",
        "_values",
        "estop_pressed",
        "heartbeat_age_s",
        "supply_pressure_pa",
        "tick_late",
    )

    #: Row order of :attr:`values`.
    ROWS = (
        "q_rad",
        "qd_rad_s",
        "torque_nm",
        "torque_cmd_nm",
        "q_ref_rad",
        "motor_angle_rad",
        "pot_angle_rad",
        "pressure_a_pa",
        "pressure_b_pa",
    )

    def __init__(self, buffer: np.ndarray | None = None) -> None:
        """``buffer``: an optional float64 (9, 4) array (rows in :attr:`ROWS` order) to use."""
        if buffer is None:
            buffer = np.zeros((_N_ROWS, N_JOINTS))
        elif buffer.shape != (_N_ROWS, N_JOINTS) or buffer.dtype != np.float64:
            raise ValueError(f"buffer must be float64 of shape ({_N_ROWS}, {N_JOINTS})")
        self._values = buffer
        # The row views are made once: taking a view per access would allocate in the tick.
        self._rows = tuple(self._values[i] for i in range(_N_ROWS))
        self.supply_pressure_pa = 0.0
        self.heartbeat_age_s = math.inf
        self.tick_late = False
        self.estop_pressed = False

    @property
    def values(self) -> np.ndarray:
        """All per-joint rows, shape (9, 4)."""
        return self._values

    @property
    def q_rad(self) -> np.ndarray:
        """Joint angle, rad."""
        result: np.ndarray = self._rows[_ROW_Q]
        return result

    @property
    def qd_rad_s(self) -> np.ndarray:
        """Joint velocity, rad/s."""
        result: np.ndarray = self._rows[_ROW_QD]
        return result

    @property
    def torque_nm(self) -> np.ndarray:
        """Measured spring torque, N m."""
        result: np.ndarray = self._rows[_ROW_TAU]
        return result

    @property
    def torque_cmd_nm(self) -> np.ndarray:
        """Commanded joint torque, N m."""
        result: np.ndarray = self._rows[_ROW_TAU_CMD]
        return result

    @property
    def q_ref_rad(self) -> np.ndarray:
        """Reference joint angle, rad (the jam check's position error is ``q_ref - q``)."""
        result: np.ndarray = self._rows[_ROW_Q_REF]
        return result

    @property
    def motor_angle_rad(self) -> np.ndarray:
        """Motor angle from the encoder, rad."""
        result: np.ndarray = self._rows[_ROW_MOTOR]
        return result

    @property
    def pot_angle_rad(self) -> np.ndarray:
        """Motor angle from the redundant potentiometer, rad."""
        result: np.ndarray = self._rows[_ROW_POT]
        return result

    @property
    def pressure_a_pa(self) -> np.ndarray:
        """Chamber A pressure, Pa."""
        result: np.ndarray = self._rows[_ROW_PA]
        return result

    @property
    def pressure_b_pa(self) -> np.ndarray:
        """Chamber B pressure, Pa."""
        result: np.ndarray = self._rows[_ROW_PB]
        return result


def _fmt_quantity(value: float, unit: str) -> str:
    if unit == "rad":
        return f"{value:.3f} rad ({math.degrees(value):.1f} deg)"
    if unit == "Pa":
        return f"{value / 1e6:.2f} MPa"
    if unit == "N m":
        return f"{value:.2f} N m"
    if unit == "s":
        return f"{value:.3f} s"
    return f"{value:.3g} {unit}".rstrip()


@dataclass(frozen=True)
class FaultRecord:
    """One trip: which flag, where, the measured value, the threshold it crossed, and when.

    ``joint`` is 0-based (-1 when the fault is not tied to a joint); ``channel`` names the
    sensor or input concerned.
    """

    fault: Fault
    joint: int
    channel: str
    value: float
    threshold: float
    tick: int

    @property
    def time_s(self) -> float:
        """Time of the trip, s (tick index times the tick period)."""
        return self.tick * DT_S

    def describe(self) -> str:
        """One line for the operator, e.g. 'torque limit on q2 (shoulder flexion): 31.2 N m >
        30.0 N m'."""
        f = self.fault
        v, t = self.value, self.threshold
        where = ""
        if 0 <= self.joint < N_JOINTS:
            where = f" on {JOINT_NAMES[self.joint]} ({JOINT_LABELS[self.joint]})"
        op = "<" if v < t else ">"
        if f == Fault.TORQUE_LIMIT:
            return f"torque limit{where}: {v:.1f} N m > {t:.1f} N m"
        if f == Fault.POWER_LIMIT:
            return f"power limit{where}: {v:.1f} W > {t:.1f} W"
        if f == Fault.ROM_LIMIT:
            side = "min" if op == "<" else "max"
            return (
                f"range-of-motion stop{where}: {_fmt_quantity(v, 'rad')} {op} {side} "
                f"{_fmt_quantity(t, 'rad')}"
            )
        if f == Fault.POT_MISMATCH:
            return (
                f"potentiometer/encoder mismatch{where}: |pot - encoder| {v:.3f} rad > {t:.3f} rad"
            )
        if f == Fault.NON_FINITE_SENSOR:
            return f"non-finite sensor value{where}: {self.channel} = {v}"
        if f == Fault.SENSOR_OUT_OF_RANGE:
            unit = _UNITS.get(self.channel, "")
            return (
                f"sensor out of range{where}: {self.channel} {_fmt_quantity(v, unit)} {op} "
                f"{_fmt_quantity(t, unit)}"
            )
        if f == Fault.STUCK_SENSOR:
            idx = _STUCK_CHANNELS.index(self.channel) if self.channel in _STUCK_CHANNELS else 0
            partner = _STUCK_CHANNELS[_STUCK_PARTNER[idx]]
            unit = _UNITS.get(partner, "")
            return (
                f"stuck sensor{where}: {self.channel} unchanged while {partner} moved "
                f"{v:.3f} {unit} > {t:.3f} {unit}"
            )
        if f == Fault.JAM:
            return (
                f"jam{where}: tracking error grew {v:.3f} rad > {t:.3f} rad while stalled at "
                "high torque"
            )
        if f == Fault.HEARTBEAT_LOST:
            return f"server heartbeat lost: silent {v:.3f} s > {t:.3f} s"
        if f == Fault.OVERRUN_STREAK:
            return f"overrun streak: {v:.0f} late ticks in a row (limit {t:.0f})"
        if f == Fault.ESTOP:
            if self.channel == "e-stop request":
                return "e-stop: requested by the operator"
            return "e-stop: hardware input pressed"
        if f == Fault.OPERATOR_ABORT:
            names = [s.name for s in SafetyState]
            state = names[int(v)] if 0 <= v < len(names) else f"{v:g}"
            return f"operator abort (in {state})"
        if f == Fault.INTERNAL_ERROR:
            return f"internal error in the safety check: {self.channel}"
        return f"{f.name}{where}: {self.channel} {v:g} (threshold {t:g})"


class BlackBox:
    """A preallocated ring of the newest samples (default 2 s at 1 kHz) with their tick indices.

    :meth:`push` copies into the ring without allocating; :meth:`snapshot` returns copies in
    time order. :meth:`freeze` stops recording (the safety layer freezes its box at a trip so
    that the seconds before the trip are kept) until :meth:`unfreeze`.

    Parameters
    ----------
    width : int
        Length of one sample vector (float64).
    capacity : int
        Number of samples kept, default 2000.
    """

    def __init__(self, width: int, capacity: int = BLACK_BOX_SAMPLES) -> None:
        width = check_int_range("width", width, 1, 100_000)
        capacity = check_int_range("capacity", capacity, 1, 10_000_000)
        self._ticks = np.zeros(capacity, dtype=np.int64)
        self._samples = np.zeros((capacity, width))
        self._next = 0
        self._count = 0
        self._frozen = False

    @property
    def capacity(self) -> int:
        """Number of samples the ring holds."""
        return int(self._ticks.shape[0])

    @property
    def width(self) -> int:
        """Length of one sample vector."""
        return int(self._samples.shape[1])

    @property
    def frozen(self) -> bool:
        """True while pushes are ignored."""
        return self._frozen

    def __len__(self) -> int:
        return min(self._count, self.capacity)

    def push(self, tick: int, sample: np.ndarray) -> None:
        """Store ``sample`` (shape (width,)) under ``tick``, overwriting the oldest when full.

        Ignored while frozen.
        """
        if self._frozen:
            return
        i = self._next
        self._ticks[i] = tick
        self._samples[i] = sample
        i += 1
        self._next = 0 if i == self._ticks.shape[0] else i
        self._count += 1

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Return copies ``(ticks (n,), samples (n, width))``, oldest first."""
        n = len(self)
        if self._count <= self.capacity:
            return self._ticks[:n].copy(), self._samples[:n].copy()
        start = self._next
        order = np.concatenate((np.arange(start, n), np.arange(0, start)))
        return self._ticks[order], self._samples[order]

    def freeze(self) -> None:
        """Stop recording, keeping what the ring holds."""
        self._frozen = True

    def unfreeze(self) -> None:
        """Resume recording."""
        self._frozen = False


class SafetyLayer:
    """The safety state machine and its trips (see :class:`SafetyState` for the states).

    Parameters
    ----------
    limits : SafetyLimits, optional
        Thresholds; defaults to ``SafetyLimits()``.
    black_box : BlackBox, optional
        Frozen at the first trip after a reset and unfrozen by the reset; the tick pushes
        samples into it.

    Notes
    -----
    Requests (:meth:`request`): ``power_on`` (OFF -> IDLE), ``power_off`` (IDLE/ARMED/RUNNING ->
    OFF), ``arm`` (IDLE -> ARMED, needs ``program_checked=True`` and a fresh heartbeat), ``start``
    (ARMED -> RUNNING), ``stop`` (ARMED/RUNNING -> IDLE), ``finish`` (end of program, RUNNING ->
    IDLE), ``abort`` (IDLE/ARMED/RUNNING -> FAULT, latched as ``OPERATOR_ABORT``), ``reset``
    (FAULT/ESTOP -> OFF when the conditions are gone), ``estop`` (any -> ESTOP),
    ``return_to_range`` (OFF/FAULT/ESTOP -> IDLE when the only condition is a joint outside the
    patient range: clears the latch and lets that joint come back, see :attr:`returning`).
    The requests that make things safer (``power_off``, ``stop``, ``abort``, ``estop``) are
    never refused; where they would change nothing they say so.
    """

    def __init__(self, limits: SafetyLimits | None = None, black_box: BlackBox | None = None):
        self._limits = SafetyLimits() if limits is None else limits
        self._black_box = black_box
        self._state = SafetyState.OFF
        self._state_since_tick = 0
        self._latched = 0
        self._faults: list[FaultRecord] = []
        self._cond = 0
        self._checked = False
        self._last_tick = 0
        self._hb_age = math.inf
        self._late_streak = 0
        # Per-fault-bit record of the first place each condition was seen in the last check.
        self._slot_joint = [-1] * _N_FAULT_BITS
        self._slot_channel = [""] * _N_FAULT_BITS
        self._slot_value = [0.0] * _N_FAULT_BITS
        self._slot_threshold = [0.0] * _N_FAULT_BITS
        # Stuck detector, flat [channel * N_JOINTS + joint].
        n = len(_STUCK_CHANNELS) * N_JOINTS
        self._stuck_last = [0.0] * n
        self._stuck_same = [0] * n
        self._stuck_anchor = [0.0] * n
        self._stuck_primed = False
        self._finite = np.zeros((_N_ROWS, N_JOINTS), dtype=bool)
        # return_to_range: per joint, how far outside the patient ROM it still is (rad), or -1
        # once it is inside (or was inside when the return began: no allowance at all).
        self._returning = False
        self._ret_excess = [-1.0] * N_JOINTS
        self._ret_deadline_tick = 0
        self._q_last: list[float] = [0.0] * N_JOINTS
        self._apply_limits(self._limits)

    # ----------------------------------------------------------------------------- limits
    def _apply_limits(self, lim: SafetyLimits) -> None:
        self._limits = lim
        self._tlim = list(lim.torque_limit_nm)
        self._plim = float(lim.power_limit_w)
        self._rmin = list(lim.rom_min_rad)
        self._rmax = list(lim.rom_max_rad)
        self._wall_lo = [lo + lim.soft_wall_margin_rad for lo in lim.rom_min_rad]
        self._wall_hi = [hi - lim.soft_wall_margin_rad for hi in lim.rom_max_rad]
        m = lim.sensor_range_margin_rad
        self._ang_lo = [float(v) - m for v in ROM_MIN_RAD]
        self._ang_hi = [float(v) + m for v in ROM_MAX_RAD]
        self._jam_ticks = lim.jam_window_ticks
        self._jam_streak = [0] * N_JOINTS
        self._jam_hist = [[0.0] * self._jam_ticks for _ in range(N_JOINTS)]
        self._jam_pos = 0
        self._stuck_thr = (
            lim.stuck_motion_rad,
            lim.stuck_motion_rad,
            lim.stuck_motion_nm,
            lim.stuck_motion_nm,
        )

    @property
    def limits(self) -> SafetyLimits:
        """The thresholds in force."""
        return self._limits

    def set_limits(self, limits: SafetyLimits) -> tuple[bool, str]:
        """Replace the thresholds; refused in ARMED and RUNNING (never under a program)."""
        if self._state in (SafetyState.ARMED, SafetyState.RUNNING):
            return False, (
                f"set_limits refused in {self._state.name}: stop the program first (IDLE or OFF)"
            )
        if self._returning:
            return False, (
                "set_limits refused in IDLE: the arm is returning into the patient range; "
                "wait for the return to end (or power_off)"
            )
        if not isinstance(limits, SafetyLimits):
            return False, f"set_limits refused: {limits!r} is not a SafetyLimits"
        try:
            limits.validate()
        except ValueError as exc:
            return False, f"set_limits refused: {exc}"
        self._apply_limits(limits)
        return True, "set_limits: accepted"

    # ----------------------------------------------------------------------------- state
    @property
    def state(self) -> SafetyState:
        """The current state."""
        return self._state

    @property
    def state_since_tick(self) -> int:
        """Tick of the last state change."""
        return self._state_since_tick

    @property
    def returning(self) -> bool:
        """True while ``return_to_range`` brings the arm back inside the patient ROM (IDLE)."""
        return self._returning

    @property
    def power_enabled(self) -> bool:
        """True when the power enable output may be on (IDLE, ARMED, RUNNING)."""
        return self._state in _POWERED

    @property
    def actuators_allowed(self) -> bool:
        """True when the valves may be commanded; otherwise the tick writes 0 V (spool centred)."""
        return self._state in _POWERED

    @property
    def program_may_play(self) -> bool:
        """True in RUNNING only: the tick may advance the loaded program."""
        return self._state is SafetyState.RUNNING

    @property
    def latched(self) -> Fault:
        """Every fault that has tripped since the last reset."""
        return Fault(self._latched)

    @property
    def active(self) -> Fault:
        """Every condition present in the last checked sample (tripping or not in this state)."""
        return Fault(self._cond)

    @property
    def latched_bits(self) -> int:
        """:attr:`latched` as a plain int (cheap enough for the per-tick telemetry)."""
        return self._latched

    @property
    def active_bits(self) -> int:
        """:attr:`active` as a plain int (cheap enough for the per-tick telemetry)."""
        return self._cond

    @property
    def first_fault(self) -> FaultRecord | None:
        """The first fault since the last reset, or None."""
        return self._faults[0] if self._faults else None

    @property
    def faults(self) -> tuple[FaultRecord, ...]:
        """Every fault since the last reset, in the order they tripped."""
        return tuple(self._faults)

    def describe(self) -> str:
        """The state and the faults since the last reset, first fault first, one line."""
        if not self._faults:
            return f"{self._state.name}: no fault"
        parts = "; ".join(r.describe() for r in self._faults)
        return f"{self._state.name}: {parts}"

    def enforce(self, command: ActuatorCommand) -> None:
        """Make ``command`` obey the state: in a safe state, valves 0 V and power enable off."""
        allowed = self._state in _POWERED
        if not allowed:
            command.valve_command_v.fill(0.0)
        command.power_enable = allowed
        command.beacon = allowed

    # ----------------------------------------------------------------------------- soft wall
    def soft_wall_torque(self, q: np.ndarray, qd: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the virtual-wall torque near the patient limits into ``out`` and return it.

        Inside ``soft_wall_margin_rad`` of a limit the wall pushes back with
        ``k * penetration + d * (velocity into the wall)``, bounded by
        ``soft_wall_max_torque_nm``; elsewhere it is 0. The torque never pulls towards a
        limit. Non-finite inputs give 0 (the check trips on them).

        Parameters
        ----------
        q : ndarray (4,)
            Joint angles, rad.
        qd : ndarray (4,)
            Joint velocities, rad/s.
        out : ndarray (4,)
            Written in place, N m.
        """
        lim = self._limits
        k = lim.soft_wall_stiffness_nm_per_rad
        d = lim.soft_wall_damping_nm_s_per_rad
        tmax = lim.soft_wall_max_torque_nm
        qs = q.tolist()
        qds = qd.tolist()
        for j in range(N_JOINTS):
            qj = qs[j]
            vj = qds[j]
            tau = 0.0
            pen = self._wall_lo[j] - qj
            if pen > 0.0:
                tau = k * pen + (d * -vj if vj < 0.0 else 0.0)
                tau = tau if tau < tmax else tmax
            else:
                pen = qj - self._wall_hi[j]
                if pen > 0.0:
                    tau = k * pen + (d * vj if vj > 0.0 else 0.0)
                    tau = -(tau if tau < tmax else tmax)
            if tau != tau:  # NaN velocity: no wall torque this tick
                tau = 0.0
            out[j] = tau
        return out

    # ----------------------------------------------------------------------------- check
    def check(self, inputs: SafetyInputs, tick: int) -> SafetyState:
        """Check one sample and apply any trip; return the state. Never raises.

        Parameters
        ----------
        inputs : SafetyInputs
            This tick's sample.
        tick : int
            This tick's index (the clock).
        """
        try:
            self._check(inputs, tick)
        except Exception as exc:  # the tick must reach the safe state, not crash
            self._latch_internal(type(exc).__name__, tick)
        return self._state

    def _note(self, bit_index: int, joint: int, channel: str, value: float, thr: float) -> None:
        self._slot_joint[bit_index] = joint
        self._slot_channel[bit_index] = channel
        self._slot_value[bit_index] = value
        self._slot_threshold[bit_index] = thr

    def _check(self, inp: SafetyInputs, tick: int) -> None:
        lim = self._limits
        state = self._state
        cond = 0
        self._last_tick = tick
        self._checked = True

        if inp.estop_pressed:
            cond |= _ESTOP
            self._note(_I_ESTOP, -1, "e-stop input", 1.0, 0.0)

        if inp.tick_late:
            self._late_streak += 1
            if self._late_streak >= lim.overrun_streak:
                cond |= _OVERRUN
                streak = float(self._late_streak)
                self._note(_I_OVERRUN, -1, "late ticks", streak, float(lim.overrun_streak))
        else:
            self._late_streak = 0

        values = inp._values
        hb = float(inp.heartbeat_age_s)
        supply = float(inp.supply_pressure_pa)
        self._hb_age = hb
        finite = np.isfinite(values, out=self._finite)
        if not (finite.all() and math.isfinite(supply) and hb == hb):  # hb may be inf, not NaN
            cond |= _NON_FINITE
            self._note_non_finite(values, supply, hb)
        else:
            cond |= self._check_joints(values.tolist(), state in _POWERED)
            p_lo = lim.pressure_min_pa
            p_hi = lim.pressure_max_pa
            if (supply < p_lo or supply > p_hi) and not cond & _RANGE:
                cond |= _RANGE
                self._note(_I_RANGE, -1, "supply pressure", supply, p_lo if supply < p_lo else p_hi)
            if hb > lim.heartbeat_timeout_s:
                cond |= _HEARTBEAT
                self._note(_I_HEARTBEAT, -1, "heartbeat age", hb, lim.heartbeat_timeout_s)

        self._cond = cond
        trips = _TRIPS_IN_STATE[state]
        if self._returning:
            # A return is motion the server started and watches: like a program, it trips
            # when the server's heartbeat goes stale.
            trips |= _HEARTBEAT
            self._follow_return()
        new = cond & trips & ~self._latched
        if new:
            self._trip(new, tick)
        elif cond & _ESTOP and state is not SafetyState.ESTOP:
            self._enter(SafetyState.ESTOP, tick)

    def _note_non_finite(self, values: np.ndarray, supply: float, hb: float) -> None:
        finite = np.isfinite(values)
        if not finite.all():
            row, joint = np.unravel_index(int(np.argmin(finite)), finite.shape)
            value = float(values[row, joint])
            self._note(_I_NON_FINITE, int(joint), _ROW_CHANNELS[int(row)], value, 0.0)
        elif not math.isfinite(supply):
            self._note(_I_NON_FINITE, -1, "supply pressure", supply, 0.0)
        else:
            self._note(_I_NON_FINITE, -1, "heartbeat age", hb, 0.0)

    def _check_joints(self, rows: list[list[float]], powered: bool) -> int:
        lim = self._limits
        q_row = rows[_ROW_Q]
        qd_row = rows[_ROW_QD]
        tau_row = rows[_ROW_TAU]
        cmd_row = rows[_ROW_TAU_CMD]
        ref_row = rows[_ROW_Q_REF]
        mot_row = rows[_ROW_MOTOR]
        pot_row = rows[_ROW_POT]
        pa_row = rows[_ROW_PA]
        pb_row = rows[_ROW_PB]
        tlim = self._tlim
        plim = self._plim
        rmin = self._rmin
        rmax = self._rmax
        ang_lo = self._ang_lo
        ang_hi = self._ang_hi
        p_lo = lim.pressure_min_pa
        p_hi = lim.pressure_max_pa
        window = lim.pot_window_rad
        note = self._note
        cond = 0

        for j in range(N_JOINTS):
            q = q_row[j]
            tau = tau_row[j]
            atau = abs(tau)
            if atau > tlim[j] and not cond & _TORQUE:
                cond |= _TORQUE
                note(_I_TORQUE, j, "spring torque", atau, tlim[j])
            power = abs(tau * qd_row[j])
            if power > plim and not cond & _POWER:
                cond |= _POWER
                note(_I_POWER, j, "joint power", power, plim)
            if (
                (q > rmax[j] or q < rmin[j])
                and not cond & _ROM
                and not (self._returning and self._return_allows(j, q))
            ):
                cond |= _ROM
                note(_I_ROM, j, "joint angle", q, rmax[j] if q > rmax[j] else rmin[j])
            mot = mot_row[j]
            pot = pot_row[j]
            diff = abs(pot - mot)
            if diff > window and not cond & _POT:
                cond |= _POT
                note(_I_POT, j, "potentiometer angle", diff, window)
            if not cond & _RANGE:
                lo = ang_lo[j]
                hi = ang_hi[j]
                pa = pa_row[j]
                pb = pb_row[j]
                if q < lo or q > hi:
                    cond |= _RANGE
                    note(_I_RANGE, j, "joint angle", q, lo if q < lo else hi)
                elif mot < lo or mot > hi:
                    cond |= _RANGE
                    note(_I_RANGE, j, "motor encoder angle", mot, lo if mot < lo else hi)
                elif pot < lo or pot > hi:
                    cond |= _RANGE
                    note(_I_RANGE, j, "potentiometer angle", pot, lo if pot < lo else hi)
                elif pa < p_lo or pa > p_hi:
                    cond |= _RANGE
                    note(_I_RANGE, j, "chamber A pressure", pa, p_lo if pa < p_lo else p_hi)
                elif pb < p_lo or pb > p_hi:
                    cond |= _RANGE
                    note(_I_RANGE, j, "chamber B pressure", pb, p_lo if pb < p_lo else p_hi)

        self._q_last = q_row
        cond |= self._check_stuck(mot_row, pot_row, tau_row, pa_row, pb_row, powered)
        if powered:
            cond |= self._check_jam(q_row, qd_row, tau_row, cmd_row, ref_row)
        else:
            streak = self._jam_streak
            for j in range(N_JOINTS):
                streak[j] = 0
        return cond

    def _return_allows(self, j: int, q: float) -> bool:
        """During ``return_to_range``: may joint ``j`` be outside the ROM at ``q`` this tick?

        Only a joint that was outside when the return began, only until the deadline, never
        more than :data:`RETURN_TOLERANCE_RAD` further out than it has already been, and never
        again once it has come back inside.
        """
        best = self._ret_excess[j]
        if best < 0.0 or self._last_tick > self._ret_deadline_tick:
            return False
        excess = q - self._rmax[j] if q > self._rmax[j] else self._rmin[j] - q
        if excess > best + RETURN_TOLERANCE_RAD:
            return False
        if excess < best:
            self._ret_excess[j] = excess
        return True

    def _follow_return(self) -> None:
        """A joint back inside the ROM loses its allowance; when all are inside, the return ends."""
        excess = self._ret_excess
        done = True
        for j, q in enumerate(self._q_last):
            if excess[j] >= 0.0:
                if self._rmin[j] <= q <= self._rmax[j]:
                    excess[j] = -1.0
                else:
                    done = False
        if done:
            self._returning = False

    def _joints_outside(self) -> list[tuple[int, float, float]]:
        """(joint, angle, limit passed) of each joint outside the patient ROM in the last sample."""
        out = []
        for j, q in enumerate(self._q_last):
            if q > self._rmax[j]:
                out.append((j, q, self._rmax[j]))
            elif q < self._rmin[j]:
                out.append((j, q, self._rmin[j]))
        return out

    def _check_stuck(
        self,
        mot_row: list[float],
        pot_row: list[float],
        tau_row: list[float],
        pa_row: list[float],
        pb_row: list[float],
        powered: bool,
    ) -> int:
        # The rule: a value exactly equal to its previous value for >= stuck_ticks ticks while
        # its redundant partner has moved more than the motion threshold since the value last
        # changed. A resting arm leaves both partners still, so it never trips. The torque pair
        # (spring torque vs chamber pressures) only counts while power is on: with the supply
        # cut the pressures say nothing about the torque.
        disp = MOTOR_DISPLACEMENT_M3_PER_RAD
        hyd_row = [(pa_row[j] - pb_row[j]) * disp for j in range(N_JOINTS)]
        chans = (mot_row, pot_row, tau_row, hyd_row)
        last = self._stuck_last
        same = self._stuck_same
        anchor = self._stuck_anchor
        n_stuck = self._limits.stuck_ticks
        cond = 0
        if not self._stuck_primed:
            for c in range(len(chans)):
                partner = chans[_STUCK_PARTNER[c]]
                for j in range(N_JOINTS):
                    k = c * N_JOINTS + j
                    last[k] = chans[c][j]
                    anchor[k] = partner[j]
                    same[k] = 0
            self._stuck_primed = True
            return 0
        for c in range(len(chans)):
            row = chans[c]
            partner = chans[_STUCK_PARTNER[c]]
            thr = self._stuck_thr[c]
            base = c * N_JOINTS
            live = powered or c < 2
            for j in range(N_JOINTS):
                k = base + j
                x = row[j]
                if x != last[k] or not live:
                    last[k] = x
                    same[k] = 0
                    anchor[k] = partner[j]
                    continue
                n = same[k] + 1
                same[k] = n
                if n >= n_stuck:
                    moved = abs(partner[j] - anchor[k])
                    if moved > thr and not cond & _STUCK:
                        cond |= _STUCK
                        self._note(_I_STUCK, j, _STUCK_CHANNELS[c], moved, thr)
        return cond

    def _check_jam(
        self,
        q_row: list[float],
        qd_row: list[float],
        tau_row: list[float],
        cmd_row: list[float],
        ref_row: list[float],
    ) -> int:
        # Stalled: the device pushes hard (measured and commanded torque high), the joint does not
        # move, and it is well off its reference. A jam: stalled on every tick of a window of
        # jam_window ticks while the tracking error grew by more than jam_error_growth.
        lim = self._limits
        t_min = lim.jam_torque_nm
        v_max = lim.jam_velocity_rad_s
        e_min = lim.jam_error_rad
        growth_min = lim.jam_error_growth_rad
        window = self._jam_ticks
        pos = self._jam_pos
        streak = self._jam_streak
        cond = 0
        for j in range(N_JOINTS):
            err = abs(ref_row[j] - q_row[j])
            hist = self._jam_hist[j]
            old = hist[pos]
            hist[pos] = err
            if (
                abs(tau_row[j]) >= t_min
                and abs(cmd_row[j]) >= t_min
                and abs(qd_row[j]) <= v_max
                and err >= e_min
            ):
                n = streak[j] + 1
                streak[j] = n
                if n > window:
                    growth = err - old
                    if growth > growth_min and not cond & _JAM:
                        cond |= _JAM
                        self._note(_I_JAM, j, "tracking error", growth, growth_min)
            else:
                streak[j] = 0
        pos += 1
        self._jam_pos = 0 if pos == window else pos
        return cond

    # ----------------------------------------------------------------------------- trips
    def _record(self, bits: int, tick: int) -> None:
        for i in range(_N_FAULT_BITS):
            if bits & (1 << i):
                self._faults.append(
                    FaultRecord(
                        fault=_FAULT_BY_INDEX[i],
                        joint=self._slot_joint[i],
                        channel=self._slot_channel[i],
                        value=self._slot_value[i],
                        threshold=self._slot_threshold[i],
                        tick=tick,
                    )
                )
        if not self._latched and self._black_box is not None:
            self._black_box.freeze()
        self._latched |= bits

    def _trip(self, bits: int, tick: int) -> None:
        self._record(bits, tick)
        if (self._cond | bits) & _ESTOP or self._state is SafetyState.ESTOP:
            target = SafetyState.ESTOP
        else:
            target = SafetyState.FAULT
        if target is not self._state:
            self._enter(target, tick)

    def _latch_internal(self, what: str, tick: int) -> None:
        try:
            self._note(_I_INTERNAL, -1, what, 0.0, 0.0)
            self._cond |= _INTERNAL
            if not self._latched & _INTERNAL:
                self._record(_INTERNAL, tick)
            if self._state is not SafetyState.ESTOP:
                self._enter(SafetyState.FAULT, tick)
        except Exception:  # last resort: the state must still become safe
            self._state = SafetyState.FAULT

    def _enter(self, state: SafetyState, tick: int) -> None:
        if state is not SafetyState.IDLE:
            self._returning = False
        self._state = state
        self._state_since_tick = tick

    # ----------------------------------------------------------------------------- requests
    def request(self, kind: str, tick: int, *, program_checked: bool = False) -> tuple[bool, str]:
        """Ask for a transition; return ``(accepted, reason)``. Never raises.

        Parameters
        ----------
        kind : str
            A :class:`~controller.commands.Request` (one of
            :data:`controller.commands.REQUEST_KINDS`).
        tick : int
            The tick at which the request is handled (the clock).
        program_checked : bool
            For ``arm``: the server has loaded the program and checked it against the limits.

        Returns
        -------
        (bool, str)
            Whether the request was carried out, and why not (naming the current state and
            what is needed) or what changed.
        """
        handler = _HANDLERS.get(kind) if isinstance(kind, str) else None
        if handler is None:
            return False, (
                f"request {kind!r} refused in {self._state.name}: unknown; allowed: "
                + ", ".join(REQUEST_KINDS)
            )
        try:
            result: tuple[bool, str] = handler(self, tick, program_checked)
            return result
        except Exception as exc:  # a request must never crash the tick
            self._latch_internal(type(exc).__name__, tick)
            return False, f"{kind} failed in {self._state.name}: internal error {exc!r}"

    def _move(self, kind: str, target: SafetyState, tick: int) -> tuple[bool, str]:
        old = self._state
        self._enter(target, tick)
        return True, f"{kind}: {old.name} -> {target.name}"

    def _blocking_text(self, mask: int) -> str:
        texts = []
        for i in range(_N_FAULT_BITS):
            if mask & (1 << i):
                rec = FaultRecord(
                    fault=_FAULT_BY_INDEX[i],
                    joint=self._slot_joint[i],
                    channel=self._slot_channel[i],
                    value=self._slot_value[i],
                    threshold=self._slot_threshold[i],
                    tick=self._last_tick,
                )
                texts.append(rec.describe())
        return "; ".join(texts)

    def _safe_state_refusal(self, kind: str) -> tuple[bool, str]:
        if self._state is SafetyState.ESTOP:
            return False, (
                f"{kind} refused in ESTOP: release the e-stop and reset first (then power_on)"
            )
        return False, f"{kind} refused in FAULT: reset the latched fault first (then power_on)"

    def _req_power_on(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st in (SafetyState.FAULT, SafetyState.ESTOP):
            return self._safe_state_refusal("power_on")
        if st is not SafetyState.OFF:
            return False, f"power_on refused in {st.name}: power is already on"
        if not self._checked:
            return False, "power_on refused in OFF: no sensor sample has been checked yet"
        blocking = self._cond & _BLOCKS_POWER
        if blocking & _ESTOP:
            return False, "power_on refused in OFF: release the e-stop first"
        if blocking:
            return False, (
                f"power_on refused in OFF: clear this first: {self._blocking_text(blocking)}"
                + _RETURN_HINT * (blocking == _ROM)
            )
        return self._move("power_on", SafetyState.IDLE, tick)

    def _req_power_off(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st in _POWERED:
            return self._move("power_off", SafetyState.OFF, tick)
        return True, f"power_off: no change, power is already off in {st.name}"

    def _heartbeat_refusal(self, kind: str) -> tuple[bool, str] | None:
        timeout = self._limits.heartbeat_timeout_s
        if not self._hb_age <= timeout:
            return False, (
                f"{kind} refused in {self._state.name}: the server heartbeat is stale "
                f"({self._hb_age:.3f} s > {timeout:.3f} s); it must be fresh"
            )
        return None

    def _req_arm(self, tick: int, program_checked: bool) -> tuple[bool, str]:
        st = self._state
        if st in (SafetyState.FAULT, SafetyState.ESTOP):
            return self._safe_state_refusal("arm")
        if st is SafetyState.OFF:
            return False, "arm refused in OFF: power_on first (IDLE is needed)"
        if st is not SafetyState.IDLE:
            return False, f"arm refused in {st.name}: stop first (IDLE is needed)"
        if self._returning:
            return False, (
                "arm refused in IDLE: the arm is still returning into the patient range; wait "
                "for the return to end"
            )
        if not program_checked:
            return False, "arm refused in IDLE: load a program and have it checked first"
        stale = self._heartbeat_refusal("arm")
        if stale is not None:
            return stale
        blocking = self._cond & _BLOCKS_POWER
        if blocking:
            return False, f"arm refused in IDLE: clear this first: {self._blocking_text(blocking)}"
        return self._move("arm", SafetyState.ARMED, tick)

    def _req_start(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st in (SafetyState.FAULT, SafetyState.ESTOP):
            return self._safe_state_refusal("start")
        if st is SafetyState.RUNNING:
            return False, "start refused in RUNNING: a program is already playing"
        if st is not SafetyState.ARMED:
            return False, f"start refused in {st.name}: arm a checked program first (ARMED)"
        stale = self._heartbeat_refusal("start")
        if stale is not None:
            return stale
        blocking = self._cond & _BLOCKS_POWER
        if blocking:
            return False, (
                f"start refused in ARMED: clear this first: {self._blocking_text(blocking)}"
            )
        return self._move("start", SafetyState.RUNNING, tick)

    def _req_stop(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st in (SafetyState.ARMED, SafetyState.RUNNING):
            return self._move("stop", SafetyState.IDLE, tick)
        return True, f"stop: no change, no program is armed or playing in {st.name}"

    def _req_finish(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st is SafetyState.RUNNING:
            return self._move("finish", SafetyState.IDLE, tick)
        return False, f"finish refused in {st.name}: no program is playing (RUNNING is needed)"

    def _req_abort(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st in _POWERED:
            self._note(_I_ABORT, -1, "abort request", float(int(st)), 0.0)
            self._record(_ABORT, tick)
            return self._move("abort", SafetyState.FAULT, tick)
        return True, f"abort: no change, {st.name} is already without power"

    def _req_estop(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st is SafetyState.ESTOP:
            return True, "estop: no change, already in ESTOP"
        if not self._latched & _ESTOP:
            self._note(_I_ESTOP, -1, "e-stop request", 1.0, 0.0)
            self._record(_ESTOP, tick)
        return self._move("estop", SafetyState.ESTOP, tick)

    def _req_return_to_range(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        kind = "return_to_range"
        if self._cond & _ESTOP:
            return False, f"{kind} refused in {st.name}: the e-stop input is pressed; release it"
        if st not in (SafetyState.OFF, SafetyState.FAULT, SafetyState.ESTOP):
            return False, (
                f"{kind} refused in {st.name}: allowed without power only (OFF, FAULT or "
                "ESTOP with the input released); power_off first"
            )
        if not self._checked:
            return False, f"{kind} refused in {st.name}: no sensor sample has been checked yet"
        stale = self._heartbeat_refusal(kind)  # the server must be there to watch the move
        if stale is not None:
            return stale
        other = self._cond & _BLOCKS_POWER & ~_ROM
        if other:
            return False, (
                f"{kind} refused in {st.name}: clear this first: {self._blocking_text(other)}"
            )
        outside = self._joints_outside()
        if not outside:
            then = "power_on" if st is SafetyState.OFF else "reset, then power_on"
            return False, (
                f"{kind} refused in {st.name}: every joint is inside the patient range; {then}"
            )
        self._latched = 0
        self._faults.clear()
        if self._black_box is not None:
            self._black_box.unfreeze()
        for j in range(N_JOINTS):
            self._ret_excess[j] = -1.0
        for j, q, limit in outside:
            self._ret_excess[j] = abs(q - limit)
        self._ret_deadline_tick = tick + round(RETURN_TIMEOUT_S * RATE_HZ)
        self._move(kind, SafetyState.IDLE, tick)
        self._returning = True
        joints = ", ".join(
            f"{JOINT_NAMES[j]} ({JOINT_LABELS[j]}) from {math.degrees(q):.1f} deg "
            f"(limit {math.degrees(lim):.1f} deg)"
            for j, q, lim in outside
        )
        return True, f"{kind}: {st.name} -> IDLE, returning {joints}"

    def _req_reset(self, tick: int, _p: bool) -> tuple[bool, str]:
        st = self._state
        if st not in (SafetyState.FAULT, SafetyState.ESTOP):
            return False, f"reset refused in {st.name}: nothing is latched"
        if self._cond & _ESTOP:
            return (
                False,
                f"reset refused in {st.name}: the e-stop input is still pressed; release it",
            )
        still = self._cond & self._latched
        if still:
            return False, (
                f"reset refused in {st.name}: the condition is still present: "
                f"{self._blocking_text(still)}"
                + _RETURN_HINT
                * (still == _ROM and not self._cond & ~_ROM & _BLOCKS_POWER)
            )
        self._latched = 0
        self._faults.clear()
        if self._black_box is not None:
            self._black_box.unfreeze()
        return self._move("reset", SafetyState.OFF, tick)


_HANDLERS: dict[str, Any] = {
    Request.POWER_ON: SafetyLayer._req_power_on,
    Request.POWER_OFF: SafetyLayer._req_power_off,
    Request.ARM: SafetyLayer._req_arm,
    Request.START: SafetyLayer._req_start,
    Request.STOP: SafetyLayer._req_stop,
    Request.FINISH: SafetyLayer._req_finish,
    Request.ABORT: SafetyLayer._req_abort,
    Request.RESET: SafetyLayer._req_reset,
    Request.ESTOP: SafetyLayer._req_estop,
    Request.RETURN_TO_RANGE: SafetyLayer._req_return_to_range,
}
assert set(_HANDLERS) == set(Request), "every request has its handler"
