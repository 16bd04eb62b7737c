"""The NI-DAQ hardware backend: the LIMPACT's sensors and actuators through ``nidaqmx``.

:class:`DaqBackend` implements :class:`controller.backend.Backend` on National Instruments
cards (the paper's system used two PCI-6229 and one PCI-6602) through NI's official Python
package ``nidaqmx`` (pinned 1.7.0, the optional extra ``daq``). The channel map and the
calibration come from a TOML file (:mod:`controller.hw.config`, ``docs/hardware.md``).

Tasks and timing
    * analog inputs (potentiometers, pressures A/B, supply pressure), one task per card; the
      task on ``timing.master_device`` runs the 1 kHz sample clock (hardware-timed single
      point, ``AcquisitionType.HW_TIMED_SINGLE_POINT``);
    * analog outputs (servo valves), one task per card, and the angular-encoder counters, one
      task per counter (NI-DAQmx allows a single counter-input channel per task on these
      cards), all hardware-timed single point on ``timing.sample_clock_source``;
    * digital lines (power enable, beacon, watchdog out; e-stop in), on demand: written and
      read when the tick asks.

The loop, as in NI's "hardware-timed simultaneously updated I/O" pattern::

    late = backend.wait_for_next_sample_clock()   # paced by the card's clock
    backend.read(frame)
    ...tick...
    backend.write(command)                        # latched on the next sample clock

``nidaqmx`` 1.7.0 has no Python wrapper of ``DAQmxWaitForNextSampleClock``, so
:meth:`DaqBackend.wait_for_next_sample_clock` calls that C function of the NI-DAQmx library
that ``nidaqmx`` has already loaded (through ``nidaqmx._lib``, a private module: re-check it
when the pin moves). Without the wait, :meth:`read` still blocks until the next sample.

``nidaqmx`` is optional: importing this module never imports it. When it (or the NI-DAQmx
driver) is missing, :meth:`DaqBackend.from_config` raises :class:`DaqUnavailable` with a
one-line message that says what to install. The ``nidaqmx_module`` argument lets tests run
the adapter against a recorded-I/O stand-in.

Status: this backend has not yet run on real hardware; it has been tested only against the
recorded-I/O stand-in in ``tests/controller/hw/test_daq.py``.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from controller.backend import ActuatorCommand, SensorFrame
from controller.checks import check_range
from controller.device import DT_S, JOINT_NAMES, N_JOINTS, RATE_HZ
from controller.hw.config import DaqConfig, _device_of, load_daq_config

__all__ = [
    "NIDAQMX_VERSION",
    "DaqBackend",
    "DaqIOError",
    "DaqUnavailable",
    "RawSample",
]

#: The ``nidaqmx`` version this adapter was written and tested against.
NIDAQMX_VERSION = "1.7.0"

logger = logging.getLogger(__name__)

# NI-DAQmx status codes (nidaqmx.error_codes): the wait for the next sample clock started late
# (one missed clock, three or more, or the same converted to a warning) ...
_LATE_CODES = frozenset({-209802, -209803, 209802})
# ... and a second write between two sample clocks (error / warning). The earlier value is
# output at the next clock; the safe state then writes 0 V again after that clock.
_MULTIPLE_WRITES_CODES = frozenset({-200748, 200033})

_INSTALL_PACKAGE = "pip install 'limpact[daq]' (installs nidaqmx==1.7.0)"
_INSTALL_DRIVER = (
    "install the NI-DAQmx driver from ni.com/downloads (or run: python -m nidaqmx installdriver)"
)


class DaqUnavailable(RuntimeError):  # noqa: N818 - the name the CLI and docs use
    """The DAQ backend cannot start.

    ``str(exc)`` is one line that says which of these it is and what to do: the ``nidaqmx``
    package is not installed, the NI-DAQmx driver is missing or too old, the platform is not
    supported, or the driver refused the channel map (wrong device or channel name).
    """


class DaqIOError(RuntimeError):
    """NI-DAQmx failed while the backend was running (read, write, wait, safe state, close).

    ``error_code`` is the NI-DAQmx status code when there is one.
    """

    def __init__(self, message: str, error_code: int | None = None) -> None:
        super().__init__(message)
        self.error_code = error_code


@dataclass(frozen=True)
class RawSample:
    """The last raw readings, before calibration (for calibration scripts and diagnostics)."""

    potentiometer_v: np.ndarray
    pressure_a_v: np.ndarray
    pressure_b_v: np.ndarray
    supply_pressure_v: float
    spring_encoder_ticks: np.ndarray
    motor_encoder_ticks: np.ndarray
    estop_line_high: bool


@dataclass
class _TaskSlot:
    """One NI-DAQmx task with what it carries."""

    task: Any
    label: str
    channels: list[str]
    positions: np.ndarray  # where its channels go in (or come from) the backend's arrays

    @property
    def n(self) -> int:
        return len(self.channels)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _error_code(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None)
    return int(code) if isinstance(code, int) else None


def _group_by_device(
    channels: Sequence[tuple[str, int, Any]], first_device: str | None = None
) -> list[tuple[str, list[tuple[str, int, Any]]]]:
    """Group (channel, position, extra) by card, keeping order; ``first_device`` goes first."""
    groups: dict[str, list[tuple[str, int, Any]]] = {}
    for item in channels:
        groups.setdefault(_device_of(item[0]), []).append(item)
    ordered = sorted(groups.items(), key=lambda kv: kv[0] != first_device)
    return ordered


def _import_nidaqmx() -> Any:
    try:
        return importlib.import_module("nidaqmx")
    except ImportError as exc:
        raise DaqUnavailable(
            f"the Python package nidaqmx is not installed ({type(exc).__name__}); "
            f"install it with: {_INSTALL_PACKAGE}, and the NI-DAQmx driver from ni.com"
        ) from exc


class _NeverRaisedError(Exception):
    """Stands in for an exception class a stand-in module does not define."""


class DaqBackend:
    """The LIMPACT on NI-DAQ cards, behind the :class:`controller.backend.Backend` protocol.

    Construct with :meth:`from_config`. All values in the :class:`SensorFrame` are SI (rad,
    Pa) in joint order q1..q4; the spring stiffness to turn deflection into torque is
    :attr:`spring_stiffness_nm_per_rad` (from the same file).

    Parameters
    ----------
    config : DaqConfig
        The checked channel map and calibration.
    nidaqmx_module : module, optional
        The ``nidaqmx`` package, or a stand-in with the same calls (tests). Default: import
        ``nidaqmx``.

    Raises
    ------
    DaqUnavailable
        When ``nidaqmx`` or the NI-DAQmx driver is missing, or the driver refuses a channel.
    """

    def __init__(self, config: DaqConfig, *, nidaqmx_module: Any = None) -> None:
        self._config = config
        self._nidaqmx = _import_nidaqmx() if nidaqmx_module is None else nidaqmx_module
        self._check_version()
        errors = self._nidaqmx.errors
        self._DaqError: type[BaseException] = getattr(errors, "DaqError", _NeverRaisedError)
        self._closed = False
        self._doing = "creating the first task"
        self._tasks: list[_TaskSlot] = []  # in start order

        cfg = config
        self._timeout_s = cfg.timing.timeout_s
        # Calibration as arrays, computed once.
        self._valve_sign = cfg.valves.sign_array
        self._valve_min_v = cfg.valves.min_v
        self._valve_max_v = cfg.valves.max_v
        self._spring_rad_per_tick = cfg.spring_encoders.rad_per_tick
        self._motor_rad_per_tick = cfg.motor_encoders.rad_per_tick
        self._pot_gain = np.array(cfg.potentiometers.gain)
        self._pot_offset_v = np.array(cfg.potentiometers.offset)
        self._pa_scale = np.array(cfg.pressure_a.gain)
        self._pa_offset = np.array(cfg.pressure_a.offset)
        self._pb_scale = np.array(cfg.pressure_b.gain)
        self._pb_offset = np.array(cfg.pressure_b.offset)
        self._stiffness = cfg.stiffness_array
        self._estop_pressed_level = cfg.digital.estop_pressed_level

        # Preallocated buffers of the 1 kHz path.
        # Analog inputs in a fixed order: pots q1..q4, pressure A q1..q4, B q1..q4, supply.
        self._ai_v = np.zeros(3 * N_JOINTS + 1)
        self._spring_ticks = np.zeros(N_JOINTS)
        self._motor_ticks = np.zeros(N_JOINTS)
        self._estop_high = not self._estop_pressed_level  # "released" until the first read
        self._valve_v = np.zeros(N_JOINTS)
        self._scratch = np.zeros(N_JOINTS)
        self._motor_offset_rad = np.zeros(N_JOINTS)
        self._motor_homed = not cfg.motor_encoders.init_from_potentiometer
        self._watchdog = False
        self._ao_zero_pending = False
        self.late_count = 0
        """Number of :meth:`wait_for_next_sample_clock` calls that reported lateness."""

        self._ai: list[_TaskSlot] = []
        self._ao: list[_TaskSlot] = []
        self._spring_ci: list[_TaskSlot] = []
        self._motor_ci: list[_TaskSlot] = []
        self._do: list[_TaskSlot] = []
        self._di: _TaskSlot | None = None
        self._wait_c_func: Any = None
        self._c_bool32: Any = None
        self._wait_unavailable = ""

        try:
            self._set_up()
        except BaseException as exc:
            self._abandon_tasks()
            translated = self._unavailable(exc)
            if translated is exc:
                raise
            raise translated from exc
        self._resolve_sample_clock_wait()
        logger.info(
            "DAQ backend ready (%s): %d tasks, master clock on %s at %d Hz",
            cfg.source,
            len(self._tasks),
            cfg.timing.master_device,
            RATE_HZ,
        )

    # ----------------------------------------------------------------------------------------
    # Construction
    # ----------------------------------------------------------------------------------------

    @classmethod
    def from_config(cls, path: str | Path, *, nidaqmx_module: Any = None) -> DaqBackend:
        """Read the station's TOML file and open the hardware.

        Parameters
        ----------
        path : str or Path
            Channel map and calibration (see ``examples/daq-station.toml``).
        nidaqmx_module : module, optional
            ``nidaqmx`` or a stand-in; default: import ``nidaqmx``.

        Raises
        ------
        ValueError
            The file is missing or holds a bad value (one line naming the key).
        DaqUnavailable
            ``nidaqmx`` or the NI-DAQmx driver is missing, or the driver refused a channel.
        """
        config = load_daq_config(path)
        return cls(config, nidaqmx_module=nidaqmx_module)

    def _check_version(self) -> None:
        version = getattr(self._nidaqmx, "__version__", None)
        if isinstance(version, str) and version != NIDAQMX_VERSION:
            logger.warning(
                "nidaqmx %s is installed; this backend was tested against %s",
                version,
                NIDAQMX_VERSION,
            )

    def _unavailable(self, exc: BaseException) -> BaseException:
        """Translate an exception raised while setting up into :class:`DaqUnavailable`."""
        errors = self._nidaqmx.errors
        name = type(exc).__name__
        if isinstance(exc, getattr(errors, "DaqNotFoundError", _NeverRaisedError)):
            return DaqUnavailable(
                f"nidaqmx is installed but the NI-DAQmx driver (runtime) is missing ({name}); "
                f"{_INSTALL_DRIVER}"
            )
        if isinstance(exc, getattr(errors, "DaqNotSupportedError", _NeverRaisedError)):
            return DaqUnavailable(
                f"NI-DAQmx does not support this platform ({name}: {_first_line(exc)}); run the "
                "controller on Windows or a Linux distribution that NI-DAQmx supports"
            )
        if isinstance(exc, getattr(errors, "DaqFunctionNotSupportedError", _NeverRaisedError)):
            return DaqUnavailable(
                f"the installed NI-DAQmx driver is too old for nidaqmx {NIDAQMX_VERSION} "
                f"({name}: {_first_line(exc)}); update the NI-DAQmx driver from ni.com/downloads"
            )
        if isinstance(exc, self._DaqError):
            code = _error_code(exc)
            return DaqUnavailable(
                f"NI-DAQmx refused {self._doing}: {_first_line(exc)} (DaqError {code}); check "
                f"the device and channel names in {self._config.source} against NI MAX"
            )
        return exc

    def _new_task(self, label: str, channels: list[str], positions: list[int]) -> _TaskSlot:
        self._doing = f"creating the task for {label}"
        task = self._nidaqmx.Task()
        slot = _TaskSlot(task, label, channels, np.array(positions, dtype=np.intp))
        self._tasks.append(slot)
        return slot

    def _hw_timing(self, slot: _TaskSlot, source: str) -> None:
        c = self._nidaqmx.constants
        self._doing = f"the {RATE_HZ} Hz hardware-timed single-point clock of {slot.label}"
        slot.task.timing.cfg_samp_clk_timing(
            rate=float(RATE_HZ),
            source=source,
            active_edge=c.Edge.RISING,
            sample_mode=c.AcquisitionType.HW_TIMED_SINGLE_POINT,
        )

    def _set_up(self) -> None:
        cfg = self._config
        c = self._nidaqmx.constants
        master = cfg.timing.master_device
        clock = cfg.timing.sample_clock_source
        terminal = {
            "DEFAULT": c.TerminalConfiguration.DEFAULT,
            "RSE": c.TerminalConfiguration.RSE,
            "NRSE": c.TerminalConfiguration.NRSE,
            "DIFF": c.TerminalConfiguration.DIFF,
        }
        decoding = {"X1": c.EncoderType.X_1, "X2": c.EncoderType.X_2, "X4": c.EncoderType.X_4}

        # Analog inputs: (channel, position in self._ai_v, (name, group)).
        ai_items: list[tuple[str, int, Any]] = []
        for offset, (group, what) in enumerate(
            (
                (cfg.potentiometers, "potentiometer"),
                (cfg.pressure_a, "pressure_a"),
                (cfg.pressure_b, "pressure_b"),
            )
        ):
            for j, ch in enumerate(group.channels):
                ai_items.append((ch, offset * N_JOINTS + j, (f"{JOINT_NAMES[j]}_{what}", group)))
        ai_items.append(
            (cfg.supply_pressure.channel, 3 * N_JOINTS, ("supply_pressure", cfg.supply_pressure))
        )
        for device, items in _group_by_device(ai_items, first_device=master):
            slot = self._new_task(
                f"analog inputs on {device}", [i[0] for i in items], [i[1] for i in items]
            )
            for ch, _, (name, group) in items:
                self._doing = f"analog input {ch} ({name})"
                slot.task.ai_channels.add_ai_voltage_chan(
                    physical_channel=ch,
                    name_to_assign_to_channel=name,
                    terminal_config=terminal[group.terminal],
                    min_val=group.min_v,
                    max_val=group.max_v,
                    units=c.VoltageUnits.VOLTS,
                )
            # The master card's own clock runs the loop; every other task follows it.
            self._hw_timing(slot, "" if device == master else clock)
            self._ai.append(slot)

        # Servo valves.
        ao_items = [(ch, j, f"{JOINT_NAMES[j]}_valve") for j, ch in enumerate(cfg.valves.channels)]
        for device, items in _group_by_device(ao_items):
            slot = self._new_task(
                f"valve outputs on {device}", [i[0] for i in items], [i[1] for i in items]
            )
            for ch, _, name in items:
                self._doing = f"analog output {ch} ({name})"
                slot.task.ao_channels.add_ao_voltage_chan(
                    physical_channel=ch,
                    name_to_assign_to_channel=name,
                    min_val=cfg.valves.min_v,
                    max_val=cfg.valves.max_v,
                    units=c.VoltageUnits.VOLTS,
                )
            self._hw_timing(slot, clock)
            self._ao.append(slot)

        # Encoders: one task per counter.
        for enc, what, slots in (
            (cfg.spring_encoders, "spring_encoder", self._spring_ci),
            (cfg.motor_encoders, "motor_encoder", self._motor_ci),
        ):
            for j, ch in enumerate(enc.channels):
                name = f"{JOINT_NAMES[j]}_{what}"
                slot = self._new_task(f"{name} on {ch}", [ch], [j])
                self._doing = f"counter {ch} ({name})"
                slot.task.ci_channels.add_ci_ang_encoder_chan(
                    counter=ch,
                    name_to_assign_to_channel=name,
                    decoding_type=decoding[enc.decoding],
                    zidx_enable=False,
                    units=c.AngleUnits.TICKS,
                    pulses_per_rev=enc.pulses_per_rev,
                    initial_angle=0.0,
                )
                if cfg.timing.counter_timing == "sample_clock":
                    self._hw_timing(slot, clock)
                slots.append(slot)

        # Digital outputs (on demand): positions 0 power enable, 1 beacon, 2 watchdog.
        dig = cfg.digital
        do_items = [
            (dig.power_enable, 0, "power_enable"),
            (dig.beacon, 1, "beacon"),
            (dig.watchdog, 2, "watchdog"),
        ]
        for device, items in _group_by_device(do_items):
            slot = self._new_task(
                f"digital outputs on {device}", [i[0] for i in items], [i[1] for i in items]
            )
            for line, _, name in items:
                self._doing = f"digital output {line} ({name})"
                slot.task.do_channels.add_do_chan(
                    lines=line,
                    name_to_assign_to_lines=name,
                    line_grouping=c.LineGrouping.CHAN_PER_LINE,
                )
            self._do.append(slot)
        di = self._new_task(f"e-stop input on {dig.estop}", [dig.estop], [0])
        self._doing = f"digital input {dig.estop} (estop)"
        di.task.di_channels.add_di_chan(
            lines=dig.estop,
            name_to_assign_to_lines="estop",
            line_grouping=c.LineGrouping.CHAN_PER_LINE,
        )
        self._di = di

        # Start: on-demand lines first (outputs off), then every task that follows the clock,
        # valves at 0 V before the first clock edge, and the master clock last.
        for slot in (*self._do, di):
            self._doing = f"starting {slot.label}"
            slot.task.start()
        for slot in self._do:
            self._doing = f"writing the initial (off) levels of {slot.label}"
            self._write_slot(slot, [False, False, False])
        followers = [
            *self._spring_ci,
            *self._motor_ci,
            *self._ao,
            *(s for s in self._ai if _device_of(s.channels[0]) != master),
        ]
        for slot in followers:
            self._doing = f"starting {slot.label}"
            slot.task.start()
        for slot in self._ao:
            self._doing = f"writing 0 V to {slot.label}"
            self._write_slot(slot, [0.0] * N_JOINTS)
        master_slot = self._ai[0]
        self._doing = f"starting {master_slot.label} (the master clock)"
        master_slot.task.start()
        # Keep self._tasks in start order so that close() can reverse it.
        started = [*self._do, di, *followers, master_slot]
        self._tasks = started
        self._doing = "running"

    def _abandon_tasks(self) -> None:
        for slot in self._tasks:
            try:
                slot.task.close()
            except Exception:  # best effort while reporting the real error
                logger.debug("closing %s after a failed start-up failed", slot.label, exc_info=True)
        self._tasks = []

    def _resolve_sample_clock_wait(self) -> None:
        """Find DAQmxWaitForNextSampleClock in the library nidaqmx has loaded (see module doc)."""
        module = self._nidaqmx
        try:
            lib = getattr(module, "_lib", None)
            if lib is None:
                lib = importlib.import_module(f"{module.__name__}._lib")
            importer = lib.lib_importer
            c_func = importer.windll.DAQmxWaitForNextSampleClock
            if getattr(c_func, "argtypes", None) is None:
                c_func.argtypes = [
                    importer.task_handle,
                    ctypes.c_double,
                    ctypes.POINTER(lib.c_bool32),
                ]
            self._wait_c_func = c_func
            self._c_bool32 = lib.c_bool32
        except Exception as exc:  # reported when the wait is used
            self._wait_unavailable = f"{type(exc).__name__}: {_first_line(exc)}"
            logger.warning(
                "DAQmxWaitForNextSampleClock is not reachable (%s); the loop must be paced by "
                "read()",
                self._wait_unavailable,
            )

    # ----------------------------------------------------------------------------------------
    # Properties
    # ----------------------------------------------------------------------------------------

    @property
    def config(self) -> DaqConfig:
        """The channel map and calibration this backend runs with."""
        return self._config

    @property
    def spring_stiffness_nm_per_rad(self) -> np.ndarray:
        """Calibrated spring stiffness per joint, N m/rad (a copy): torque = k * deflection."""
        return self._stiffness.copy()

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    # ----------------------------------------------------------------------------------------
    # The 1 kHz path
    # ----------------------------------------------------------------------------------------

    def _check_open(self, operation: str) -> None:
        if self._closed:
            raise DaqIOError(f"cannot {operation}: the DAQ backend is closed")

    @staticmethod
    def _io_error(operation: str, slot: _TaskSlot | None, exc: BaseException) -> DaqIOError:
        where = f" on {slot.label}" if slot is not None else ""
        code = _error_code(exc)
        return DaqIOError(
            f"NI-DAQmx {operation} failed{where}: {_first_line(exc)} (DaqError {code})", code
        )

    def _write_slot(self, slot: _TaskSlot, values: Sequence[Any]) -> None:
        data = [values[p] for p in slot.positions]
        slot.task.write(data[0] if slot.n == 1 else data, auto_start=False, timeout=self._timeout_s)

    def wait_for_next_sample_clock(self, timeout_s: float | None = None) -> bool:
        """Wait for the next 1 kHz sample clock of the master card; return True if late.

        Late means the call started after the clock edge it should have waited for, i.e. the
        previous tick overran (one or more sample clocks were missed); each late call adds one
        to :attr:`late_count`. NI-DAQmx reports lateness as an error by default; it is returned
        here as ``True`` so that the runtime's overrun-streak check decides what to do.

        Parameters
        ----------
        timeout_s : float, optional
            Longest wait, s (default ``timing.timeout_s`` from the config).

        Raises
        ------
        DaqIOError
            The wait timed out (the clock stopped) or NI-DAQmx failed otherwise, or the wait
            function cannot be reached (then pace the loop with :meth:`read`).
        """
        t = (
            self._timeout_s
            if timeout_s is None
            else check_range("timeout_s", timeout_s, 0.0, 10.0, "s", lo_open=True)
        )
        self._check_open("wait for the sample clock")
        if self._wait_c_func is None:
            raise DaqIOError(
                f"DAQmxWaitForNextSampleClock is not reachable ({self._wait_unavailable}); pace "
                "the loop with read(), which waits for the next sample"
            )
        master = self._ai[0]
        is_late = self._c_bool32(0)
        status = int(self._wait_c_func(master.task._handle, t, ctypes.byref(is_late)))
        late = bool(is_late.value) or status in _LATE_CODES
        if status and status not in _LATE_CODES:
            try:
                master.task._interpreter.check_for_error(status)
            except self._DaqError as exc:
                raise self._io_error("wait for the next sample clock", master, exc) from exc
            if status < 0:  # check_for_error should have raised; never go on silently
                raise DaqIOError(
                    f"NI-DAQmx wait for the next sample clock failed on {master.label} "
                    f"(status {status})",
                    status,
                )
        if late:
            self.late_count += 1
        if self._ao_zero_pending:
            self._write_valves_zero()
        return late

    def read(self, frame: SensorFrame) -> None:
        """Read every input once and fill ``frame`` in SI units (rad, Pa), joints q1..q4.

        In hardware-timed single-point mode the analog read returns the sample of the latest
        sample clock and waits for the next one if it was already read. The first read also
        sets the motor-encoder offsets from the potentiometers when the config asks for it.

        Raises
        ------
        DaqIOError
            NI-DAQmx failed (e.g. the read timed out because the clock stopped).
        """
        self._check_open("read")
        t = self._timeout_s
        slot: _TaskSlot | None = None
        try:
            for slot in self._ai:
                values = slot.task.read(timeout=t)
                if slot.n == 1:
                    self._ai_v[slot.positions[0]] = values
                else:
                    self._ai_v[slot.positions] = values
            for j, slot in enumerate(self._spring_ci):
                self._spring_ticks[j] = slot.task.read(timeout=t)
            for j, slot in enumerate(self._motor_ci):
                self._motor_ticks[j] = slot.task.read(timeout=t)
            slot = self._di
            assert slot is not None
            level = slot.task.read(timeout=t)
        except self._DaqError as exc:
            raise self._io_error("read", slot, exc) from exc
        if isinstance(level, list | tuple):  # one line -> one value, whatever the grouping
            level = level[0]
        self._estop_high = bool(level)

        n = N_JOINTS
        v = self._ai_v
        np.subtract(v[0:n], self._pot_offset_v, out=self._scratch)
        np.multiply(self._scratch, self._pot_gain, out=frame.potentiometer_angle_rad)
        np.multiply(v[n : 2 * n], self._pa_scale, out=frame.pressure_a_pa)
        np.add(frame.pressure_a_pa, self._pa_offset, out=frame.pressure_a_pa)
        np.multiply(v[2 * n : 3 * n], self._pb_scale, out=frame.pressure_b_pa)
        np.add(frame.pressure_b_pa, self._pb_offset, out=frame.pressure_b_pa)
        supply = self._config.supply_pressure
        frame.supply_pressure_pa = supply.scale_pa_per_v * float(v[3 * n]) + supply.offset_pa

        np.multiply(self._spring_ticks, self._spring_rad_per_tick, out=frame.spring_deflection_rad)
        np.multiply(self._motor_ticks, self._motor_rad_per_tick, out=frame.motor_angle_rad)
        if not self._motor_homed:
            # The incremental encoder starts at 0; the potentiometer says where the motor is.
            np.subtract(
                frame.potentiometer_angle_rad, frame.motor_angle_rad, out=self._motor_offset_rad
            )
            self._motor_homed = True
            logger.info(
                "motor encoders set from the potentiometers: offset %s rad", self._motor_offset_rad
            )
        np.add(frame.motor_angle_rad, self._motor_offset_rad, out=frame.motor_angle_rad)
        frame.estop_pressed = self._estop_high == self._estop_pressed_level

    def write(self, command: ActuatorCommand) -> None:
        """Write the valve volts (sign applied, limited to the range) and the digital lines.

        A non-finite valve command becomes 0 V (valve neutral). The analog outputs change at
        the next sample clock; the digital lines change now.

        Raises
        ------
        DaqIOError
            NI-DAQmx failed.
        """
        self._check_open("write")
        v = self._valve_v
        np.copyto(v, command.valve_command_v)
        np.nan_to_num(v, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        np.multiply(v, self._valve_sign, out=v)
        np.clip(v, self._valve_min_v, self._valve_max_v, out=v)
        values = v.tolist()
        slot: _TaskSlot | None = None
        try:
            for slot in self._ao:
                self._write_slot(slot, values)
            self._ao_zero_pending = False
            self._watchdog = bool(command.watchdog_toggle)
            lines = [bool(command.power_enable), bool(command.beacon), self._watchdog]
            for slot in self._do:
                self._write_slot(slot, lines)
        except self._DaqError as exc:
            raise self._io_error("write", slot, exc) from exc

    def _write_valves_zero(self) -> None:
        self._check_open("write 0 V to the valves")
        zeros = [0.0] * N_JOINTS
        for slot in self._ao:
            try:
                self._write_slot(slot, zeros)
            except self._DaqError as exc:
                raise self._io_error("write 0 V", slot, exc) from exc
        self._ao_zero_pending = False

    def safe_state(self) -> None:
        """Power enable off, beacon off (now), valves 0 V (from the next sample clock).

        The digital lines go first: they are on demand and switch the hydraulic power off at
        once. The valve write is latched at the next sample clock; if NI-DAQmx refuses it as a
        second write within one sample period, it is written again after the next clock (by
        :meth:`wait_for_next_sample_clock` or :meth:`close`). Every step is tried even when an
        earlier one fails; the first failure is raised at the end.

        Raises
        ------
        DaqIOError
            A line or the valves could not be written.
        """
        self._check_open("go to the safe state")
        failures: list[DaqIOError] = []
        lines = [False, False, self._watchdog]  # the watchdog keeps its level: no extra edge
        for slot in self._do:
            try:
                self._write_slot(slot, lines)
            except self._DaqError as exc:
                failures.append(self._io_error("write the safe state", slot, exc))
        try:
            self._write_valves_zero()
        except DaqIOError as exc:
            if exc.error_code in _MULTIPLE_WRITES_CODES:
                self._ao_zero_pending = True
                logger.warning("valves 0 V deferred to the next sample clock: %s", exc)
            else:
                failures.append(exc)
        for failure in failures:
            logger.error("safe state: %s", failure)
        if failures:
            raise failures[0]

    def raw_sample(self) -> RawSample:
        """Copies of the raw readings of the last :meth:`read` (V, ticks, line level)."""
        n = N_JOINTS
        v = self._ai_v
        return RawSample(
            potentiometer_v=v[0:n].copy(),
            pressure_a_v=v[n : 2 * n].copy(),
            pressure_b_v=v[2 * n : 3 * n].copy(),
            supply_pressure_v=float(v[3 * n]),
            spring_encoder_ticks=self._spring_ticks.copy(),
            motor_encoder_ticks=self._motor_ticks.copy(),
            estop_line_high=self._estop_high,
        )

    # ----------------------------------------------------------------------------------------
    # Shutting down
    # ----------------------------------------------------------------------------------------

    def close(self) -> None:
        """Safe state, then stop and close every task. Idempotent.

        The valves' 0 V is given two sample periods to be latched before the clock stops. The
        master clock is stopped first, then the other tasks in reverse start order; every task
        is closed even when something fails, and the first failure is raised at the end.

        Raises
        ------
        DaqIOError
            The safe state, a stop or a close failed (all tasks are closed regardless).
        """
        if self._closed:
            return
        failures: list[BaseException] = []
        try:
            self.safe_state()
        except DaqIOError as exc:
            failures.append(exc)
        time.sleep(2.0 * DT_S)
        if self._ao_zero_pending:
            try:
                self._write_valves_zero()
                time.sleep(2.0 * DT_S)
            except DaqIOError as exc:
                failures.append(exc)
        self._closed = True
        master = self._ai[0]
        stop_order = [master, *(s for s in reversed(self._tasks) if s is not master)]
        for action, order in (("stop", stop_order), ("close", stop_order)):
            for slot in order:
                try:
                    getattr(slot.task, action)()
                except Exception as exc:  # every task must still be closed
                    failures.append(
                        DaqIOError(
                            f"NI-DAQmx {action} failed on {slot.label}: {_first_line(exc)}",
                            _error_code(exc),
                        )
                    )
        self._tasks = []
        if failures:
            for failure in failures:
                logger.error("closing the DAQ backend: %s", failure)
            raise failures[0]
        logger.info("DAQ backend closed")

    def __enter__(self) -> DaqBackend:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
