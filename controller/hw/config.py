"""Channel map and calibration of one NI-DAQ station, read from a TOML file.

The file (see ``examples/daq-station.toml`` and ``docs/hardware.md``) names every physical
channel the :class:`controller.hw.daq.DaqBackend` uses and holds the calibration that turns raw
readings into SI units:

* encoders (counter channels, angular position in ticks) -> rad, with a sign, the driver's
  pulses per revolution, the decoding (X1/X2/X4) and a pulley ratio;
* potentiometers (volts) -> rad: ``angle = gain * (v - offset)``, calibrated against the motor
  encoder;
* pressure sensors (volts) -> Pa: ``pressure = scale * v + offset``;
* per-joint spring stiffness (N m/rad): ``torque = stiffness * deflection``.

:func:`load_daq_config` reads the file with :mod:`tomllib` into frozen dataclasses. Every bad
or missing value raises ``ValueError`` with one line that names the key, the value and what is
allowed; unknown keys are refused (a misspelt calibration key must never be silently ignored).
The least-squares helpers :func:`fit_potentiometer`, :func:`fit_pressure_sensor` and
:func:`fit_spring_stiffness` turn calibration recordings into the numbers the file holds.

Arrays over joints are in the order q1..q4 of :mod:`controller.device`.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from controller.checks import check_range
from controller.device import ENCODER_PULSES_PER_REV, JOINT_NAMES, N_JOINTS

__all__ = [
    "AnalogInputGroupConfig",
    "DaqConfig",
    "DigitalConfig",
    "EncoderConfig",
    "PotentiometerFit",
    "PressureFit",
    "SpringFit",
    "SupplyPressureConfig",
    "TimingConfig",
    "ValveConfig",
    "fit_potentiometer",
    "fit_pressure_sensor",
    "fit_spring_stiffness",
    "load_daq_config",
    "parse_daq_config",
]

#: Decodings a quadrature encoder channel may use, and the ticks each one counts per pulse.
DECODING_TICKS_PER_PULSE = {"X1": 1, "X2": 2, "X4": 4}
TERMINAL_CONFIGS = ("DEFAULT", "RSE", "NRSE", "DIFF")
ACTIVE_LEVELS = ("high", "low")
COUNTER_TIMINGS = ("sample_clock", "on_demand")

# Limits of the analog front end of the PCI-6229 (and of every M Series card): +/-10 V.
_AI_LIMIT_V = 10.0
_AO_LIMIT_V = 10.0
# Plausibility windows. They are wide, but they catch unit mistakes: 175 N m/rad is 3.05
# N m/deg, a pot in rad/deg would be off by 57x, and a pressure scale in bar/V by 1e5.
_STIFFNESS_RANGE_NM_PER_RAD = (50.0, 500.0)
_POT_GAIN_RANGE_RAD_PER_V = (0.01, 10.0)
_PRESSURE_SCALE_RANGE_PA_PER_V = (1.0e4, 1.0e8)
_PRESSURE_OFFSET_LIMIT_PA = 1.0e8
_PULLEY_RATIO_RANGE = (0.1, 100.0)
_TIMEOUT_RANGE_S = (0.001, 10.0)

# Physical channel names: "<device>/<channel>". Device names are whatever NI MAX calls the
# card ("Dev1", "PXI1Slot2"); the channel part is checked per kind. NI-DAQmx names are
# case-insensitive, and so are these checks.
_DEVICE = r"[A-Za-z0-9_.\-]+"
_CHANNEL_PATTERNS = {
    "ai": (
        re.compile(rf"^{_DEVICE}/ai\d+$", re.IGNORECASE),
        "an analog input",
        "'<device>/ai<N>', e.g. 'Dev1/ai0'",
    ),
    "ao": (
        re.compile(rf"^{_DEVICE}/ao\d+$", re.IGNORECASE),
        "an analog output",
        "'<device>/ao<N>', e.g. 'Dev1/ao0'",
    ),
    "ctr": (
        re.compile(rf"^{_DEVICE}/ctr\d+$", re.IGNORECASE),
        "a counter",
        "'<device>/ctr<N>', e.g. 'Dev3/ctr0'",
    ),
    "line": (
        re.compile(rf"^{_DEVICE}/port\d+/line\d+$", re.IGNORECASE),
        "a digital line",
        "'<device>/port<N>/line<M>', e.g. 'Dev2/port0/line0'",
    ),
}


def _device_of(channel: str) -> str:
    return channel.split("/", 1)[0]


# --------------------------------------------------------------------------------------------
# The configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimingConfig:
    """How the tasks are clocked.

    Attributes
    ----------
    master_device : str
        The card whose analog-input sample clock (1 kHz) paces everything.
    sample_clock_source : str
        Terminal the other hardware-timed tasks (AO, counters, AI of other cards) take their
        sample clock from, e.g. ``"/Dev1/ai/SampleClock"`` (routed over RTSI between cards).
    timeout_s : float
        Timeout of every read, write and wait, s. A stopped clock is noticed after this long.
    counter_timing : str
        ``"sample_clock"`` (hardware-timed single point, latched on the sample clock) or
        ``"on_demand"`` (read when the tick asks; a fallback for counter cards that refuse
        hardware-timed single point).
    """

    master_device: str
    sample_clock_source: str
    timeout_s: float = 0.01
    counter_timing: str = "sample_clock"


@dataclass(frozen=True)
class ValveConfig:
    """The four servo-valve analog outputs.

    ``sign`` maps the controller's valve command (positive drives positive joint torque) to
    the wiring; written volts are limited to ``[min_v, max_v]``.
    """

    channels: tuple[str, ...]
    sign: tuple[int, ...]
    min_v: float = -10.0
    max_v: float = 10.0

    @property
    def sign_array(self) -> np.ndarray:
        """Sign per joint as float array of shape (4,)."""
        return np.array(self.sign, dtype=float)


@dataclass(frozen=True)
class EncoderConfig:
    """Four angular-encoder counter channels (spring deflection or motor angle).

    ``pulses_per_rev`` is meant as NI-DAQmx means it: pulses on signal A per revolution of the
    encoder shaft. With X4 decoding the counter counts ``4 * pulses_per_rev`` ticks per turn.
    ``pulley_ratio`` is encoder revolutions per revolution of the measured shaft.
    """

    channels: tuple[str, ...]
    sign: tuple[int, ...]
    pulses_per_rev: int = ENCODER_PULSES_PER_REV
    decoding: str = "X4"
    pulley_ratio: tuple[float, ...] = (1.0,) * N_JOINTS
    init_from_potentiometer: bool = False

    @property
    def ticks_per_rev(self) -> int:
        """Counter ticks per revolution of the encoder shaft."""
        return DECODING_TICKS_PER_PULSE[self.decoding] * self.pulses_per_rev

    @property
    def rad_per_tick(self) -> np.ndarray:
        """Signed radians of the measured shaft per counter tick, shape (4,)."""
        sign = np.array(self.sign, dtype=float)
        ratio = np.array(self.pulley_ratio, dtype=float)
        result: np.ndarray = sign * (2.0 * math.pi) / (self.ticks_per_rev * ratio)
        return result

    def ticks_to_rad(self, ticks: np.ndarray | Sequence[float]) -> np.ndarray:
        """Convert counter readings (ticks, shape (4,)) to angles (rad, shape (4,))."""
        result: np.ndarray = np.asarray(ticks, dtype=float) * self.rad_per_tick
        return result


@dataclass(frozen=True)
class AnalogInputGroupConfig:
    """Analog-input channels of one kind, with their input range and terminal configuration.

    For potentiometers ``gain`` is in rad/V and ``offset`` in V (``angle = gain * (v -
    offset)``); for pressure sensors ``gain`` is the scale in Pa/V and ``offset`` is in Pa
    (``pressure = gain * v + offset``). Use :meth:`volts_to_rad` or :meth:`volts_to_pa`.
    """

    kind: str
    channels: tuple[str, ...]
    gain: tuple[float, ...]
    offset: tuple[float, ...]
    min_v: float
    max_v: float
    terminal: str = "DEFAULT"

    def volts_to_rad(self, volts: np.ndarray | Sequence[float]) -> np.ndarray:
        """Potentiometer volts -> angle in rad: ``gain * (v - offset)``."""
        if self.kind != "potentiometer":
            raise ValueError(f"volts_to_rad is for potentiometers; this group is {self.kind!r}")
        v = np.asarray(volts, dtype=float)
        result: np.ndarray = np.array(self.gain) * (v - np.array(self.offset))
        return result

    def volts_to_pa(self, volts: np.ndarray | Sequence[float]) -> np.ndarray:
        """Pressure-sensor volts -> pressure in Pa: ``scale * v + offset``."""
        if self.kind != "pressure":
            raise ValueError(f"volts_to_pa is for pressure sensors; this group is {self.kind!r}")
        v = np.asarray(volts, dtype=float)
        result: np.ndarray = np.array(self.gain) * v + np.array(self.offset)
        return result


@dataclass(frozen=True)
class SupplyPressureConfig:
    """The supply-pressure sensor at the pump side: ``pressure = scale * v + offset``."""

    channel: str
    scale_pa_per_v: float
    offset_pa: float
    min_v: float
    max_v: float
    terminal: str = "DEFAULT"

    def volts_to_pa(self, volts: float) -> float:
        """Supply-sensor volts -> pressure in Pa."""
        return self.scale_pa_per_v * float(volts) + self.offset_pa


@dataclass(frozen=True)
class DigitalConfig:
    """Digital lines: three outputs (active high) and the hardware e-stop input.

    ``estop_active_level`` is the level of the e-stop line that means "pressed" (``"low"``
    for the usual normally-closed loop that a press or a broken wire opens).
    """

    power_enable: str
    beacon: str
    watchdog: str
    estop: str
    estop_active_level: str

    @property
    def estop_pressed_level(self) -> bool:
        """The line level (True = high) that means the e-stop is pressed."""
        return self.estop_active_level == "high"


@dataclass(frozen=True)
class DaqConfig:
    """Everything the DAQ backend needs to know about one station."""

    timing: TimingConfig
    valves: ValveConfig
    spring_encoders: EncoderConfig
    motor_encoders: EncoderConfig
    spring_stiffness_nm_per_rad: tuple[float, ...]
    potentiometers: AnalogInputGroupConfig
    pressure_a: AnalogInputGroupConfig
    pressure_b: AnalogInputGroupConfig
    supply_pressure: SupplyPressureConfig
    digital: DigitalConfig
    #: The torque-loop design file identified on this station's motors (``[torque_loop]
    #: design``); None: the controller falls back on the simulated motors' design and says so.
    torque_loop_design: Path | None = None
    source: str = "<config>"

    @property
    def stiffness_array(self) -> np.ndarray:
        """Spring stiffness per joint, N m/rad, shape (4,)."""
        return np.array(self.spring_stiffness_nm_per_rad, dtype=float)

    def spring_torque_nm(self, deflection_rad: np.ndarray | Sequence[float]) -> np.ndarray:
        """Joint torque from spring deflection: ``stiffness * deflection`` (N m, shape (4,))."""
        result: np.ndarray = self.stiffness_array * np.asarray(deflection_rad, dtype=float)
        return result


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


class _Table:
    """One TOML table being parsed: tracks the keys used so that unknown ones can be refused."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, Mapping):
            raise ValueError(f"[{path}] must be a table, got {data!r}")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}"

    def get(self, name: str, default: Any = None, *, required: bool, hint: str = "") -> Any:
        self.used.add(name)
        if name in self.data:
            return self.data[name]
        if required:
            extra = f" ({hint})" if hint else ""
            raise ValueError(f"missing key {self.key(name)}{extra}")
        return default

    def refuse_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            allowed = ", ".join(sorted(self.used))
            raise ValueError(
                f"unknown key {self.key(unknown[0])}; allowed keys in [{self.path}]: {allowed}"
            )


def _number(name: str, value: Any, lo: float, hi: float, unit: str = "") -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(
            f"{name} {value!r} is not a number; allowed {lo:g} <= {name} <= {hi:g} {unit}".rstrip()
        )
    return check_range(name, value, lo, hi, unit)


def _magnitude(name: str, value: Any, lo: float, hi: float, unit: str) -> float:
    """A number whose absolute value lies in [lo, hi] (either sign)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(
            f"{name} {value!r} is not a finite number; allowed {lo:g} <= |{name}| <= {hi:g} {unit}"
        )
    if not lo <= abs(value) <= hi:
        raise ValueError(
            f"{name} {value:g} {unit} is out of range; allowed {lo:g} <= |{name}| <= {hi:g} {unit}"
        )
    return float(value)


def _integer(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} {value!r} is not an integer; allowed {lo} <= {name} <= {hi}")
    if not lo <= value <= hi:
        raise ValueError(f"{name} {value} is out of range; allowed {lo} <= {name} <= {hi}")
    return value


def _boolean(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} {value!r} is not a boolean; allowed true or false")
    return value


def _choice(name: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in allowed:
        shown = ", ".join(repr(a) for a in allowed)
        raise ValueError(f"{name} {value!r} is not allowed; allowed {shown}")
    return value


def _channel(name: str, value: Any, kind: str) -> str:
    pattern, what, example = _CHANNEL_PATTERNS[kind]
    if not isinstance(value, str) or not pattern.match(value):
        raise ValueError(f"{name} {value!r} is not {what} channel; allowed {example}")
    return value


def _per_joint(name: str, value: Any) -> list[Any]:
    if not isinstance(value, list) or len(value) != N_JOINTS:
        raise ValueError(
            f"{name} {value!r} must be a list of {N_JOINTS} values, one per joint q1..q4"
        )
    return value


def _joint_key(name: str, i: int) -> str:
    return f"{name}[{JOINT_NAMES[i]}]"


def _channels(tbl: _Table, kind: str, hint: str) -> tuple[str, ...]:
    name = tbl.key("channels")
    values = _per_joint(name, tbl.get("channels", required=True, hint=hint))
    return tuple(_channel(_joint_key(name, i), v, kind) for i, v in enumerate(values))


def _signs(tbl: _Table) -> tuple[int, ...]:
    name = tbl.key("sign")
    values = _per_joint(name, tbl.get("sign", required=True, hint="+1 or -1 per joint"))
    signs = []
    for i, v in enumerate(values):
        if isinstance(v, bool) or v not in (1, -1):
            raise ValueError(f"{_joint_key(name, i)} {v!r} is not allowed; allowed 1 or -1")
        signs.append(int(v))
    return tuple(signs)


def _input_range(tbl: _Table, default: tuple[float, float], limit: float) -> tuple[float, float]:
    lo = _number(tbl.key("min_v"), tbl.get("min_v", default[0], required=False), -limit, limit, "V")
    hi = _number(tbl.key("max_v"), tbl.get("max_v", default[1], required=False), -limit, limit, "V")
    if not lo < hi:
        raise ValueError(f"{tbl.key('min_v')} {lo:g} V must be below {tbl.key('max_v')} {hi:g} V")
    return lo, hi


def _parse_timing(tbl: _Table, default_master: str, ai_devices: set[str]) -> TimingConfig:
    master = tbl.get("master_device", default_master, required=False)
    if not isinstance(master, str) or master not in ai_devices:
        shown = ", ".join(repr(d) for d in sorted(ai_devices))
        raise ValueError(
            f"{tbl.key('master_device')} {master!r} has no analog input in this file; "
            f"allowed {shown}"
        )
    source = tbl.get("sample_clock_source", f"/{master}/ai/SampleClock", required=False)
    if not isinstance(source, str) or not re.match(r"^/[^/\s]+/\S+$", source):
        raise ValueError(
            f"{tbl.key('sample_clock_source')} {source!r} is not a terminal name; allowed a "
            "name starting with '/', e.g. '/Dev1/ai/SampleClock'"
        )
    timeout = _number(
        tbl.key("timeout_s"), tbl.get("timeout_s", 0.01, required=False), *_TIMEOUT_RANGE_S, "s"
    )
    counter_timing = _choice(
        tbl.key("counter_timing"),
        tbl.get("counter_timing", "sample_clock", required=False),
        COUNTER_TIMINGS,
    )
    tbl.refuse_unknown()
    return TimingConfig(master, source, timeout, counter_timing)


def _parse_valves(tbl: _Table) -> ValveConfig:
    channels = _channels(tbl, "ao", "4 analog outputs, e.g. ['Dev1/ao0', ...]")
    sign = _signs(tbl)
    lo, hi = _input_range(tbl, (-10.0, 10.0), _AO_LIMIT_V)
    if not lo <= 0.0 <= hi:
        # The safe state writes 0 V (valve neutral); it must be a value the channel can take.
        raise ValueError(
            f"{tbl.key('min_v')} {lo:g} V .. {tbl.key('max_v')} {hi:g} V must include 0 V, "
            "the neutral valve command of the safe state"
        )
    tbl.refuse_unknown()
    return ValveConfig(channels, sign, lo, hi)


def _parse_encoders(tbl: _Table, *, motor: bool) -> EncoderConfig:
    channels = _channels(tbl, "ctr", "4 counters, e.g. ['Dev3/ctr0', ...]")
    sign = _signs(tbl)
    ppr = _integer(
        tbl.key("pulses_per_rev"),
        tbl.get("pulses_per_rev", ENCODER_PULSES_PER_REV, required=False),
        1,
        10_000_000,
    )
    decoding = _choice(
        tbl.key("decoding"),
        tbl.get("decoding", "X4", required=False),
        tuple(DECODING_TICKS_PER_PULSE),
    )
    ratio_name = tbl.key("pulley_ratio")
    ratio_values = _per_joint(ratio_name, tbl.get("pulley_ratio", [1.0] * N_JOINTS, required=False))
    ratio = tuple(
        _number(_joint_key(ratio_name, i), v, *_PULLEY_RATIO_RANGE)
        for i, v in enumerate(ratio_values)
    )
    init = False
    if motor:
        init = _boolean(
            tbl.key("init_from_potentiometer"),
            tbl.get("init_from_potentiometer", True, required=False),
        )
    tbl.refuse_unknown()
    return EncoderConfig(channels, sign, ppr, decoding, ratio, init)


def _parse_springs(tbl: _Table) -> tuple[float, ...]:
    name = tbl.key("stiffness_nm_per_rad")
    values = _per_joint(
        name, tbl.get("stiffness_nm_per_rad", required=True, hint="4 values in N m/rad")
    )
    stiffness = tuple(
        _number(_joint_key(name, i), v, *_STIFFNESS_RANGE_NM_PER_RAD, "N m/rad")
        for i, v in enumerate(values)
    )
    tbl.refuse_unknown()
    return stiffness


def _parse_terminal(tbl: _Table) -> str:
    return _choice(
        tbl.key("terminal"), tbl.get("terminal", "DEFAULT", required=False), TERMINAL_CONFIGS
    )


def _parse_potentiometers(tbl: _Table) -> AnalogInputGroupConfig:
    channels = _channels(tbl, "ai", "4 analog inputs, e.g. ['Dev1/ai0', ...]")
    gain_name, offset_name = tbl.key("gain_rad_per_v"), tbl.key("offset_v")
    gains = _per_joint(gain_name, tbl.get("gain_rad_per_v", required=True, hint="rad/V per joint"))
    offsets = _per_joint(offset_name, tbl.get("offset_v", required=True, hint="V per joint"))
    gain = tuple(
        _magnitude(_joint_key(gain_name, i), v, *_POT_GAIN_RANGE_RAD_PER_V, "rad/V")
        for i, v in enumerate(gains)
    )
    offset = tuple(
        _number(_joint_key(offset_name, i), v, -_AI_LIMIT_V, _AI_LIMIT_V, "V")
        for i, v in enumerate(offsets)
    )
    lo, hi = _input_range(tbl, (-10.0, 10.0), _AI_LIMIT_V)
    terminal = _parse_terminal(tbl)
    tbl.refuse_unknown()
    return AnalogInputGroupConfig("potentiometer", channels, gain, offset, lo, hi, terminal)


def _parse_pressure_group(tbl: _Table) -> AnalogInputGroupConfig:
    channels = _channels(tbl, "ai", "4 analog inputs, e.g. ['Dev2/ai0', ...]")
    scale_name, offset_name = tbl.key("scale_pa_per_v"), tbl.key("offset_pa")
    scales = _per_joint(scale_name, tbl.get("scale_pa_per_v", required=True, hint="Pa/V per joint"))
    offsets = _per_joint(offset_name, tbl.get("offset_pa", required=True, hint="Pa per joint"))
    scale = tuple(
        _magnitude(_joint_key(scale_name, i), v, *_PRESSURE_SCALE_RANGE_PA_PER_V, "Pa/V")
        for i, v in enumerate(scales)
    )
    offset = tuple(
        _number(
            _joint_key(offset_name, i),
            v,
            -_PRESSURE_OFFSET_LIMIT_PA,
            _PRESSURE_OFFSET_LIMIT_PA,
            "Pa",
        )
        for i, v in enumerate(offsets)
    )
    lo, hi = _input_range(tbl, (-10.0, 10.0), _AI_LIMIT_V)
    terminal = _parse_terminal(tbl)
    tbl.refuse_unknown()
    return AnalogInputGroupConfig("pressure", channels, scale, offset, lo, hi, terminal)


def _parse_supply(tbl: _Table) -> SupplyPressureConfig:
    channel = _channel(
        tbl.key("channel"),
        tbl.get("channel", required=True, hint="one analog input, e.g. 'Dev2/ai16'"),
        "ai",
    )
    scale = _magnitude(
        tbl.key("scale_pa_per_v"),
        tbl.get("scale_pa_per_v", required=True, hint="Pa/V"),
        *_PRESSURE_SCALE_RANGE_PA_PER_V,
        "Pa/V",
    )
    offset = _number(
        tbl.key("offset_pa"),
        tbl.get("offset_pa", required=True, hint="Pa"),
        -_PRESSURE_OFFSET_LIMIT_PA,
        _PRESSURE_OFFSET_LIMIT_PA,
        "Pa",
    )
    lo, hi = _input_range(tbl, (-10.0, 10.0), _AI_LIMIT_V)
    terminal = _parse_terminal(tbl)
    tbl.refuse_unknown()
    return SupplyPressureConfig(channel, scale, offset, lo, hi, terminal)


def _parse_digital(tbl: _Table) -> DigitalConfig:
    lines = {
        name: _channel(
            tbl.key(name),
            tbl.get(name, required=True, hint="a digital line, e.g. 'Dev2/port0/line0'"),
            "line",
        )
        for name in ("power_enable", "beacon", "watchdog", "estop")
    }
    level = _choice(
        tbl.key("estop_active_level"),
        tbl.get("estop_active_level", required=True, hint="'high' or 'low': the pressed level"),
        ACTIVE_LEVELS,
    )
    tbl.refuse_unknown()
    return DigitalConfig(
        lines["power_enable"], lines["beacon"], lines["watchdog"], lines["estop"], level
    )


_SECTIONS = (
    "timing",
    "valves",
    "spring_encoders",
    "motor_encoders",
    "springs",
    "potentiometers",
    "pressure_a",
    "pressure_b",
    "supply_pressure",
    "digital",
    "torque_loop",
)
_OPTIONAL_SECTIONS = ("timing", "torque_loop")


def _parse_torque_loop(tbl: _Table, source: str) -> Path | None:
    """``[torque_loop] design = "FILE.json"``: the design identified on this station's motors."""
    raw = tbl.get("design", required=False)
    tbl.refuse_unknown()
    if raw is None:
        return None
    if not isinstance(raw, str) or not raw.strip():
        raise ValueError(
            f"torque_loop.design {raw!r} is not allowed; allowed: the path of a torque-loop "
            "design file (JSON), relative to this file"
        )
    path = Path(raw)
    if not path.is_absolute() and source != "<config>":
        path = Path(source).parent / path
    return path


def _check_unique_channels(named: list[tuple[str, str]]) -> None:
    # NI-DAQmx channel names are case-insensitive.
    seen: dict[str, str] = {}
    for key, channel in named:
        folded = channel.lower()
        if folded in seen:
            raise ValueError(
                f"{key} {channel!r} is already used by {seen[folded]}; each physical channel "
                "may be used once"
            )
        seen[folded] = key


def parse_daq_config(data: Mapping[str, Any], *, source: str = "<config>") -> DaqConfig:
    """Check a parsed TOML document and build the :class:`DaqConfig`.

    Parameters
    ----------
    data : mapping
        The document as :func:`tomllib.loads` returns it.
    source : str
        Where it came from (kept in the config for messages).

    Raises
    ------
    ValueError
        One line naming the key, the value and what is allowed.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"the DAQ config must be a TOML document, got {data!r}")
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(
            f"unknown section [{unknown[0]}]; allowed sections: {', '.join(_SECTIONS)}"
        )
    missing = [s for s in _SECTIONS if s not in _OPTIONAL_SECTIONS and s not in data]
    if missing:
        raise ValueError(f"missing section [{missing[0]}]")

    valves = _parse_valves(_Table(data["valves"], "valves"))
    spring_enc = _parse_encoders(_Table(data["spring_encoders"], "spring_encoders"), motor=False)
    motor_enc = _parse_encoders(_Table(data["motor_encoders"], "motor_encoders"), motor=True)
    stiffness = _parse_springs(_Table(data["springs"], "springs"))
    pots = _parse_potentiometers(_Table(data["potentiometers"], "potentiometers"))
    pa = _parse_pressure_group(_Table(data["pressure_a"], "pressure_a"))
    pb = _parse_pressure_group(_Table(data["pressure_b"], "pressure_b"))
    supply = _parse_supply(_Table(data["supply_pressure"], "supply_pressure"))
    digital = _parse_digital(_Table(data["digital"], "digital"))

    named: list[tuple[str, str]] = []
    for section, channels in (
        ("valves", valves.channels),
        ("spring_encoders", spring_enc.channels),
        ("motor_encoders", motor_enc.channels),
        ("potentiometers", pots.channels),
        ("pressure_a", pa.channels),
        ("pressure_b", pb.channels),
    ):
        named += [(_joint_key(f"{section}.channels", i), c) for i, c in enumerate(channels)]
    named.append(("supply_pressure.channel", supply.channel))
    named += [
        (f"digital.{name}", getattr(digital, name))
        for name in ("power_enable", "beacon", "watchdog", "estop")
    ]
    _check_unique_channels(named)

    ai_devices = {
        _device_of(c) for c in (*pots.channels, *pa.channels, *pb.channels, supply.channel)
    }
    timing = _parse_timing(
        _Table(data.get("timing", {}), "timing"), _device_of(pots.channels[0]), ai_devices
    )
    design = _parse_torque_loop(_Table(data.get("torque_loop", {}), "torque_loop"), source)
    return DaqConfig(
        timing=timing,
        valves=valves,
        spring_encoders=spring_enc,
        motor_encoders=motor_enc,
        spring_stiffness_nm_per_rad=stiffness,
        potentiometers=pots,
        pressure_a=pa,
        pressure_b=pb,
        supply_pressure=supply,
        digital=digital,
        torque_loop_design=design,
        source=source,
    )


def load_daq_config(path: str | Path) -> DaqConfig:
    """Read and check a station's TOML channel map and calibration.

    Parameters
    ----------
    path : str or Path
        The TOML file (see ``examples/daq-station.toml``).

    Raises
    ------
    ValueError
        One line, starting with the file name, when the file is missing, is not valid TOML,
        or holds a bad, missing or unknown value.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"DAQ config file {str(p)!r} does not exist") from None
    except OSError as exc:
        raise ValueError(f"DAQ config file {str(p)!r} cannot be read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{p}: not valid TOML: {exc}") from None
    try:
        return parse_daq_config(data, source=str(p))
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None


# --------------------------------------------------------------------------------------------
# Calibration fits
# --------------------------------------------------------------------------------------------


class PotentiometerFit(NamedTuple):
    """Result of :func:`fit_potentiometer`."""

    gain_rad_per_v: float
    offset_v: float
    rms_error_rad: float


class PressureFit(NamedTuple):
    """Result of :func:`fit_pressure_sensor`."""

    scale_pa_per_v: float
    offset_pa: float
    rms_error_pa: float


class SpringFit(NamedTuple):
    """Result of :func:`fit_spring_stiffness`."""

    stiffness_nm_per_rad: float
    torque_offset_nm: float
    rms_error_nm: float


def _line_fit(x_name: str, x: Any, y_name: str, y: Any) -> tuple[float, float, float]:
    """Least-squares ``y = a x + b``; returns (a, b, rms residual)."""
    xs = np.asarray(x, dtype=float).ravel()
    ys = np.asarray(y, dtype=float).ravel()
    if xs.size != ys.size:
        raise ValueError(f"{x_name} has {xs.size} samples and {y_name} {ys.size}; they must match")
    if xs.size < 2:
        raise ValueError(f"{x_name} has {xs.size} samples; allowed at least 2")
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise ValueError(f"{x_name} and {y_name} must be finite")
    if np.ptp(xs) == 0.0:
        raise ValueError(f"{x_name} does not vary; sweep it over its range to fit a line")
    a, b = np.polyfit(xs, ys, 1)
    rms = float(np.sqrt(np.mean((ys - (a * xs + b)) ** 2)))
    return float(a), float(b), rms


def fit_potentiometer(volts: Any, encoder_angle_rad: Any) -> PotentiometerFit:
    """Fit ``angle = gain * (v - offset)`` of a potentiometer against the motor encoder.

    Parameters
    ----------
    volts : array_like
        Potentiometer readings, V, recorded during a slow sweep of the motor.
    encoder_angle_rad : array_like
        Motor-encoder angles at the same instants, rad (encoder zeroed at the zero pose).

    Returns
    -------
    PotentiometerFit
        gain (rad/V), offset (V) and the rms residual (rad).
    """
    a, b, rms = _line_fit("volts", volts, "encoder_angle_rad", encoder_angle_rad)
    return PotentiometerFit(a, -b / a, rms)


def fit_pressure_sensor(volts: Any, pressure_pa: Any) -> PressureFit:
    """Fit ``pressure = scale * v + offset`` against reference pressures.

    Parameters
    ----------
    volts : array_like
        Sensor readings, V.
    pressure_pa : array_like
        Reference pressures (calibrated gauge) at the same instants, Pa.
    """
    a, b, rms = _line_fit("volts", volts, "pressure_pa", pressure_pa)
    return PressureFit(a, b, rms)


def fit_spring_stiffness(deflection_rad: Any, torque_nm: Any) -> SpringFit:
    """Fit ``torque = stiffness * deflection + offset`` from a bench recording (Fig. 11).

    Parameters
    ----------
    deflection_rad : array_like
        Spring deflection from the spring encoder, rad, with the motor fixed on the bench.
    torque_nm : array_like
        Torque from the bench's force sensor (lever arm applied), N m.

    Returns
    -------
    SpringFit
        stiffness (N m/rad), the torque offset of the reference sensor (N m, should be near
        0 after taring) and the rms residual (N m).
    """
    a, b, rms = _line_fit("deflection_rad", deflection_rad, "torque_nm", torque_nm)
    return SpringFit(a, b, rms)
