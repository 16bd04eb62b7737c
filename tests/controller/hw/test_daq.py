"""Tests of the NI-DAQ backend: the TOML channel map, the scaling, and the adapter.

The adapter runs against ``FakeNidaqmx``, a recorded-I/O stand-in for exactly the ``nidaqmx``
calls the adapter makes: it records every call and returns scripted input values. When the
real ``nidaqmx`` is installed, the recorded calls are also checked against its signatures and
constant names, so that the stand-in cannot drift away from the real API unnoticed.
"""

from __future__ import annotations

import copy
import ctypes
import ctypes.util
import enum
import inspect
import math
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.backend import ActuatorCommand, SensorFrame
from controller.device import ENCODER_PULSES_PER_REV, RATE_HZ
from controller.hw.config import (
    fit_potentiometer,
    fit_pressure_sensor,
    fit_spring_stiffness,
    load_daq_config,
    parse_daq_config,
)
from controller.hw.daq import DaqBackend, DaqIOError, DaqUnavailable
from tests.controller.hw.fake_nidaqmx import (
    FAKE_CONSTANTS,
    FakeDaqError,
    FakeDaqNotFoundError,
    FakeNidaqmx,
)

REPO = Path(__file__).resolve().parents[3]
EXAMPLE = REPO / "examples" / "daq-station.toml"


def example_doc() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE.read_text(encoding="utf-8"))


def make_backend(doc: dict[str, Any] | None = None) -> tuple[DaqBackend, FakeNidaqmx]:
    fake = FakeNidaqmx()
    config = parse_daq_config(example_doc() if doc is None else doc, source="test.toml")
    return DaqBackend(config, nidaqmx_module=fake), fake


# ------------------------------------------------------------------------------------------
# The TOML file
# ------------------------------------------------------------------------------------------


def test_example_file_parses_into_the_values_it_holds() -> None:
    doc = example_doc()
    cfg = load_daq_config(EXAMPLE)
    assert cfg.valves.channels == tuple(doc["valves"]["channels"])
    assert cfg.spring_encoders.channels == tuple(doc["spring_encoders"]["channels"])
    assert cfg.motor_encoders.channels == tuple(doc["motor_encoders"]["channels"])
    assert cfg.potentiometers.gain == tuple(doc["potentiometers"]["gain_rad_per_v"])
    assert cfg.pressure_b.offset == tuple(doc["pressure_b"]["offset_pa"])
    assert cfg.spring_stiffness_nm_per_rad == tuple(doc["springs"]["stiffness_nm_per_rad"])
    assert cfg.supply_pressure.channel == doc["supply_pressure"]["channel"]
    assert cfg.digital.estop == doc["digital"]["estop"]
    assert cfg.timing.sample_clock_source == doc["timing"]["sample_clock_source"]
    assert cfg.source == str(EXAMPLE)


def test_optional_keys_take_their_documented_defaults() -> None:
    doc = example_doc()
    del doc["timing"]
    for section in ("spring_encoders", "motor_encoders"):
        for key in ("pulses_per_rev", "decoding", "pulley_ratio"):
            del doc[section][key]
    del doc["motor_encoders"]["init_from_potentiometer"]
    for section in ("valves", "potentiometers", "pressure_a"):
        del doc[section]["min_v"]
        del doc[section]["max_v"]
    del doc["potentiometers"]["terminal"]
    doc["potentiometers"]["channels"][0] = "Dev7/ai0"
    cfg = parse_daq_config(doc)
    assert cfg.timing.master_device == "Dev7"
    assert cfg.timing.sample_clock_source == "/Dev7/ai/SampleClock"
    assert cfg.timing.counter_timing == "sample_clock"
    assert cfg.spring_encoders.pulses_per_rev == ENCODER_PULSES_PER_REV
    assert cfg.motor_encoders.decoding == "X4"
    assert cfg.motor_encoders.pulley_ratio == (1.0, 1.0, 1.0, 1.0)
    assert cfg.motor_encoders.init_from_potentiometer is True
    assert cfg.spring_encoders.init_from_potentiometer is False
    assert (cfg.valves.min_v, cfg.valves.max_v) == (-10.0, 10.0)
    assert (cfg.pressure_a.min_v, cfg.pressure_a.max_v) == (-10.0, 10.0)
    assert cfg.potentiometers.terminal == "DEFAULT"


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """A mutation of the example document: set doc[a][b]... (index with [i] for lists)."""

    def apply(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = doc
        for p in parents:
            node = node[p]
        if last.endswith("]"):
            name, idx = last[:-1].split("[")
            node[name][int(idx)] = value
        else:
            node[last] = value

    return apply


def _delete(path: str) -> Callable[[dict[str, Any]], None]:
    def apply(doc: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        node: Any = doc
        for p in parents:
            node = node[p]
        del node[last]

    return apply


BAD_VALUES = [
    # (mutation, substrings the one-line message must contain)
    (_delete("valves"), ["missing section [valves]"]),
    (_set("valve", {"channels": []}), ["unknown section [valve]"]),
    (_set("valves", 5), ["[valves] must be a table", "5"]),
    (_set("valves.sgn", [1, 1, 1, 1]), ["unknown key valves.sgn", "allowed", "sign"]),
    (_delete("valves.channels"), ["missing key valves.channels"]),
    (_set("valves.channels", ["Dev1/ao0", "Dev1/ao1", "Dev1/ao2"]), ["valves.channels", "4"]),
    (
        _set("valves.channels[1]", "Dev1/ai1"),
        ["valves.channels[q2]", "'Dev1/ai1'", "analog output"],
    ),
    (_set("valves.sign[2]", 2), ["valves.sign[q3]", "2", "allowed 1 or -1"]),
    (_set("valves.sign[0]", True), ["valves.sign[q1]", "True", "allowed 1 or -1"]),
    (_set("valves.min_v", -11.0), ["valves.min_v", "-11", "allowed -10 <= valves.min_v"]),
    (
        _set("potentiometers.min_v", 10.0),
        ["potentiometers.min_v 10 V must be below potentiometers.max_v 10 V"],
    ),
    (_set("valves.min_v", 1.0), ["valves.min_v 1 V", "must include 0 V"]),
    (_set("valves.max_v", "10"), ["valves.max_v", "'10'", "not a number"]),
    (_set("spring_encoders.pulses_per_rev", 0), ["spring_encoders.pulses_per_rev", "0"]),
    (_set("spring_encoders.pulses_per_rev", 80000.5), ["pulses_per_rev", "80000.5", "integer"]),
    (_set("spring_encoders.decoding", "X3"), ["spring_encoders.decoding", "'X3'", "'X4'"]),
    (_set("spring_encoders.init_from_potentiometer", True), ["unknown key spring_encoders.init"]),
    (_set("motor_encoders.pulley_ratio[0]", 0.0), ["motor_encoders.pulley_ratio[q1]", "0"]),
    (_set("motor_encoders.init_from_potentiometer", "yes"), ["init_from_potentiometer", "'yes'"]),
    (_set("motor_encoders.channels[3]", "Dev3/ai7"), ["motor_encoders.channels[q4]", "counter"]),
    (_set("springs.stiffness_nm_per_rad[1]", 3.05), ["springs.stiffness_nm_per_rad[q2] 3.05"]),
    (_set("springs.stiffness_nm_per_rad[0]", -172.0), ["stiffness_nm_per_rad[q1] -172"]),
    (_set("springs.stiffness_nm_per_rad[3]", math.nan), ["stiffness_nm_per_rad[q4]", "nan"]),
    (_delete("springs.stiffness_nm_per_rad"), ["missing key springs.stiffness_nm_per_rad"]),
    (_set("potentiometers.gain_rad_per_v[3]", 0.0), ["potentiometers.gain_rad_per_v[q4] 0"]),
    (_set("potentiometers.gain_rad_per_v[0]", 57.0), ["gain_rad_per_v[q1] 57", "<= 10"]),
    (_set("potentiometers.offset_v[0]", 12.0), ["potentiometers.offset_v[q1] 12"]),
    (_set("potentiometers.terminal", "SE"), ["potentiometers.terminal", "'SE'", "'RSE'"]),
    (_set("pressure_a.scale_pa_per_v[0]", 16.0), ["pressure_a.scale_pa_per_v[q1] 16"]),
    (_set("pressure_b.offset_pa[1]", "0"), ["pressure_b.offset_pa[q2]", "'0'"]),
    (_set("supply_pressure.channel", "Dev2/ao0"), ["supply_pressure.channel", "analog input"]),
    (_delete("supply_pressure.scale_pa_per_v"), ["missing key supply_pressure.scale_pa_per_v"]),
    (_set("digital.estop_active_level", "LOW"), ["digital.estop_active_level", "'LOW'"]),
    (_set("digital.estop", "Dev2/port1"), ["digital.estop", "digital line"]),
    (
        _set("digital.beacon", "dev2/PORT0/line0"),
        ["digital.beacon", "already used by digital.power_enable"],
    ),
    (
        _set("pressure_b.channels[0]", "Dev1/ai0"),
        ["pressure_b.channels[q1]", "already used by potentiometers.channels[q1]"],
    ),
    (_set("timing.master_device", "Dev3"), ["timing.master_device", "'Dev3'", "'Dev1'"]),
    (
        _set("timing.sample_clock_source", "Dev1/ai/SampleClock"),
        ["timing.sample_clock_source", "'Dev1/ai/SampleClock'", "starting with '/'"],
    ),
    (_set("timing.timeout_s", 0.0), ["timing.timeout_s 0", "0.001"]),
    (_set("timing.counter_timing", "software"), ["timing.counter_timing", "'software'"]),
    (_set("timing.rate_hz", 500), ["unknown key timing.rate_hz"]),
]


@pytest.mark.parametrize(("mutate", "expected"), BAD_VALUES, ids=[e[0] for _, e in BAD_VALUES])
def test_every_bad_value_is_refused_with_one_line_naming_it(
    mutate: Any, expected: list[str]
) -> None:
    doc = example_doc()
    mutate(doc)
    with pytest.raises(ValueError) as info:
        parse_daq_config(doc)
    message = str(info.value)
    assert "\n" not in message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"


def test_load_names_the_file_and_refuses_a_missing_or_broken_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_daq_config(tmp_path / "nope.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[valves\nchannels = 1\n", encoding="utf-8")
    with pytest.raises(ValueError, match="not valid TOML") as info:
        load_daq_config(broken)
    assert str(broken) in str(info.value)
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace('decoding = "X4"', 'decoding = "X5"', 1))
    with pytest.raises(ValueError) as info:
        load_daq_config(bad)
    assert str(info.value).startswith(f"{bad}: spring_encoders.decoding 'X5'")


# ------------------------------------------------------------------------------------------
# Scaling and calibration
# ------------------------------------------------------------------------------------------

# NI-DAQmx: X1 counts one tick per pulse of signal A, X2 two, X4 four.
TICKS_PER_PULSE = {"X1": 1, "X2": 2, "X4": 4}


@pytest.mark.parametrize("decoding", ["X1", "X2", "X4"])
@pytest.mark.parametrize("sign", [1, -1])
@pytest.mark.parametrize("ratio", [1.0, 2.5])
def test_one_turn_of_the_measured_shaft_reads_two_pi(
    decoding: str, sign: int, ratio: float
) -> None:
    doc = example_doc()
    enc = doc["motor_encoders"]
    enc.update(decoding=decoding, sign=[sign, 1, 1, 1], pulley_ratio=[ratio, 1.0, 1.0, 1.0])
    enc["pulses_per_rev"] = 20_000
    cfg = parse_daq_config(doc).motor_encoders
    per_turn = TICKS_PER_PULSE[decoding] * 20_000  # ticks per turn of the encoder shaft
    # q1: one turn of the measured shaft (through the pulley); q2: a quarter turn;
    # q3: one turn backwards; q4: nothing.
    angles = cfg.ticks_to_rad([per_turn * ratio, per_turn / 4, -per_turn, 0.0])
    assert angles == pytest.approx([sign * 2 * math.pi, math.pi / 2, -2 * math.pi, 0.0])


def test_potentiometer_and_pressure_scaling_follow_the_configured_lines() -> None:
    doc = example_doc()
    doc["potentiometers"]["gain_rad_per_v"] = [0.5, -0.25, 1.0, 2.0]
    doc["potentiometers"]["offset_v"] = [5.0, 4.0, 0.0, -1.0]
    doc["pressure_a"]["scale_pa_per_v"] = [1.0e6, 2.0e6, -1.0e6, 5.0e5]
    doc["pressure_a"]["offset_pa"] = [0.0, -1.0e5, 2.0e5, 0.0]
    cfg = parse_daq_config(doc)
    # At v = offset the pot reads 0; one volt above it reads the gain.
    assert cfg.potentiometers.volts_to_rad([5.0, 4.0, 0.0, -1.0]) == pytest.approx([0, 0, 0, 0])
    assert cfg.potentiometers.volts_to_rad([6.0, 5.0, 1.0, 0.0]) == pytest.approx(
        [0.5, -0.25, 1.0, 2.0]
    )
    # 0 V reads the offset; 10 V reads 10 * scale + offset.
    assert cfg.pressure_a.volts_to_pa([0, 0, 0, 0]) == pytest.approx([0.0, -1.0e5, 2.0e5, 0.0])
    assert cfg.pressure_a.volts_to_pa([10, 10, 10, 10]) == pytest.approx(
        [1.0e7, 1.99e7, -9.8e6, 5.0e6]
    )
    assert cfg.supply_pressure.volts_to_pa(5.0) == pytest.approx(
        5.0 * cfg.supply_pressure.scale_pa_per_v
    )
    with pytest.raises(ValueError, match="potentiometers"):
        cfg.pressure_a.volts_to_rad([1, 2, 3, 4])


def test_torque_is_stiffness_times_deflection_with_the_configured_stiffness() -> None:
    doc = example_doc()
    doc["springs"]["stiffness_nm_per_rad"] = [172.0, 178.0, 175.0, 170.0]
    doc["spring_encoders"]["sign"] = [1, -1, 1, 1]
    backend, fake = make_backend(doc)
    ticks = [100.0, 100.0, -2000.0, 0.0]
    for ch, t in zip(backend.config.spring_encoders.channels, ticks, strict=True):
        fake.script(ch, t)
    frame = SensorFrame()
    backend.read(frame)
    rad_per_tick = 2 * math.pi / (4 * ENCODER_PULSES_PER_REV)
    expected_deflection = np.array([100.0, -100.0, -2000.0, 0.0]) * rad_per_tick
    assert frame.spring_deflection_rad == pytest.approx(expected_deflection)
    torque = backend.spring_stiffness_nm_per_rad * frame.spring_deflection_rad
    assert torque == pytest.approx(np.array([172.0, 178.0, 175.0, 170.0]) * expected_deflection)
    assert backend.config.spring_torque_nm(frame.spring_deflection_rad) == pytest.approx(torque)
    # One tick of deflection on q1 is 172 N m/rad * 2 pi / 320 000 = 3.4 mN m.
    assert backend.config.spring_torque_nm([rad_per_tick, 0, 0, 0])[0] == pytest.approx(
        3.377e-3, rel=1e-3
    )


def test_calibration_fits_recover_known_lines() -> None:
    rng = np.random.default_rng(7)
    volts = np.linspace(1.0, 9.0, 200)
    angle = 0.6 * (volts - 5.2) + rng.normal(0, 1e-4, volts.size)
    pot = fit_potentiometer(volts, angle)
    assert pot.gain_rad_per_v == pytest.approx(0.6, rel=1e-3)
    assert pot.offset_v == pytest.approx(5.2, abs=2e-3)
    assert pot.rms_error_rad == pytest.approx(1e-4, rel=0.3)

    pressure = 1.6e6 * volts - 3.0e4
    fit = fit_pressure_sensor(volts, pressure)
    assert (fit.scale_pa_per_v, fit.offset_pa) == pytest.approx((1.6e6, -3.0e4))
    assert fit.rms_error_pa < 1e-3

    deflection = np.linspace(-0.1, 0.1, 50)
    spring = fit_spring_stiffness(deflection, 176.0 * deflection + 0.2)
    assert spring.stiffness_nm_per_rad == pytest.approx(176.0)
    assert spring.torque_offset_nm == pytest.approx(0.2)


@pytest.mark.parametrize(
    ("x", "y", "message"),
    [
        ([1.0, 2.0], [1.0], "must match"),
        ([1.0], [1.0], "at least 2"),
        ([1.0, 1.0, 1.0], [0.0, 1.0, 2.0], "does not vary"),
        ([1.0, math.nan], [0.0, 1.0], "finite"),
    ],
)
def test_calibration_fits_refuse_unusable_recordings(
    x: list[float], y: list[float], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        fit_potentiometer(x, y)


# ------------------------------------------------------------------------------------------
# The adapter against the stand-in
# ------------------------------------------------------------------------------------------


def test_channels_are_created_with_the_configured_names_ranges_and_units() -> None:
    backend, fake = make_backend()
    cfg = backend.config
    C = FAKE_CONSTANTS
    ai = {kw["physical_channel"]: kw for _, kw in fake.calls("add_ai_voltage_chan")}
    groups: list[tuple[tuple[str, ...], Any]] = [
        (cfg.potentiometers.channels, cfg.potentiometers),
        (cfg.pressure_a.channels, cfg.pressure_a),
        (cfg.pressure_b.channels, cfg.pressure_b),
        ((cfg.supply_pressure.channel,), cfg.supply_pressure),
    ]
    assert len(ai) == 13
    for channels, group in groups:
        for ch in channels:
            assert ai[ch]["min_val"] == group.min_v
            assert ai[ch]["max_val"] == group.max_v
            assert ai[ch]["terminal_config"] is C.TerminalConfiguration[group.terminal]
            assert ai[ch]["units"] is C.VoltageUnits.VOLTS
    assert ai["Dev1/ai2"]["name_to_assign_to_channel"] == "q3_potentiometer"

    ao = [kw for _, kw in fake.calls("add_ao_voltage_chan")]
    assert [kw["physical_channel"] for kw in ao] == list(cfg.valves.channels)
    assert all((kw["min_val"], kw["max_val"]) == (-10.0, 10.0) for kw in ao)

    ci = fake.calls("add_ci_ang_encoder_chan")
    counters = [kw["counter"] for _, kw in ci]
    assert counters == [*cfg.spring_encoders.channels, *cfg.motor_encoders.channels]
    assert len({tid for tid, _ in ci}) == 8  # one counter per task
    for _, kw in ci:
        assert kw["decoding_type"] is C.EncoderType.X_4
        assert kw["units"] is C.AngleUnits.TICKS
        assert kw["pulses_per_rev"] == ENCODER_PULSES_PER_REV

    do = fake.calls("add_do_chan")
    assert [kw["lines"] for _, kw in do] == [
        cfg.digital.power_enable,
        cfg.digital.beacon,
        cfg.digital.watchdog,
    ]
    assert all(kw["line_grouping"] is C.LineGrouping.CHAN_PER_LINE for _, kw in do)
    assert [kw["lines"] for _, kw in fake.calls("add_di_chan")] == [cfg.digital.estop]
    # Analog inputs: one task per card, the master card's first.
    ai_tasks = [t for t in fake.tasks if "ai" in t.kinds]
    assert [t.channels[0] for t in ai_tasks] == ["Dev1/ai0", "Dev2/ai0"]
    assert len(fake.tasks) == 2 + 1 + 8 + 1 + 1


def test_timing_is_1khz_hardware_timed_single_point_on_one_clock() -> None:
    backend, fake = make_backend()
    C = FAKE_CONSTANTS
    master = fake.task_of("Dev1/ai0")
    assert master.timing_kwargs == {
        "rate": 1000.0,
        "source": "",
        "active_edge": C.Edge.RISING,
        "sample_mode": C.AcquisitionType.HW_TIMED_SINGLE_POINT,
    }
    followers = [
        fake.task_of(ch)
        for ch in (
            "Dev2/ai0",
            "Dev1/ao0",
            *backend.config.spring_encoders.channels,
            *backend.config.motor_encoders.channels,
        )
    ]
    for task in followers:
        assert task.timing_kwargs is not None
        assert task.timing_kwargs["rate"] == float(RATE_HZ)
        assert task.timing_kwargs["source"] == "/Dev1/ai/SampleClock"
        assert task.timing_kwargs["sample_mode"] is C.AcquisitionType.HW_TIMED_SINGLE_POINT
    for line in ("Dev2/port0/line0", "Dev2/port1/line0"):
        assert fake.task_of(line).timing_kwargs is None  # on demand


def test_on_demand_counters_have_no_sample_clock() -> None:
    doc = example_doc()
    doc["timing"]["counter_timing"] = "on_demand"
    backend, fake = make_backend(doc)
    for ch in backend.config.spring_encoders.channels:
        assert fake.task_of(ch).timing_kwargs is None
    assert fake.task_of("Dev1/ao0").timing_kwargs is not None


def test_start_order_outputs_off_followers_then_valves_zero_then_master_clock() -> None:
    _, fake = make_backend()
    master = fake.task_of("Dev1/ai0")
    do = fake.task_of("Dev2/port0/line0")
    ao = fake.task_of("Dev1/ao0")
    master_start = fake.index(master.tid, "start")
    assert fake.calls("start", master.tid) and master_start == max(
        i for i, (_, m, _) in enumerate(fake.log) if m == "start"
    )
    assert fake.index(do.tid, "write") < fake.index(ao.tid, "start")
    assert fake.writes("Dev2/port0/line0")[0] == [False, False, False]
    assert fake.index(ao.tid, "start") < fake.index(ao.tid, "write") < master_start
    assert fake.writes("Dev1/ao0")[0] == [0.0, 0.0, 0.0, 0.0]
    for task in fake.tasks:
        assert len(fake.calls("start", task.tid)) == 1


def _script_all(fake: FakeNidaqmx, backend: DaqBackend, rng: np.random.Generator) -> dict[str, Any]:
    cfg = backend.config
    raw: dict[str, Any] = {}
    for ch in (*cfg.potentiometers.channels, *cfg.pressure_a.channels, *cfg.pressure_b.channels):
        raw[ch] = float(rng.uniform(0.5, 9.5))
    raw[cfg.supply_pressure.channel] = float(rng.uniform(0.5, 9.5))
    for ch in (*cfg.spring_encoders.channels, *cfg.motor_encoders.channels):
        raw[ch] = float(rng.integers(-50_000, 50_000))
    raw[cfg.digital.estop] = True
    for ch, value in raw.items():
        fake.script(ch, value)
    return raw


def test_read_fills_the_frame_in_si_from_scripted_raw_values() -> None:
    doc = example_doc()
    doc["potentiometers"]["gain_rad_per_v"] = [0.6, -0.5, 0.55, 0.7]
    doc["spring_encoders"]["sign"] = [1, -1, 1, -1]
    doc["motor_encoders"]["sign"] = [-1, 1, 1, 1]
    doc["motor_encoders"]["pulley_ratio"] = [2.0, 1.0, 1.0, 1.0]
    doc["motor_encoders"]["init_from_potentiometer"] = False
    doc["pressure_b"]["offset_pa"] = [1.0e4, 0.0, -2.0e4, 0.0]
    backend, fake = make_backend(doc)
    cfg = backend.config
    raw = _script_all(fake, backend, np.random.default_rng(3))
    frame = SensorFrame()
    backend.read(frame)

    def volts(channels: tuple[str, ...]) -> np.ndarray:
        return np.array([raw[c] for c in channels])

    pot = np.array([0.6, -0.5, 0.55, 0.7]) * (volts(cfg.potentiometers.channels) - 5.0)
    assert frame.potentiometer_angle_rad == pytest.approx(pot)
    assert frame.pressure_a_pa == pytest.approx(1.6e6 * volts(cfg.pressure_a.channels))
    assert frame.pressure_b_pa == pytest.approx(
        1.6e6 * volts(cfg.pressure_b.channels) + np.array([1.0e4, 0.0, -2.0e4, 0.0])
    )
    assert frame.supply_pressure_pa == pytest.approx(1.6e6 * raw[cfg.supply_pressure.channel])
    tick = 2 * math.pi / (4 * 80_000)
    spring = np.array([raw[c] for c in cfg.spring_encoders.channels]) * tick * [1, -1, 1, -1]
    motor = np.array([raw[c] for c in cfg.motor_encoders.channels]) * tick * [-0.5, 1, 1, 1]
    assert frame.spring_deflection_rad == pytest.approx(spring)
    assert frame.motor_angle_rad == pytest.approx(motor)
    assert frame.estop_pressed is False  # line high, active level "low"
    raw_sample = backend.raw_sample()
    assert raw_sample.potentiometer_v == pytest.approx(volts(cfg.potentiometers.channels))
    assert raw_sample.estop_line_high is True
    # Each task was read once, with the configured timeout.
    reads = fake.calls("read")
    assert len(reads) == len(fake.tasks) - 2  # all but the valve and digital-output tasks
    assert all(kw["timeout"] == cfg.timing.timeout_s for _, kw in reads)


def test_first_read_sets_the_motor_encoders_from_the_potentiometers() -> None:
    backend, fake = make_backend()
    cfg = backend.config
    fake.script("Dev1/ai0", 6.0, 6.0)  # 0.6 rad/V * (6 - 5) V = 0.6 rad
    fake.script(cfg.motor_encoders.channels[0], 1234.0, 1234.0 + 3200.0)
    frame = SensorFrame()
    backend.read(frame)
    assert frame.motor_angle_rad[0] == pytest.approx(frame.potentiometer_angle_rad[0])
    assert frame.motor_angle_rad[0] == pytest.approx(0.6)
    backend.read(frame)
    # 3200 ticks later: 3200 * 2 pi / 320 000 = 0.02 pi rad more.
    assert frame.motor_angle_rad[0] == pytest.approx(0.6 + 0.02 * math.pi)


@pytest.mark.parametrize(
    ("active_level", "line_high", "pressed"),
    [("low", False, True), ("low", True, False), ("high", True, True), ("high", False, False)],
)
def test_estop_state_follows_the_configured_active_level(
    active_level: str, line_high: bool, pressed: bool
) -> None:
    doc = example_doc()
    doc["digital"]["estop_active_level"] = active_level
    backend, fake = make_backend(doc)
    fake.script(backend.config.digital.estop, line_high)
    frame = SensorFrame(estop_pressed=not pressed)
    backend.read(frame)
    assert frame.estop_pressed is pressed


def test_write_applies_sign_and_range_to_the_valves_and_writes_the_lines() -> None:
    doc = example_doc()
    doc["valves"]["sign"] = [1, -1, 1, 1]
    doc["valves"]["min_v"] = -5.0
    doc["valves"]["max_v"] = 8.0
    backend, fake = make_backend(doc)
    command = ActuatorCommand(
        valve_command_v=np.array([2.0, 7.0, 15.0, math.nan]),
        power_enable=True,
        beacon=False,
        watchdog_toggle=True,
    )
    backend.write(command)
    assert fake.writes("Dev1/ao0")[-1] == [2.0, -5.0, 8.0, 0.0]
    assert fake.writes("Dev2/port0/line0")[-1] == [True, False, True]
    command.valve_command_v[:] = [-9.0, -9.0, 0.5, -math.inf]
    command.watchdog_toggle = False
    backend.write(command)
    assert fake.writes("Dev1/ao0")[-1] == [-5.0, 8.0, 0.5, 0.0]
    assert fake.writes("Dev2/port0/line0")[-1] == [True, False, False]
    assert command.valve_command_v[0] == -9.0  # the caller's command is left alone


def test_valves_on_two_cards_get_their_own_joints() -> None:
    doc = example_doc()
    doc["valves"]["channels"] = ["Dev1/ao0", "Dev1/ao1", "Dev2/ao0", "Dev2/ao1"]
    backend, fake = make_backend(doc)
    backend.write(ActuatorCommand(valve_command_v=np.array([1.0, 2.0, 3.0, 4.0])))
    assert fake.writes("Dev1/ao0")[-1] == [1.0, 2.0]
    assert fake.writes("Dev2/ao0")[-1] == [3.0, 4.0]


def test_safe_state_switches_power_off_first_then_valves_to_zero_at_once() -> None:
    backend, fake = make_backend()
    backend.write(
        ActuatorCommand(
            np.array([3.0, 3.0, 3.0, 3.0]), power_enable=True, beacon=True, watchdog_toggle=True
        )
    )
    mark = len(fake.log)
    backend.safe_state()
    after = fake.log[mark:]
    do, ao = fake.task_of("Dev2/port0/line0").tid, fake.task_of("Dev1/ao0").tid
    assert [(t, m) for t, m, _ in after] == [(do, "write"), (ao, "write")]
    assert after[0][2]["data"] == [False, False, True]  # the watchdog keeps its level
    assert after[1][2]["data"] == [0.0, 0.0, 0.0, 0.0]


def test_safe_state_defers_the_zero_when_the_card_refuses_a_second_write() -> None:
    backend, fake = make_backend()
    fake.fail_once(
        "write", "Dev1/ao0", FakeDaqError("Multiple writes between sample clocks", -200748)
    )
    backend.safe_state()  # must not raise: power is already off
    assert fake.writes("Dev2/port0/line0")[-1][:2] == [False, False]
    zeros_before = fake.writes("Dev1/ao0").count([0.0, 0.0, 0.0, 0.0])
    assert backend.wait_for_next_sample_clock() is False
    assert fake.writes("Dev1/ao0").count([0.0, 0.0, 0.0, 0.0]) == zeros_before + 1


def test_safe_state_still_zeroes_the_valves_when_the_lines_fail() -> None:
    backend, fake = make_backend()
    fake.fail_once(
        "write", "Dev2/port0/line0", FakeDaqError("The specified resource is reserved.", -50103)
    )
    mark = len(fake.log)
    with pytest.raises(DaqIOError) as info:
        backend.safe_state()
    assert info.value.error_code == -50103
    assert "digital outputs on Dev2" in str(info.value)
    ao = fake.task_of("Dev1/ao0").tid
    assert (ao, "write") in [(t, m) for t, m, _ in fake.log[mark:]]


def test_close_goes_safe_then_stops_the_clock_first_then_closes_everything_once() -> None:
    backend, fake = make_backend()
    backend.write(ActuatorCommand(np.ones(4), power_enable=True))
    mark = len(fake.log)
    backend.close()
    after = fake.log[mark:]
    do, ao = fake.task_of("Dev2/port0/line0").tid, fake.task_of("Dev1/ao0").tid
    master = fake.task_of("Dev1/ai0").tid
    assert [(t, m) for t, m, _ in after[:2]] == [(do, "write"), (ao, "write")]
    stops = [t for t, m, _ in after if m == "stop"]
    closes = [t for t, m, _ in after if m == "close"]
    assert stops[0] == master
    # The rest in reverse start order.
    started = [t for t, m, _ in fake.log[:mark] if m == "start" and t != master]
    assert stops[1:] == started[::-1]
    assert sorted(stops) == sorted(closes) == [t.tid for t in fake.tasks]
    assert max(i for i, e in enumerate(after) if e[1] == "stop") < min(
        i for i, e in enumerate(after) if e[1] == "close"
    )
    n = len(fake.log)
    backend.close()  # idempotent
    assert len(fake.log) == n
    assert backend.closed
    with pytest.raises(DaqIOError, match="closed"):
        backend.read(SensorFrame())
    with pytest.raises(DaqIOError, match="closed"):
        backend.write(ActuatorCommand())


def test_close_closes_every_task_even_when_a_stop_fails() -> None:
    backend, fake = make_backend()
    fake.fail_once(
        "stop", "Dev3/ctr2", FakeDaqError("The operation could not be completed.", -200474)
    )
    with pytest.raises(DaqIOError, match="q3_spring_encoder"):
        backend.close()
    assert sorted(t for t, _ in fake.calls("close")) == [t.tid for t in fake.tasks]


def test_context_manager_closes() -> None:
    backend, fake = make_backend()
    with backend:
        pass
    assert backend.closed
    assert len(fake.calls("close")) == len(fake.tasks)


def test_read_error_is_reported_with_the_task_and_code() -> None:
    backend, fake = make_backend()
    fake.fail_once(
        "read",
        "Dev3/ctr5",
        FakeDaqError("Some or all of the samples have not yet been acquired.", -200284),
    )
    with pytest.raises(DaqIOError) as info:
        backend.read(SensorFrame())
    assert info.value.error_code == -200284
    assert "q2_motor_encoder" in str(info.value) and "\n" not in str(info.value)


def test_wait_for_next_sample_clock_reports_lateness() -> None:
    backend, fake = make_backend()
    master = fake.task_of("Dev1/ai0")
    fake.wait_results = [(0, False), (0, True), (-209802, False), (-209803, False)]
    assert backend.wait_for_next_sample_clock() is False
    assert backend.wait_for_next_sample_clock(0.5) is True
    assert backend.wait_for_next_sample_clock() is True
    assert backend.wait_for_next_sample_clock() is True
    assert backend.late_count == 3
    assert fake.wait_calls[0] == (master._handle, backend.config.timing.timeout_s)
    assert fake.wait_calls[1] == (master._handle, 0.5)
    fake.wait_results = [(-200474, False)]  # timed out: the clock has stopped
    with pytest.raises(DaqIOError) as info:
        backend.wait_for_next_sample_clock()
    assert info.value.error_code == -200474
    with pytest.raises(ValueError, match="timeout_s"):
        backend.wait_for_next_sample_clock(-1.0)


# ------------------------------------------------------------------------------------------
# DaqUnavailable
# ------------------------------------------------------------------------------------------


def test_missing_nidaqmx_package_gives_daq_unavailable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # makes `import nidaqmx` raise ImportError
    with pytest.raises(DaqUnavailable) as info:
        DaqBackend.from_config(EXAMPLE)
    message = str(info.value)
    assert "nidaqmx is not installed" in message
    assert "pip install 'limpact[daq]'" in message and "nidaqmx==1.7.0" in message
    assert "\n" not in message


def test_missing_driver_gives_daq_unavailable() -> None:
    fake = FakeNidaqmx()
    fake.task_error = FakeDaqNotFoundError("Could not find an installation of NI-DAQmx.")
    with pytest.raises(DaqUnavailable) as info:
        DaqBackend.from_config(EXAMPLE, nidaqmx_module=fake)
    message = str(info.value)
    assert "NI-DAQmx driver" in message and "missing" in message and "ni.com" in message
    assert "DaqNotFoundError" in message and "\n" not in message


def test_driver_refusing_a_channel_gives_daq_unavailable_and_releases_tasks() -> None:
    fake = FakeNidaqmx()
    fake.fail_once(
        "add_ai_voltage_chan", "Dev2/ai4", FakeDaqError("Device identifier is invalid.", -200220)
    )
    with pytest.raises(DaqUnavailable) as info:
        DaqBackend.from_config(EXAMPLE, nidaqmx_module=fake)
    message = str(info.value)
    assert "Dev2/ai4" in message and "q1_pressure_b" in message and "-200220" in message
    assert "Device identifier is invalid." in message and "\n" not in message
    assert sorted(t for t, _ in fake.calls("close")) == [t.tid for t in fake.tasks]
    assert fake.calls("start") == []


def test_bad_config_is_a_value_error_before_any_hardware_call(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        EXAMPLE.read_text().replace('estop_active_level = "low"', 'estop_active_level = "lo"')
    )
    fake = FakeNidaqmx()
    with pytest.raises(ValueError, match=r"digital\.estop_active_level 'lo'"):
        DaqBackend.from_config(bad, nidaqmx_module=fake)
    assert fake.log == []


def test_importing_controller_daq_does_not_need_nidaqmx() -> None:
    code = (
        "import sys; sys.modules['nidaqmx'] = None\n"
        "import controller.hw.daq, controller.hw.config\n"
        "assert not any(m.startswith('nidaqmx.') for m in sys.modules), 'nidaqmx imported'\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr


# ------------------------------------------------------------------------------------------
# The stand-in against the real nidaqmx (when installed)
# ------------------------------------------------------------------------------------------


def test_recorded_calls_match_the_real_nidaqmx_api() -> None:
    pytest.importorskip("nidaqmx")
    import nidaqmx._lib
    import nidaqmx._library_interpreter
    import nidaqmx.constants
    import nidaqmx.errors
    import nidaqmx.task.collections as collections
    from nidaqmx.task import Task, Timing

    backend, fake = make_backend()
    backend.read(SensorFrame())
    backend.write(ActuatorCommand())
    backend.close()
    owners = {
        "add_ai_voltage_chan": collections.AIChannelCollection,
        "add_ao_voltage_chan": collections.AOChannelCollection,
        "add_ci_ang_encoder_chan": collections.CIChannelCollection,
        "add_do_chan": collections.DOChannelCollection,
        "add_di_chan": collections.DIChannelCollection,
        "cfg_samp_clk_timing": Timing,
        "start": Task,
        "stop": Task,
        "close": Task,
        "read": Task,
        "write": Task,
    }
    seen = set()
    for _, method, kwargs in fake.log:
        if method in ("Task", "DAQmxWaitForNextSampleClock"):
            continue
        seen.add(method)
        signature = inspect.signature(getattr(owners[method], method))
        signature.bind(None, **kwargs)  # raises TypeError on a name the real API lacks
        for value in kwargs.values():
            if isinstance(value, enum.Enum):
                real_enum = getattr(nidaqmx.constants, type(value).__name__)
                assert value.name in real_enum.__members__
    assert seen == set(owners)
    for name in (
        "DaqError",
        "DaqNotFoundError",
        "DaqNotSupportedError",
        "DaqFunctionNotSupportedError",
    ):
        assert issubclass(getattr(nidaqmx.errors, name), Exception)
    # What wait_for_next_sample_clock reaches into (private in nidaqmx 1.7.0).
    assert not hasattr(Task, "wait_for_next_sample_clock"), "nidaqmx now wraps it: use that"
    assert {"_handle", "_interpreter"} <= set(Task.__slots__)
    assert isinstance(inspect.getattr_static(nidaqmx._lib.DaqLibImporter, "windll"), property)
    assert nidaqmx._lib.lib_importer.task_handle is ctypes.c_void_p
    assert issubclass(nidaqmx._lib.c_bool32, ctypes.c_uint)
    assert callable(nidaqmx._library_interpreter.LibraryInterpreter.check_for_error)


def test_real_nidaqmx_without_driver_gives_daq_unavailable() -> None:
    nidaqmx = pytest.importorskip("nidaqmx")
    # The development and CI machines have the nidaqmx package but no NI-DAQmx driver; on a
    # station PC with the driver this test does not apply (the backend then opens real cards).
    assert not (sys.platform.startswith("win") or ctypes.util.find_library("nidaqmx")), (
        "an NI-DAQmx driver is installed here: run this test on a machine without it"
    )
    with pytest.raises(DaqUnavailable, match=r"NI-DAQmx driver \(runtime\) is missing"):
        DaqBackend.from_config(EXAMPLE, nidaqmx_module=nidaqmx)


def test_example_document_is_not_mutated_by_parsing() -> None:
    doc = example_doc()
    before = copy.deepcopy(doc)
    parse_daq_config(doc)
    assert doc == before
