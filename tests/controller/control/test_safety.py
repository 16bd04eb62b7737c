"""Tests of the software safety layer: one per transition and per trip, property-based
trajectories, a stateful test of the state machine, limits validation and the black box."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from controller.backend import ActuatorCommand
from controller.commands import REQUEST_KINDS
from controller.control.safety import (
    BlackBox,
    Fault,
    FaultRecord,
    SafetyInputs,
    SafetyLayer,
    SafetyLimits,
    SafetyState,
)
from controller.device import (
    MAX_TORQUE_NM,
    MOTOR_DISPLACEMENT_M3_PER_RAD,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
    SPRING_STIFFNESS_NM_PER_RAD,
)

S = SafetyState
MID_RAD = (ROM_MIN_RAD + ROM_MAX_RAD) / 2.0


def healthy(q: np.ndarray | None = None) -> SafetyInputs:
    """A consistent sample at rest well inside every limit."""
    inp = SafetyInputs()
    q = MID_RAD if q is None else q
    inp.q_rad[:] = q
    inp.q_ref_rad[:] = q
    inp.motor_angle_rad[:] = q
    inp.pot_angle_rad[:] = q
    inp.pressure_a_pa[:] = 3.0e6
    inp.pressure_b_pa[:] = 3.0e6
    inp.supply_pressure_pa = 8.0e6
    inp.heartbeat_age_s = 0.01
    return inp


def bring_to(
    state: SafetyState, limits: SafetyLimits | None = None, inp: SafetyInputs | None = None
) -> tuple[SafetyLayer, SafetyInputs]:
    """A layer driven through its requests into ``state`` at tick 0."""
    layer = SafetyLayer(limits)
    inp = healthy() if inp is None else inp
    layer.check(inp, 0)
    path = {
        S.OFF: [],
        S.IDLE: ["power_on"],
        S.ARMED: ["power_on", "arm"],
        S.RUNNING: ["power_on", "arm", "start"],
        S.FAULT: ["power_on", "abort"],
        S.ESTOP: ["estop"],
    }[state]
    for kind in path:
        ok, reason = layer.request(kind, 0, program_checked=True)
        assert ok, reason
    assert layer.state is state
    return layer, inp


# ------------------------------------------------------------------------------ transitions
def test_power_on_moves_off_to_idle() -> None:
    layer, _ = bring_to(S.OFF)
    ok, reason = layer.request("power_on", 1)
    assert ok and layer.state is S.IDLE and layer.power_enabled
    assert "OFF -> IDLE" in reason
    assert layer.state_since_tick == 1


def test_power_on_refused_before_any_sample_was_checked() -> None:
    layer = SafetyLayer()
    ok, reason = layer.request("power_on", 0)
    assert not ok and layer.state is S.OFF
    assert "OFF" in reason and "checked" in reason


def test_power_on_refused_outside_patient_rom() -> None:
    limits = SafetyLimits(rom_min_rad=(0.0, 0.0, 0.0, 0.5))
    inp = healthy()
    inp.q_rad[3] = 0.4  # below the patient's elbow minimum, inside the device ROM
    layer, _ = bring_to(S.OFF, limits, inp)
    ok, reason = layer.request("power_on", 1)
    assert not ok and layer.state is S.OFF
    assert "OFF" in reason and "range-of-motion" in reason and "q4" in reason


# ------------------------------------------------------------------------- return to range
PATIENT = SafetyLimits(rom_min_rad=(-0.087, -0.3, -0.5, 0.2))


def _outside_q1(excess_rad: float = 0.03) -> SafetyInputs:
    inp = healthy()
    q = inp.q_rad.copy()
    q[0] = PATIENT.rom_min_rad[0] - excess_rad  # crept below the patient's minimum
    for row in (inp.q_rad, inp.q_ref_rad, inp.motor_angle_rad, inp.pot_angle_rad):
        row[:] = q
    return inp


def _set_q1(inp: SafetyInputs, q1: float) -> None:
    for row in (inp.q_rad, inp.q_ref_rad, inp.motor_angle_rad, inp.pot_angle_rad):
        row[0] = q1


def test_power_on_and_reset_outside_the_rom_point_to_return_to_range() -> None:
    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1())
    ok, reason = layer.request("power_on", 1)
    assert not ok and "range-of-motion stop on q1" in reason and "return_to_range" in reason
    # In FAULT the creep is latched as a ROM stop (recorded in safe states): reset is refused.
    layer, inp = bring_to(S.FAULT, PATIENT)
    _set_q1(inp, PATIENT.rom_min_rad[0] - 0.03)
    layer.check(inp, 1)
    assert layer.latched & Fault.ROM_LIMIT
    ok, reason = layer.request("reset", 2)
    assert not ok and "still present" in reason and "return_to_range" in reason
    assert layer.state is S.FAULT


@pytest.mark.parametrize("start", [S.OFF, S.FAULT, S.ESTOP])
def test_return_to_range_powers_on_and_ends_once_every_joint_is_inside(start: SafetyState) -> None:
    if start is S.OFF:
        layer, inp = bring_to(S.OFF, PATIENT, _outside_q1())
    else:  # latched, and the arm sank out of range afterwards (recorded, so reset is refused)
        layer, inp = bring_to(start, PATIENT)
        _set_q1(inp, PATIENT.rom_min_rad[0] - 0.03)
        layer.check(inp, 1)
    ok, reason = layer.request("return_to_range", 2)
    assert ok, reason
    assert layer.state is S.IDLE and layer.power_enabled and layer.returning
    assert layer.latched == Fault.NONE  # the request resets what was latched
    assert "q1 (shoulder abduction) from -6.7 deg (limit -5.0 deg)" in reason
    ok, why = layer.request("arm", 3, program_checked=True)
    assert not ok and "returning" in why
    ok, why = layer.set_limits(SafetyLimits())
    assert not ok and "returning" in why
    # The joint comes back a little at a time; none of it trips.
    q1 = PATIENT.rom_min_rad[0] - 0.03
    for k in range(4, 40):
        q1 += 0.001
        _set_q1(inp, q1)
        assert layer.check(inp, k) is S.IDLE, layer.describe()
    assert not layer.returning  # inside again: the return is over, the ROM stop is back
    assert layer.request("arm", 41, program_checked=True)[0]


def test_a_returning_joint_that_goes_further_out_trips() -> None:
    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1(0.03))
    assert layer.request("return_to_range", 1)[0]
    lo = PATIENT.rom_min_rad[0]
    _set_q1(inp, lo - 0.01)  # closer: fine, and the allowance shrinks to it
    assert layer.check(inp, 2) is S.IDLE
    _set_q1(inp, lo - 0.01 - 0.015)  # further out, but within the tolerance
    assert layer.check(inp, 3) is S.IDLE
    _set_q1(inp, lo - 0.01 - 0.025)  # more than RETURN_TOLERANCE_RAD beyond its best
    assert layer.check(inp, 4) is S.FAULT
    assert layer.first_fault is not None and layer.first_fault.fault == Fault.ROM_LIMIT


def test_a_joint_back_inside_gets_no_allowance_and_others_never_had_one() -> None:
    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1(0.03))
    assert layer.request("return_to_range", 1)[0]
    # q4 was inside when the return began: leaving the range trips at once.
    inp.q_rad[3] = PATIENT.rom_min_rad[3] - 0.001
    assert layer.check(inp, 2) is S.FAULT and layer.first_fault is not None
    assert layer.first_fault.joint == 3

    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1(0.03))
    layer.request("return_to_range", 1)
    _set_q1(inp, PATIENT.rom_min_rad[0] + 0.001)
    layer.check(inp, 2)
    assert not layer.returning
    _set_q1(inp, PATIENT.rom_min_rad[0] - 0.001)
    assert layer.check(inp, 3) is S.FAULT


def test_a_return_that_does_not_end_in_time_trips() -> None:
    from controller.control.safety import RETURN_TIMEOUT_S

    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1(0.03))
    assert layer.request("return_to_range", 0)[0]
    deadline = round(RETURN_TIMEOUT_S * 1000)
    assert layer.check(inp, deadline) is S.IDLE
    assert layer.check(inp, deadline + 1) is S.FAULT
    assert layer.latched & Fault.ROM_LIMIT


@pytest.mark.parametrize(
    ("setup", "needle"),
    [
        ("inside", "every joint is inside"),
        ("idle", "allowed without power only"),
        ("estop", "e-stop input is pressed"),
        ("stale", "heartbeat is stale"),
        ("torque", "torque limit on q2"),
    ],
)
def test_return_to_range_refusals_name_what_is_needed(setup: str, needle: str) -> None:
    if setup == "inside":
        layer, inp = bring_to(S.OFF, PATIENT)
    elif setup == "idle":
        layer, inp = bring_to(S.IDLE, PATIENT)
    elif setup == "estop":
        layer, inp = bring_to(S.ESTOP, PATIENT, _outside_q1())
        inp.estop_pressed = True
        layer.check(inp, 1)
    else:
        inp = _outside_q1()
        if setup == "stale":
            inp.heartbeat_age_s = 0.5
        else:
            inp.torque_nm[1] = 30.0
        layer, inp = bring_to(S.OFF, PATIENT, inp)
    before = layer.state
    ok, reason = layer.request("return_to_range", 5)
    assert not ok and needle in reason, reason
    assert layer.state is before and not layer.returning


def test_a_return_trips_when_the_server_heartbeat_goes_stale() -> None:
    layer, inp = bring_to(S.OFF, PATIENT, _outside_q1())
    assert layer.request("return_to_range", 1)[0]
    inp.heartbeat_age_s = 0.5
    assert layer.check(inp, 2) is S.FAULT
    assert layer.latched == Fault.HEARTBEAT_LOST
    # in IDLE without a return a stale heartbeat trips nothing (docs/safety.md)
    layer, inp = bring_to(S.IDLE, PATIENT)
    inp.heartbeat_age_s = 0.5
    assert layer.check(inp, 1) is S.IDLE


def test_power_off_during_a_return_ends_it() -> None:
    layer, _ = bring_to(S.OFF, PATIENT, _outside_q1())
    layer.request("return_to_range", 1)
    assert layer.request("power_off", 2)[0]
    assert layer.state is S.OFF and not layer.returning


def test_power_on_refused_in_fault() -> None:
    layer, _ = bring_to(S.FAULT)
    ok, reason = layer.request("power_on", 1)
    assert not ok and layer.state is S.FAULT
    assert "FAULT" in reason and "reset" in reason


@pytest.mark.parametrize("state", [S.IDLE, S.ARMED, S.RUNNING])
def test_power_off_moves_powered_states_to_off(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, _reason = layer.request("power_off", 1)
    assert ok and layer.state is S.OFF and not layer.power_enabled


def test_arm_moves_idle_to_armed() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.request("arm", 1, program_checked=True)
    assert ok and layer.state is S.ARMED, reason


def test_arm_refused_without_checked_program() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.request("arm", 1)
    assert not ok and layer.state is S.IDLE
    assert "IDLE" in reason and "program" in reason


def test_arm_refused_with_stale_heartbeat() -> None:
    layer, inp = bring_to(S.IDLE)
    inp.heartbeat_age_s = 0.5
    layer.check(inp, 1)
    assert layer.state is S.IDLE  # the heartbeat does not trip in IDLE
    ok, reason = layer.request("arm", 2, program_checked=True)
    assert not ok and layer.state is S.IDLE
    assert "heartbeat" in reason and "IDLE" in reason


def test_arm_refused_in_off() -> None:
    layer, _ = bring_to(S.OFF)
    ok, reason = layer.request("arm", 1, program_checked=True)
    assert not ok and layer.state is S.OFF
    assert "OFF" in reason and "power_on" in reason


def test_start_moves_armed_to_running() -> None:
    layer, _ = bring_to(S.ARMED)
    ok, reason = layer.request("start", 1)
    assert ok and layer.state is S.RUNNING and layer.program_may_play, reason


def test_start_refused_in_idle() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.request("start", 1)
    assert not ok and layer.state is S.IDLE
    assert "IDLE" in reason and "ARMED" in reason


def test_finish_moves_running_to_idle() -> None:
    layer, _ = bring_to(S.RUNNING)
    ok, _reason = layer.request("finish", 1)
    assert ok and layer.state is S.IDLE and not layer.program_may_play


@pytest.mark.parametrize("state", [S.OFF, S.IDLE, S.ARMED, S.FAULT])
def test_finish_refused_when_not_running(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, reason = layer.request("finish", 1)
    assert not ok and layer.state is state
    assert state.name in reason and "RUNNING" in reason


@pytest.mark.parametrize("state", [S.ARMED, S.RUNNING])
def test_stop_moves_armed_or_running_to_idle(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, _reason = layer.request("stop", 1)
    assert ok and layer.state is S.IDLE


def test_stop_in_idle_changes_nothing() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.request("stop", 1)
    assert ok and layer.state is S.IDLE and "no change" in reason


@pytest.mark.parametrize("state", [S.IDLE, S.ARMED, S.RUNNING])
def test_abort_latches_fault(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, _reason = layer.request("abort", 3)
    assert ok and layer.state is S.FAULT
    assert layer.latched == Fault.OPERATOR_ABORT
    rec = layer.first_fault
    assert rec is not None and rec.tick == 3
    assert rec.describe() == f"operator abort (in {state.name})"


@pytest.mark.parametrize("state", list(SafetyState))
def test_estop_request_enters_estop_from_every_state(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, _reason = layer.request("estop", 1)
    assert ok and layer.state is S.ESTOP and not layer.power_enabled
    assert Fault.ESTOP in layer.latched


def test_reset_moves_fault_to_off_when_condition_gone() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[1] = 25.0
    layer.check(inp, 1)
    assert layer.state is S.FAULT
    inp.torque_nm[1] = 0.0
    layer.check(inp, 2)
    ok, reason = layer.request("reset", 3)
    assert ok and layer.state is S.OFF, reason
    assert layer.latched == Fault.NONE and layer.first_fault is None


def test_reset_refused_while_condition_present() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[1] = 25.0
    layer.check(inp, 1)
    layer.check(inp, 2)
    ok, reason = layer.request("reset", 3)
    assert not ok and layer.state is S.FAULT
    assert "FAULT" in reason and "still present" in reason and "torque limit on q2" in reason


def test_reset_from_estop_needs_release() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.estop_pressed = True
    layer.check(inp, 1)
    assert layer.state is S.ESTOP
    ok, reason = layer.request("reset", 2)
    assert not ok and layer.state is S.ESTOP and "release" in reason
    inp.estop_pressed = False
    layer.check(inp, 3)
    assert layer.state is S.ESTOP  # releasing alone does not leave ESTOP
    ok, reason = layer.request("reset", 4)
    assert ok and layer.state is S.OFF, reason


@pytest.mark.parametrize("state", [S.OFF, S.IDLE, S.RUNNING])
def test_reset_refused_when_nothing_latched(state: SafetyState) -> None:
    layer, _ = bring_to(state)
    ok, reason = layer.request("reset", 1)
    assert not ok and layer.state is state
    assert state.name in reason and "nothing" in reason


def test_unknown_request_refused() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.request("jump", 1)
    assert not ok and layer.state is S.IDLE
    assert "'jump'" in reason and "power_on" in reason


def test_set_limits_refused_while_running_accepted_in_idle() -> None:
    layer, _ = bring_to(S.RUNNING)
    narrow = SafetyLimits(torque_limit_nm=(10.0, 10.0, 10.0, 10.0))
    ok, reason = layer.set_limits(narrow)
    assert not ok and "RUNNING" in reason and layer.limits.torque_limit_nm[0] == 20.0
    layer.request("stop", 1)
    ok, _reason = layer.set_limits(narrow)
    assert ok and layer.limits is narrow


# ------------------------------------------------------------------------------ trips
def test_torque_limit_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[2] = -20.5
    assert layer.check(inp, 7) is S.FAULT
    rec = layer.first_fault
    assert rec is not None and rec.fault == Fault.TORQUE_LIMIT
    assert (rec.joint, rec.value, rec.threshold, rec.tick) == (2, 20.5, 20.0, 7)
    assert not layer.power_enabled and not layer.actuators_allowed


def test_torque_at_limit_does_not_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[:] = 20.0
    assert layer.check(inp, 1) is S.RUNNING


def test_power_limit_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[0] = 15.0
    inp.qd_rad_s[0] = 16.0  # 240 W: inside
    assert layer.check(inp, 1) is S.RUNNING
    inp.qd_rad_s[0] = -17.0  # 255 W > 250 W
    assert layer.check(inp, 2) is S.FAULT
    assert layer.latched == Fault.POWER_LIMIT
    rec = layer.first_fault
    assert rec is not None and rec.value == pytest.approx(255.0) and rec.joint == 0


def _stall(inp: SafetyInputs, j: int, err_rad: float) -> None:
    inp.torque_nm[j] = 15.0
    inp.torque_cmd_nm[j] = 15.0
    # the chambers carry the same torque (else the stuck check rightly flags the pressures)
    dp_pa = 15.0 / MOTOR_DISPLACEMENT_M3_PER_RAD
    inp.pressure_a_pa[j] = 3.0e6 + dp_pa / 2.0
    inp.pressure_b_pa[j] = 3.0e6 - dp_pa / 2.0
    inp.qd_rad_s[j] = 0.0
    inp.q_ref_rad[j] = inp.q_rad[j] + err_rad


def test_jam_trip_after_window() -> None:
    layer, inp = bring_to(S.RUNNING)
    window = layer.limits.jam_window_ticks
    rate = 0.0002  # rad/tick: 0.03 rad over the window > 0.02 rad
    for k in range(window):  # stalled ticks 1..window: not yet a full window behind
        _stall(inp, 3, 0.06 + rate * k)
        assert layer.check(inp, 10 + k) is S.RUNNING, layer.describe()
    _stall(inp, 3, 0.06 + rate * window)
    assert layer.check(inp, 10 + window) is S.FAULT
    assert layer.latched == Fault.JAM
    rec = layer.first_fault
    assert rec is not None and rec.joint == 3
    assert rec.value == pytest.approx(rate * window)


def test_jam_not_when_error_constant() -> None:
    layer, inp = bring_to(S.RUNNING)
    _stall(inp, 1, 0.08)  # stalled at high torque, but the error does not grow
    for k in range(1, 1000):
        assert layer.check(inp, k) is S.RUNNING


def test_jam_not_when_joint_moves() -> None:
    layer, inp = bring_to(S.RUNNING)
    for k in range(1, 400):
        _stall(inp, 1, 0.06 + 0.0005 * k)
        inp.qd_rad_s[1] = 0.2  # moving: not a jam
        assert layer.check(inp, k) is S.RUNNING


@pytest.mark.parametrize(("side", "joint"), [("max", 3), ("min", 0)])
def test_rom_limit_trip(side: str, joint: int) -> None:
    limits = SafetyLimits(rom_min_rad=(0.0, -0.3, -0.5, 0.2), rom_max_rad=(1.5, 1.2, 0.8, 2.0))
    layer, inp = bring_to(S.RUNNING, limits)
    bound = limits.rom_max_rad[joint] if side == "max" else limits.rom_min_rad[joint]
    q = bound + (1e-4 if side == "max" else -1e-4)
    for row in (inp.q_rad, inp.motor_angle_rad, inp.pot_angle_rad, inp.q_ref_rad):
        row[joint] = q
    assert layer.check(inp, 1) is S.FAULT
    assert layer.latched == Fault.ROM_LIMIT
    rec = layer.first_fault
    assert rec is not None and rec.joint == joint and rec.threshold == bound


def test_pot_mismatch_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.pot_angle_rad[1] = inp.motor_angle_rad[1] + 0.049
    assert layer.check(inp, 1) is S.RUNNING
    inp.pot_angle_rad[1] = inp.motor_angle_rad[1] - 0.051
    assert layer.check(inp, 2) is S.FAULT
    assert layer.latched == Fault.POT_MISMATCH


@pytest.mark.parametrize("row", range(9))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_sensor_trip(row: int, bad: float) -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.values[row, 2] = bad
    assert layer.check(inp, 1) is S.FAULT
    assert layer.latched == Fault.NON_FINITE_SENSOR
    rec = layer.first_fault
    assert rec is not None and rec.joint == 2
    assert rec.describe().startswith("non-finite sensor value on q3 (shoulder rotation): ")


@pytest.mark.parametrize("field_name", ["supply_pressure_pa", "heartbeat_age_s"])
def test_non_finite_scalar_trip(field_name: str) -> None:
    layer, inp = bring_to(S.RUNNING)
    setattr(inp, field_name, math.nan)
    assert layer.check(inp, 1) is S.FAULT
    assert layer.latched == Fault.NON_FINITE_SENSOR


def test_infinite_heartbeat_age_means_never_heard_not_a_sensor_fault() -> None:
    layer, inp = bring_to(S.IDLE)
    inp.heartbeat_age_s = math.inf
    assert layer.check(inp, 1) is S.IDLE
    assert layer.active == Fault.HEARTBEAT_LOST


def test_stuck_sensor_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    n = layer.limits.stuck_ticks
    step = 0.0003  # the encoder moves, the potentiometer keeps its tick-0 value
    for k in range(1, n):
        inp.motor_angle_rad[0] = MID_RAD[0] + step * k
        inp.q_rad[0] = inp.motor_angle_rad[0]
        assert layer.check(inp, k) is S.RUNNING, layer.describe()
    inp.motor_angle_rad[0] = MID_RAD[0] + step * n
    inp.q_rad[0] = inp.motor_angle_rad[0]
    assert layer.check(inp, n) is S.FAULT
    assert layer.latched == Fault.STUCK_SENSOR
    rec = layer.first_fault
    assert rec is not None and rec.channel == "potentiometer angle" and rec.joint == 0
    assert rec.value == pytest.approx(step * n)


def test_stuck_rule_spares_a_resting_arm() -> None:
    layer, inp = bring_to(S.RUNNING)
    for k in range(1, 2000):
        assert layer.check(inp, k) is S.RUNNING


def test_stuck_torque_pair_ignored_without_power() -> None:
    layer, inp = bring_to(S.OFF)
    for k in range(1, 500):  # spring torque varies, pressures held (supply cut)
        inp.torque_nm[2] = 5.0 * math.sin(k / 20.0)
        assert layer.check(inp, k) is S.OFF
    layer2, inp2 = bring_to(S.IDLE)
    for k in range(1, 500):
        inp2.torque_nm[2] = 5.0 * math.sin(k / 20.0)
        layer2.check(inp2, k)
    assert layer2.latched == Fault.STUCK_SENSOR
    assert layer2.first_fault is not None and layer2.first_fault.channel == "hydraulic torque"


@pytest.mark.parametrize(
    ("row", "value"),
    [
        ("q_rad", float(ROM_MAX_RAD[1]) + 0.36),
        ("motor_angle_rad", float(ROM_MIN_RAD[1]) - 0.36),
        ("pressure_a_pa", 9.1e6),
        ("pressure_b_pa", -0.3e6),
    ],
)
def test_sensor_out_of_range_trip(row: str, value: float) -> None:
    layer, inp = bring_to(S.OFF)
    getattr(inp, row)[1] = value
    assert layer.check(inp, 1) is S.FAULT  # a sensor fault latches even in OFF
    assert Fault.SENSOR_OUT_OF_RANGE in layer.latched
    rec = layer.faults[[r.fault for r in layer.faults].index(Fault.SENSOR_OUT_OF_RANGE)]
    assert rec.joint == 1 and rec.value == value


def test_supply_pressure_out_of_range_trip() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.supply_pressure_pa = 9.5e6
    assert layer.check(inp, 1) is S.FAULT
    assert layer.latched == Fault.SENSOR_OUT_OF_RANGE
    rec = layer.first_fault
    assert rec is not None and rec.channel == "supply pressure" and rec.joint == -1


@pytest.mark.parametrize("state", [S.ARMED, S.RUNNING])
def test_heartbeat_lost_trip(state: SafetyState) -> None:
    layer, inp = bring_to(state)
    inp.heartbeat_age_s = 0.1
    assert layer.check(inp, 1) is state
    inp.heartbeat_age_s = 0.101
    assert layer.check(inp, 2) is S.FAULT
    assert layer.latched == Fault.HEARTBEAT_LOST


def test_heartbeat_ignored_in_idle() -> None:
    layer, inp = bring_to(S.IDLE)
    inp.heartbeat_age_s = 5.0
    assert layer.check(inp, 1) is S.IDLE


def test_overrun_streak_trips_on_twentieth_late_tick() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.tick_late = True
    for k in range(1, 20):
        assert layer.check(inp, k) is S.RUNNING
    assert layer.check(inp, 20) is S.FAULT
    assert layer.latched == Fault.OVERRUN_STREAK
    assert layer.first_fault is not None and layer.first_fault.value == 20


def test_overrun_streak_broken_by_an_on_time_tick() -> None:
    layer, inp = bring_to(S.RUNNING)
    for k in range(1, 200):
        inp.tick_late = k % 20 != 0  # 19 late, 1 on time
        assert layer.check(inp, k) is S.RUNNING


def test_estop_input_enters_estop() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.estop_pressed = True
    assert layer.check(inp, 1) is S.ESTOP
    assert layer.latched == Fault.ESTOP
    assert layer.first_fault is not None
    assert layer.first_fault.describe() == "e-stop: hardware input pressed"


def test_estop_input_in_fault_moves_to_estop() -> None:
    layer, inp = bring_to(S.FAULT)
    inp.estop_pressed = True
    assert layer.check(inp, 1) is S.ESTOP
    assert layer.latched == Fault.OPERATOR_ABORT | Fault.ESTOP


def test_off_latches_sensor_faults_but_not_motion_faults() -> None:
    layer, inp = bring_to(S.OFF)
    inp.torque_nm[0] = 30.0  # the patient pushes an unpowered device
    assert layer.check(inp, 1) is S.OFF
    assert layer.active == Fault.TORQUE_LIMIT and layer.latched == Fault.NONE
    ok, _reason = layer.request("power_on", 2)
    assert not ok
    inp.torque_nm[0] = 0.0
    inp.pot_angle_rad[0] += 0.2
    assert layer.check(inp, 3) is S.FAULT
    assert layer.latched == Fault.POT_MISMATCH


def test_internal_error_latches_fault_without_raising() -> None:
    layer, _ = bring_to(S.RUNNING)
    assert layer.check(None, 5) is S.FAULT  # type: ignore[arg-type]
    assert layer.latched == Fault.INTERNAL_ERROR
    assert layer.first_fault is not None and "AttributeError" in layer.first_fault.describe()


def test_first_fault_kept_and_later_faults_recorded() -> None:
    layer, inp = bring_to(S.RUNNING)
    inp.torque_nm[1] = 21.0
    inp.qd_rad_s[1] = 13.0  # 273 W: power and torque trip in the same tick
    layer.check(inp, 1)
    inp.torque_nm[1] = 0.0
    inp.qd_rad_s[1] = 0.0
    inp.pot_angle_rad[3] += 0.3
    layer.check(inp, 2)
    kinds = [r.fault for r in layer.faults]
    assert kinds == [Fault.TORQUE_LIMIT, Fault.POWER_LIMIT, Fault.POT_MISMATCH]
    assert layer.first_fault is layer.faults[0]
    assert [r.tick for r in layer.faults] == [1, 1, 2]
    assert layer.state is S.FAULT


def test_safe_state_outputs() -> None:
    layer, inp = bring_to(S.RUNNING)
    cmd = ActuatorCommand()
    cmd.valve_command_v[:] = 3.0
    layer.enforce(cmd)
    assert cmd.power_enable and cmd.beacon and np.all(cmd.valve_command_v == 3.0)
    inp.torque_nm[0] = 40.0
    layer.check(inp, 1)
    layer.enforce(cmd)
    assert not cmd.power_enable and not cmd.beacon
    assert np.all(cmd.valve_command_v == 0.0)


def test_black_box_frozen_at_trip_and_released_by_reset() -> None:
    box = BlackBox(width=2, capacity=10)
    layer = SafetyLayer(black_box=box)
    inp = healthy()
    layer.check(inp, 0)
    layer.request("power_on", 0)
    for k in range(1, 6):
        box.push(k, np.array([k, 0.0]))
        layer.check(inp, k)
    layer.request("abort", 6)
    box.push(7, np.array([7.0, 0.0]))  # after the trip: not recorded
    assert box.frozen and box.snapshot()[0].tolist() == [1, 2, 3, 4, 5]
    layer.request("reset", 8)
    box.push(9, np.array([9.0, 0.0]))
    assert not box.frozen and box.snapshot()[0].tolist() == [1, 2, 3, 4, 5, 9]


# ------------------------------------------------------------------------------ soft wall
def test_soft_wall_zero_away_from_limits() -> None:
    layer = SafetyLayer()
    out = np.full(4, 99.0)
    layer.soft_wall_torque(MID_RAD.copy(), np.ones(4), out)
    assert np.all(out == 0.0)


def test_soft_wall_spring_and_damper_values() -> None:
    lim = SafetyLimits()
    layer = SafetyLayer(lim)
    k, d, m = (
        lim.soft_wall_stiffness_nm_per_rad,
        lim.soft_wall_damping_nm_s_per_rad,
        lim.soft_wall_margin_rad,
    )
    q = MID_RAD.copy()
    qd = np.zeros(4)
    q[0] = lim.rom_min_rad[0] + m - 0.03  # 0.03 rad into the lower wall, moving further in
    qd[0] = -0.5
    q[2] = lim.rom_max_rad[2] - m + 0.02  # 0.02 rad into the upper wall, moving out
    qd[2] = -0.5
    out = np.zeros(4)
    layer.soft_wall_torque(q, qd, out)
    assert out[0] == pytest.approx(k * 0.03 + d * 0.5)
    assert out[2] == pytest.approx(-k * 0.02)  # no damping when leaving the wall
    assert out[1] == 0.0 and out[3] == 0.0


@settings(max_examples=200, deadline=None)
@given(
    q=st.lists(st.floats(-4.0, 4.0), min_size=4, max_size=4),
    qd=st.lists(st.floats(-50.0, 50.0), min_size=4, max_size=4),
)
def test_soft_wall_pushes_inward_and_is_bounded(q: list[float], qd: list[float]) -> None:
    lim = SafetyLimits()
    layer = SafetyLayer(lim)
    out = np.zeros(4)
    layer.soft_wall_torque(np.array(q), np.array(qd), out)
    for j in range(4):
        assert abs(out[j]) <= lim.soft_wall_max_torque_nm
        lo = lim.rom_min_rad[j] + lim.soft_wall_margin_rad
        hi = lim.rom_max_rad[j] - lim.soft_wall_margin_rad
        if q[j] < lo:
            assert out[j] > 0.0
        elif q[j] > hi:
            assert out[j] < 0.0
        else:
            assert out[j] == 0.0


# ------------------------------------------------------------------------------ limits
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (
            {"torque_limit_nm": (37.0, 20.0, 20.0, 20.0)},
            "torque_limit_nm[0] 37 N m is out of range; allowed 0 < torque_limit_nm[0] <= 36 N m",
        ),
        ({"torque_limit_nm": (20.0, 0.0, 20.0, 20.0)}, "torque_limit_nm[1] 0 N m"),
        ({"torque_limit_nm": (20.0, 20.0, 20.0)}, "torque_limit_nm"),
        ({"torque_limit_nm": (20.0, math.nan, 20.0, 20.0)}, "not a finite number"),
        ({"power_limit_w": 3300.0}, "power_limit_w 3300 W is out of range; allowed 0 <"),
        ({"rom_min_rad": (-0.2, -0.5, -1.0, 0.0)}, "rom_min_rad[0] -0.2 rad is out of range"),
        ({"rom_max_rad": (1.9, 1.5, 1.0, 2.4)}, "rom_max_rad[3] 2.4 rad is out of range"),
        (
            {"rom_min_rad": (1.0, -0.5, -1.0, 0.0), "rom_max_rad": (1.1, 1.5, 1.0, 2.3)},
            "rom_max_rad[0] - rom_min_rad[0]",
        ),
        ({"soft_wall_margin_rad": 0.0}, "soft_wall_margin_rad 0 rad is out of range"),
        ({"soft_wall_stiffness_nm_per_rad": 200.0}, "<= 170 N m/rad"),
        ({"soft_wall_damping_nm_s_per_rad": -1.0}, "soft_wall_damping_nm_s_per_rad -1"),
        ({"soft_wall_max_torque_nm": 40.0}, "soft_wall_max_torque_nm 40 N m"),
        ({"pot_window_rad": 0.0}, "pot_window_rad 0 rad"),
        ({"heartbeat_timeout_s": 0.0}, "heartbeat_timeout_s 0 s is out of range"),
        ({"heartbeat_timeout_s": -0.1}, "heartbeat_timeout_s -0.1 s"),
        ({"overrun_streak": 0}, "overrun_streak 0 is out of range; allowed 1 <="),
        ({"overrun_streak": 2.5}, "overrun_streak 2.5 is not an integer"),
        ({"jam_window_s": 2.0}, "jam_window_s 2 s is out of range"),
        ({"jam_torque_nm": 50.0}, "jam_torque_nm 50 N m"),
        ({"stuck_ticks": 1}, "stuck_ticks 1 is out of range"),
        ({"stuck_motion_rad": 0.0}, "stuck_motion_rad 0 rad"),
        ({"sensor_range_margin_rad": -1.0}, "sensor_range_margin_rad -1 rad"),
        ({"pressure_max_pa": 1.0e6}, "pressure_max_pa 1e+06 Pa is out of range"),
        ({"pressure_min_pa": 1.0e5}, "pressure_min_pa 100000 Pa is out of range"),
    ],
)
def test_safety_limits_validation(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError) as info:
        replace(SafetyLimits(), **changes)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_safety_limits_defaults_and_device_maximum_are_valid() -> None:
    SafetyLimits().validate()
    lim = SafetyLimits(torque_limit_nm=(MAX_TORQUE_NM,) * 4, power_limit_w=3200.0)
    assert lim.torque_limit_nm == (36.0,) * 4
    assert lim.heartbeat_timeout_s == 0.1 and lim.overrun_streak == 20
    from_list = SafetyLimits(rom_min_rad=list(ROM_MIN_RAD))  # type: ignore[arg-type]
    assert from_list.rom_min_rad == tuple(ROM_MIN_RAD)  # lists (e.g. from JSON) become tuples


def test_set_limits_refuses_an_invalid_object() -> None:
    layer, _ = bring_to(S.IDLE)
    ok, reason = layer.set_limits("loose")  # type: ignore[arg-type]
    assert not ok and "SafetyLimits" in reason


# ------------------------------------------------------------------------------ describe
def test_describe_torque_limit_text() -> None:
    limits = SafetyLimits(torque_limit_nm=(30.0, 30.0, 30.0, 30.0))
    layer, inp = bring_to(S.RUNNING, limits)
    inp.torque_nm[1] = 31.2
    layer.check(inp, 12)
    rec = layer.first_fault
    assert rec is not None
    assert rec.describe() == "torque limit on q2 (shoulder flexion): 31.2 N m > 30.0 N m"
    assert rec.time_s == pytest.approx(0.012)
    assert layer.describe() == ("FAULT: torque limit on q2 (shoulder flexion): 31.2 N m > 30.0 N m")


@pytest.mark.parametrize(
    ("record", "text"),
    [
        (
            FaultRecord(Fault.ROM_LIMIT, 3, "joint angle", 2.4, 2.35619449, 0),
            "range-of-motion stop on q4 (elbow flexion): 2.400 rad (137.5 deg) > max "
            "2.356 rad (135.0 deg)",
        ),
        (
            FaultRecord(Fault.ROM_LIMIT, 0, "joint angle", -0.2, -0.17453293, 0),
            "range-of-motion stop on q1 (shoulder abduction): -0.200 rad (-11.5 deg) < min "
            "-0.175 rad (-10.0 deg)",
        ),
        (
            FaultRecord(Fault.POWER_LIMIT, 0, "joint power", 312.0, 250.0, 0),
            "power limit on q1 (shoulder abduction): 312.0 W > 250.0 W",
        ),
        (
            FaultRecord(Fault.HEARTBEAT_LOST, -1, "heartbeat age", 0.15, 0.1, 0),
            "server heartbeat lost: silent 0.150 s > 0.100 s",
        ),
        (
            FaultRecord(Fault.SENSOR_OUT_OF_RANGE, 0, "chamber A pressure", 9.5e6, 9.0e6, 0),
            "sensor out of range on q1 (shoulder abduction): chamber A pressure 9.50 MPa > "
            "9.00 MPa",
        ),
        (
            FaultRecord(Fault.STUCK_SENSOR, 1, "potentiometer angle", 0.031, 0.02, 0),
            "stuck sensor on q2 (shoulder flexion): potentiometer angle unchanged while motor "
            "encoder angle moved 0.031 rad > 0.020 rad",
        ),
        (
            FaultRecord(Fault.OVERRUN_STREAK, -1, "late ticks", 20.0, 20.0, 0),
            "overrun streak: 20 late ticks in a row (limit 20)",
        ),
    ],
)
def test_describe_texts(record: FaultRecord, text: str) -> None:
    assert record.describe() == text


def test_describe_without_fault() -> None:
    layer, _ = bring_to(S.IDLE)
    assert layer.describe() == "IDLE: no fault"


# ------------------------------------------------------------------------------ black box
def test_black_box_order_after_wrap_around() -> None:
    box = BlackBox(width=3, capacity=5)
    for k in range(12):
        box.push(100 + k, np.array([k, 2.0 * k, -k]))
    ticks, samples = box.snapshot()
    assert ticks.tolist() == [107, 108, 109, 110, 111]
    assert samples[:, 0].tolist() == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert samples[:, 1].tolist() == [14.0, 16.0, 18.0, 20.0, 22.0]
    samples[0, 0] = -1.0  # a copy: the ring is untouched
    assert box.snapshot()[1][0, 0] == 7.0


def test_black_box_before_wrap_and_default_capacity() -> None:
    box = BlackBox(width=2)
    assert box.capacity == 2000 and len(box) == 0
    for k in range(3):
        box.push(k, np.array([k, k]))
    ticks, samples = box.snapshot()
    assert ticks.tolist() == [0, 1, 2] and samples.shape == (3, 2)


# ------------------------------------------------------------------------------ properties
@st.composite
def patient_limits(draw: st.DrawFn) -> SafetyLimits:
    torque = tuple(draw(st.floats(5.0, MAX_TORQUE_NM)) for _ in range(4))
    power = draw(st.floats(20.0, 3200.0))
    lo, hi = [], []
    for j in range(4):
        dmin, dmax = float(ROM_MIN_RAD[j]), float(ROM_MAX_RAD[j])
        span = dmax - dmin
        a = draw(st.floats(0.0, 0.3))
        b = draw(st.floats(0.0, 0.3))
        lo.append(dmin + a * span)
        hi.append(dmax - b * span)
    return SafetyLimits(
        torque_limit_nm=torque, power_limit_w=power, rom_min_rad=tuple(lo), rom_max_rad=tuple(hi)
    )


def safe_sample(inp: SafetyInputs, lim: SafetyLimits, rng: np.random.Generator, k: int) -> None:
    """Fill ``inp`` with a random sample inside every limit and soft margin."""
    lo = np.array(lim.rom_min_rad) + lim.soft_wall_margin_rad
    hi = np.array(lim.rom_max_rad) - lim.soft_wall_margin_rad
    tlim = np.array(lim.torque_limit_nm)
    q = rng.uniform(lo, hi)
    tau = rng.uniform(-0.95, 0.95, 4) * tlim
    qd = rng.uniform(-0.95, 0.95, 4) * np.minimum(lim.power_limit_w / tlim, 20.0)
    motor = q + tau / SPRING_STIFFNESS_NM_PER_RAD
    inp.q_rad[:] = q
    inp.qd_rad_s[:] = qd
    inp.torque_nm[:] = tau
    inp.torque_cmd_nm[:] = tau + rng.uniform(-1.0, 1.0, 4)
    inp.q_ref_rad[:] = q + rng.uniform(-0.9, 0.9, 4) * lim.jam_error_rad
    inp.motor_angle_rad[:] = motor
    inp.pot_angle_rad[:] = motor + rng.uniform(-0.9, 0.9, 4) * lim.pot_window_rad
    inp.pressure_a_pa[:] = rng.uniform(0.0, 8.0e6, 4)
    inp.pressure_b_pa[:] = rng.uniform(0.0, 8.0e6, 4)
    inp.supply_pressure_pa = float(rng.uniform(7.5e6, 8.5e6))
    inp.heartbeat_age_s = float(rng.uniform(0.0, 0.099))
    inp.tick_late = bool(rng.random() < 0.3) and k % 10 != 0
    inp.estop_pressed = False


def running_layer(lim: SafetyLimits, inp: SafetyInputs) -> SafetyLayer:
    layer = SafetyLayer(lim)
    layer.check(inp, 0)
    for kind in ("power_on", "arm", "start"):
        ok, reason = layer.request(kind, 0, program_checked=True)
        assert ok, reason
    return layer


VIOLATIONS = {
    "torque": Fault.TORQUE_LIMIT,
    "power": Fault.POWER_LIMIT,
    "rom_max": Fault.ROM_LIMIT,
    "rom_min": Fault.ROM_LIMIT,
    "pot": Fault.POT_MISMATCH,
    "non_finite": Fault.NON_FINITE_SENSOR,
    "pressure": Fault.SENSOR_OUT_OF_RANGE,
    "angle_sensor": Fault.SENSOR_OUT_OF_RANGE,
    "heartbeat": Fault.HEARTBEAT_LOST,
    "estop": Fault.ESTOP,
}


def violate(
    inp: SafetyInputs, lim: SafetyLimits, kind: str, j: int, delta: float, choice: int
) -> None:
    """Push one value of ``inp`` just past the limit of ``kind`` (by a relative ``delta``)."""
    sign = 1.0 if choice % 2 == 0 else -1.0
    if kind == "torque":
        inp.torque_nm[j] = sign * lim.torque_limit_nm[j] * (1.0 + delta)
    elif kind == "power":
        tau = 0.9 * lim.torque_limit_nm[j]
        inp.torque_nm[j] = sign * tau
        inp.qd_rad_s[j] = lim.power_limit_w * (1.0 + delta) / tau
    elif kind in ("rom_max", "rom_min"):
        q = (
            lim.rom_max_rad[j] + 0.1 * delta
            if kind == "rom_max"
            else lim.rom_min_rad[j] - 0.1 * delta
        )
        for row in (inp.q_rad, inp.motor_angle_rad, inp.pot_angle_rad, inp.q_ref_rad):
            row[j] = q
    elif kind == "pot":
        inp.pot_angle_rad[j] = inp.motor_angle_rad[j] + sign * lim.pot_window_rad * (1.0 + delta)
    elif kind == "non_finite":
        inp.values[choice % 9, j] = (math.nan, math.inf, -math.inf)[choice % 3]
    elif kind == "pressure":
        row = inp.pressure_a_pa if sign > 0 else inp.pressure_b_pa
        row[j] = lim.pressure_max_pa * (1.0 + delta)
    elif kind == "angle_sensor":
        inp.motor_angle_rad[j] = float(ROM_MAX_RAD[j]) + lim.sensor_range_margin_rad * (1.0 + delta)
    elif kind == "heartbeat":
        inp.heartbeat_age_s = lim.heartbeat_timeout_s * (1.0 + delta)
    elif kind == "estop":
        inp.estop_pressed = True


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lim=patient_limits(),
    seed=st.integers(0, 2**32 - 1),
    n_before=st.integers(1, 80),
    kind=st.sampled_from(sorted(VIOLATIONS)),
    joint=st.integers(0, 3),
    delta=st.floats(1e-6, 1.0),
    choice=st.integers(0, 17),
)
def test_every_violation_trips_on_the_first_violating_sample(
    lim: SafetyLimits,
    seed: int,
    n_before: int,
    kind: str,
    joint: int,
    delta: float,
    choice: int,
) -> None:
    rng = np.random.default_rng(seed)
    inp = SafetyInputs()
    safe_sample(inp, lim, rng, 0)
    layer = running_layer(lim, inp)
    for k in range(1, n_before):
        safe_sample(inp, lim, rng, k)
        assert layer.check(inp, k) is S.RUNNING, layer.describe()
    safe_sample(inp, lim, rng, n_before)
    violate(inp, lim, kind, joint, delta, choice)
    state = layer.check(inp, n_before)
    assert state is (S.ESTOP if kind == "estop" else S.FAULT)
    assert VIOLATIONS[kind] in layer.latched
    assert not layer.power_enabled and not layer.actuators_allowed
    assert all(r.tick == n_before for r in layer.faults)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lim=patient_limits(),
    seed=st.integers(0, 2**32 - 1),
    n_ticks=st.integers(50, 600),
    rest_fraction=st.floats(0.0, 0.5),
)
def test_trajectories_inside_limits_never_trip(
    lim: SafetyLimits, seed: int, n_ticks: int, rest_fraction: float
) -> None:
    rng = np.random.default_rng(seed)
    inp = SafetyInputs()
    safe_sample(inp, lim, rng, 0)
    layer = running_layer(lim, inp)
    resting_until = 0
    for k in range(1, n_ticks):
        if k >= resting_until and rng.random() < rest_fraction:
            resting_until = k + int(rng.integers(1, 250))  # the arm rests: samples repeat exactly
            inp.tick_late = False
        if k >= resting_until:
            safe_sample(inp, lim, rng, k)
        assert layer.check(inp, k) is S.RUNNING, layer.describe()
    assert layer.latched == Fault.NONE
    wall = np.zeros(4)
    layer.soft_wall_torque(inp.q_rad, inp.qd_rad_s, wall)
    assert np.all(wall == 0.0)  # the trajectory respected the soft margins


class SafetyMachine(RuleBasedStateMachine):
    """No sequence of requests and samples reaches RUNNING from FAULT/ESTOP without a reset,
    and RUNNING is only ever entered from ARMED."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = SafetyLayer()
        self.inp = healthy()
        self.tick = 0
        self.layer.check(self.inp, 0)
        self.prev = self.layer.state
        self.safe_since_reset = False

    def _after(self, previous: SafetyState) -> None:
        self.tick += 1
        state = self.layer.state
        if state is S.RUNNING:
            assert previous in (S.ARMED, S.RUNNING)
            assert not self.safe_since_reset
        if state in (S.FAULT, S.ESTOP):
            self.safe_since_reset = True
        self.prev = state

    @rule(kind=st.sampled_from(REQUEST_KINDS), checked=st.booleans())
    def request(self, kind: str, checked: bool) -> None:
        previous = self.layer.state
        ok, reason = self.layer.request(kind, self.tick, program_checked=checked)
        assert isinstance(reason, str) and reason
        if not ok:
            assert self.layer.state is previous
            assert previous.name in reason
        if ok and kind == "reset":
            assert self.layer.state is S.OFF
            self.safe_since_reset = False
        if ok and kind == "return_to_range":  # a reset that powers on for the return
            assert previous in (S.OFF, S.FAULT, S.ESTOP) and self.layer.state is S.IDLE
            assert self.layer.returning
            self.safe_since_reset = False
        self._after(previous)

    @rule()
    def advance(self) -> None:
        """The next step towards RUNNING (so that random runs get there often)."""
        nxt = {S.OFF: "power_on", S.IDLE: "arm", S.ARMED: "start", S.RUNNING: "finish"}
        self.request(nxt.get(self.layer.state, "reset"), True)

    @rule(
        fault=st.sampled_from(["none"] * 8 + ["torque", "pot", "heartbeat", "estop", "late", "nan"])
    )
    def sample(self, fault: str) -> None:
        previous = self.layer.state
        inp = healthy()
        if fault == "torque":
            inp.torque_nm[0] = 30.0
        elif fault == "pot":
            inp.pot_angle_rad[1] += 0.1
        elif fault == "heartbeat":
            inp.heartbeat_age_s = 0.5
        elif fault == "estop":
            inp.estop_pressed = True
        elif fault == "late":
            inp.tick_late = True
        elif fault == "nan":
            inp.q_rad[2] = math.nan
        self.inp = inp
        self.layer.check(inp, self.tick)
        self._after(previous)

    @precondition(lambda self: self.layer.state is S.RUNNING)
    @rule()
    def running_is_powered(self) -> None:
        assert self.layer.power_enabled and self.layer.program_may_play

    @invariant()
    def latched_only_in_safe_states(self) -> None:
        safe = self.layer.state in (S.FAULT, S.ESTOP)
        assert (self.layer.latched != Fault.NONE) == safe
        assert self.layer.power_enabled == (self.layer.state in (S.IDLE, S.ARMED, S.RUNNING))


SafetyMachine.TestCase.settings = settings(max_examples=150, stateful_step_count=40, deadline=None)
TestSafetyMachine = SafetyMachine.TestCase
