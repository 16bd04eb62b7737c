"""The station: safety state -> controller mode, program playback, and operator commands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.anthropometry import patient_arm
from controller.commands import CommandKind
from controller.control.model import ExoModel
from controller.control.safety import Fault, SafetyState
from controller.control.station import CHANNEL_INDEX, CHANNELS, LocalProgram, channel_slice
from controller.control.tick import MODEL_BLEND_S, Mode
from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.sim.runner import CommandRefusedError, build_simulation

START = np.deg2rad([20.0, 20.0, -20.0, 60.0])


@pytest.fixture()
def sim():
    return build_simulation(q0_rad=START)


def hold_program(n: int, pose: np.ndarray = START) -> LocalProgram:
    z = np.zeros((n, N_JOINTS))
    return LocalProgram(np.tile(pose, (n, 1)), z, z.copy())


def test_power_on_gives_zero_impedance_and_power_off_turns_the_valves_off(sim):
    st_ = sim.station
    assert st_.safety.state == SafetyState.IDLE
    assert sim.controller.mode == Mode.ZERO_IMPEDANCE
    sim.run(50)
    assert sim.command.power_enable
    # zero impedance asks exactly for the gravity torque of the controller's model
    np.testing.assert_allclose(
        sim.controller.state.tau_ref_nm,
        sim.controller.model.gravity(sim.controller.state.q_rad.copy()),
        atol=1e-9,
    )
    sim.command_or_raise(CommandKind.POWER_OFF)
    log = sim.run(5)
    assert st_.safety.state == SafetyState.OFF
    assert not sim.command.power_enable
    assert np.all(log.valve_v[-1] == 0.0)


def test_a_program_plays_sample_by_sample_then_returns_to_idle_holding(sim):
    n = 300
    ref = np.tile(START, (n, 1))
    ref[:, 3] += np.linspace(0.0, 0.2, n)
    log = sim.run_program(ref, tail_ticks=20)
    st_ = sim.station
    # while running, the logged reference is the program's own sample
    np.testing.assert_allclose(log.ref_q_rad[:n], ref, atol=1e-12)
    idx = log.channel("program_index")
    assert idx[0] == 1 and idx[n - 1] == n
    assert st_.safety.state == SafetyState.IDLE
    assert sim.controller.mode == Mode.HOLD
    assert st_.program_finished == 1
    assert log.safety_state[n // 2] == SafetyState.RUNNING
    assert log.safety_state[-1] == SafetyState.IDLE


def test_position_program_far_from_the_arm_is_refused_at_arm(sim):
    far = START.copy()
    far[1] += 0.3
    sim._programs[7] = hold_program(100, far)
    pattern = r"starts 0\.3\d+ rad from the current pose on q2"
    with pytest.raises(CommandRefusedError, match=pattern):
        sim.command_or_raise(CommandKind.ARM, 7, int(Mode.POSITION))
    assert sim.station.safety.state == SafetyState.IDLE


def test_torque_program_follows_the_arm_with_its_angle_reference(sim):
    n = 200
    tau = np.zeros((n, N_JOINTS))
    tau[:, 3] = 1.5
    log = sim.run_program(np.zeros((n, N_JOINTS)), None, tau, mode=Mode.TORQUE)
    # the angle reference tracks the measured angle (no position error for the jam check)
    np.testing.assert_allclose(log.ref_q_rad[5:n], log.q_rad[5:n], atol=1e-12)
    # torque mode: reference torque + gravity compensation
    tref = log.tau_ref_nm[n - 1]
    g = log.channel("gravity")[n - 1]
    assert tref[3] == pytest.approx(g[3] + 1.5, abs=1e-9)


def test_program_references_are_limited_again_to_rom_and_torque(sim):
    n = 50
    ref = np.tile(START, (n, 1))
    tau = np.zeros((n, N_JOINTS))
    tau[:, 0] = 100.0  # far above the limit: must be clamped, not played
    sim._programs[3] = LocalProgram(ref, np.zeros((n, N_JOINTS)), tau)
    sim.command_or_raise(CommandKind.ARM, 3, int(Mode.POSITION))
    sim.command_or_raise(CommandKind.START)
    sim.run(10)
    assert sim.controller.ref_tau_nm[0] == pytest.approx(MAX_TORQUE_NM)


def test_abort_latches_a_fault_and_reset_goes_to_off(sim):
    sim._programs[1] = hold_program(5000)
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))
    sim.command_or_raise(CommandKind.START)
    sim.run(20)
    sim.command_or_raise(CommandKind.ABORT)
    log = sim.run(3)
    saf = sim.station.safety
    assert saf.state == SafetyState.FAULT
    assert saf.latched & Fault.OPERATOR_ABORT
    assert np.all(log.valve_v[-1] == 0.0) and not sim.command.power_enable
    # only a reset leaves FAULT; START from FAULT is refused
    ok, reason = sim.station.handle(CommandKind.START, np.array([]), sim.tick_index)
    assert not ok and "FAULT" in reason
    sim.command_or_raise(CommandKind.RESET_FAULT)
    assert saf.state == SafetyState.OFF


BAD_COMMANDS = [
    (CommandKind.SET_MODE, [math.nan], "payload[0] is nan"),
    (CommandKind.SET_MODE, [1.0, 2.0], "needs 1 payload values"),
    (CommandKind.SET_MODE, [3.0], "not allowed"),
    (CommandKind.ARM, [1.0], "needs 2 payload values"),
    (CommandKind.ARM, [math.inf, 3.0], "payload[0] is inf"),
    (CommandKind.ARM, [1.0, 7.0], "ARM mode 7 is not allowed"),
    (CommandKind.ARM, [-2.0, 3.0], "program_id -2 is not allowed"),
    (CommandKind.ARM, [99.0, 3.0], "program 99 is not loaded"),
    (CommandKind.POWER_ON, [1.0], "needs 0 payload values"),
    (CommandKind.SET_LIMITS, [20.0] * 12, "needs 13 payload values"),
    (CommandKind.SET_ARM, [75.0, 0.30], "SET_ARM needs 3 payload values"),
    (CommandKind.SET_ARM, [math.nan, 0.30, 0.25], "payload[0] is nan"),
    (CommandKind.SET_ARM, [5.0, 0.30, 0.25], "body_mass_kg 5"),
    (CommandKind.SET_ARM, [75.0, 0.40, 0.25], "0.4"),
    (CommandKind.LOAD_PROGRAM, [], "LOAD_PROGRAM is not used"),
    (99, [], "99 is not a valid CommandKind"),
]


@pytest.mark.parametrize(("kind", "payload", "needle"), BAD_COMMANDS)
def test_bad_commands_are_refused_with_a_reason_and_change_nothing(sim, kind, payload, needle):
    before = sim.station.safety.state
    ok, reason = sim.station.handle(kind, np.array(payload, dtype=float), sim.tick_index)
    assert not ok
    assert needle in reason
    assert sim.station.safety.state == before
    sim.run(5)  # and the tick goes on
    assert sim.station.safety.state == before


def _limits_payload(torque=20.0, power=250.0, lo=None, hi=None):
    lo = ROM_MIN_RAD if lo is None else lo
    hi = ROM_MAX_RAD if hi is None else hi
    return [torque] * 4 + [power] + list(lo) + list(hi)


def test_set_limits_beyond_the_device_is_refused():
    sim = build_simulation(q0_rad=START, power_on=False)
    for payload, needle in [
        (_limits_payload(torque=40.0), "36"),
        (_limits_payload(power=5000.0), "3200"),
        (_limits_payload(lo=ROM_MIN_RAD - 0.2), "rom_min_rad"),
    ]:
        ok, reason = sim.station.handle(CommandKind.SET_LIMITS, np.array(payload), 1)
        assert not ok and needle in reason, reason
    ok, reason = sim.station.handle(CommandKind.SET_LIMITS, np.array(_limits_payload(12.0)), 1)
    assert ok, reason
    assert sim.station.safety.limits.torque_limit_nm == (12.0,) * 4
    np.testing.assert_allclose(sim.controller.torque_limit_nm, 12.0)


def test_set_limits_is_refused_while_running(sim):
    sim._programs[1] = hold_program(2000)
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))
    sim.command_or_raise(CommandKind.START)
    ok, reason = sim.station.handle(CommandKind.SET_LIMITS, np.array(_limits_payload()), 5)
    assert not ok and "RUNNING" in reason


# ---------------------------------------------------------------------- the patient's arm
ARM_75 = (75.0, 0.30, 0.25)


def _arm_gravity(q: np.ndarray, arm=ARM_75) -> np.ndarray:
    mass, upper, fore = arm
    return ExoModel(upper, fore, load=patient_arm(mass, upper, fore)).gravity(q)


def test_set_arm_unpowered_gives_the_controller_the_patients_arm_at_once():
    sim = build_simulation(q0_rad=START, power_on=False)
    assert sim.station.arm is None and sim.controller.model.load is None
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(ARM_75), 1)
    assert ok, reason
    assert reason == "arm model 75 kg, upper arm 0.300 m, forearm 0.250 m"
    assert sim.station.arm == ARM_75
    assert sim.controller.model.load is not None
    assert sim.controller.model_blend_left_s == 0.0
    np.testing.assert_allclose(sim.controller.model.gravity(START), _arm_gravity(START))
    # The same arm again changes nothing; body mass 0 takes the arm off again.
    model = sim.controller.model
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(ARM_75), 2)
    assert ok and "unchanged" in reason and sim.controller.model is model
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array([0.0, 0.30, 0.22]), 3)
    assert ok and reason.startswith("arm model no arm"), reason
    assert sim.station.arm is None and sim.controller.model.load is None


def test_a_refused_arm_leaves_the_model_in_use():
    sim = build_simulation(q0_rad=START, power_on=False)
    sim.command_or_raise(CommandKind.SET_ARM, *ARM_75)
    model = sim.controller.model
    for payload, needle in [
        ([300.0, 0.30, 0.25], "body_mass_kg 300"),
        ([75.0, 0.30, 0.30], "forearm"),
        ([-1.0, 0.30, 0.25], "body_mass_kg -1"),
    ]:
        ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(payload), 4)
        assert not ok and needle in reason and "body_mass_kg 0 means no arm" in reason, reason
        assert sim.controller.model is model and sim.station.arm == ARM_75


def test_set_arm_while_powered_blends_the_compensation_in_and_holds_arm_back():
    sim = build_simulation(q0_rad=START)
    sim.station.on_model_change = sim.backend.attach_arm  # the arm is strapped in
    assert sim.station.safety.state == SafetyState.IDLE
    sim.run(50)
    g_exo = sim.controller.model.gravity
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(ARM_75), sim.tick_index)
    assert ok and f"blending in over {MODEL_BLEND_S:g} s" in reason, reason
    sim._programs[1] = hold_program(100)
    half = round(MODEL_BLEND_S / DT_S / 2)
    log = sim.run(half)
    q = log.q_rad[-1]
    g = log.samples[-1, channel_slice("gravity")]
    expected = g_exo(q) + 0.5 * (_arm_gravity(q) - g_exo(q))
    np.testing.assert_allclose(g, expected, atol=1e-6)
    assert abs(g[1] - g_exo(q)[1]) > 1.0  # the arm is heavy enough for this to show
    ok, reason = sim.station.handle(CommandKind.ARM, np.array([1.0, 3.0]), sim.tick_index)
    assert not ok and "still blending in" in reason, reason
    # nor can the arm change again before the blend is over (the same arm is no change)
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array([90.0, 0.30, 0.25]), 1)
    assert not ok and "the last arm model is still blending in" in reason, reason
    assert sim.station.arm == ARM_75
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(ARM_75), sim.tick_index)
    assert ok and "unchanged" in reason, reason
    log = sim.run(half)
    assert sim.station.safety.state == SafetyState.IDLE, sim.station.safety.describe()
    q = log.q_rad[-1]
    np.testing.assert_allclose(
        log.samples[-1, channel_slice("gravity")], _arm_gravity(q), atol=1e-9
    )
    # No tick of the blend stepped the compensation by more than a ramp's share.
    g_all = np.concatenate([log.samples[:, channel_slice("gravity")]])
    assert float(np.abs(np.diff(g_all, axis=0)).max()) < 0.05
    assert sim.controller.model_blend_left_s == 0.0
    sim._programs[1] = hold_program(100, log.q_rad[-1])
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))


def test_set_arm_is_refused_while_a_program_runs(sim):
    sim._programs[1] = hold_program(2000)
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))
    ok, reason = sim.station.handle(CommandKind.SET_ARM, np.array(ARM_75), 5)
    assert not ok and reason == "SET_ARM refused in ARMED: allowed in OFF or IDLE"
    assert sim.station.arm is None


def test_the_simulated_plant_carries_the_arm_set_arm_gives():
    sim = build_simulation(q0_rad=START, power_on=False)
    sim.station.on_model_change = sim.backend.attach_arm
    sim.command_or_raise(CommandKind.SET_ARM, *ARM_75)
    assert sim.backend.model is not sim.controller.model  # a copy, never shared
    assert sim.backend.model.load == sim.controller.model.load
    # Unpowered, the locked motors' springs carry the arm's weight where it hangs ...
    log = sim.run(200)
    g = _arm_gravity(log.q_rad[-1])
    np.testing.assert_allclose(log.tau_meas_nm[-200:].mean(axis=0), g, rtol=0.03, atol=0.3)
    assert abs(g[1]) > 5.0
    # ... and powering on does not jolt it (the loop starts on the held torque).
    sim.command_or_raise(CommandKind.POWER_ON)
    log = sim.run(1000)
    assert float(np.abs(log.q_rad - log.q_rad[0]).max()) < 0.01


@settings(max_examples=60, deadline=None)
@given(
    kind=st.integers(min_value=-5, max_value=20),
    payload=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=20
    ),
)
def test_no_command_ever_raises(kind, payload):
    sim = _shared_sim()
    ok, reason = sim.station.handle(kind, np.array(payload, dtype=float), sim.tick_index)
    assert isinstance(ok, bool) and isinstance(reason, str) and reason
    sim.step()  # the tick survives whatever was accepted


_SIM = None


def _shared_sim():
    global _SIM
    if _SIM is None:
        _SIM = build_simulation(q0_rad=START)
    return _SIM


def test_telemetry_sample_holds_the_tick_in_place(sim):
    sim.run(10)
    s = sim.station.sample
    st_ = sim.controller.state
    np.testing.assert_array_equal(s[channel_slice("q")], st_.q_rad)
    np.testing.assert_array_equal(s[channel_slice("valve")], st_.valve_v)
    np.testing.assert_array_equal(
        s[channel_slice("motor_angle")], sim.station.frame.motor_angle_rad
    )
    assert s[CHANNEL_INDEX["safety_state"]] == SafetyState.IDLE
    assert len({name for name, _ in CHANNELS}) == len(CHANNELS)
    # UTC wall time of the sample is recent
    import time

    assert abs(s[CHANNEL_INDEX["utc_s"]] - time.time()) < 60.0


def test_black_box_keeps_the_last_two_seconds_before_a_trip(sim):
    sim._programs[1] = hold_program(5000)
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))
    sim.command_or_raise(CommandKind.START)
    sim.run(2500)
    trip_tick = sim.tick_index
    sim.command_or_raise(CommandKind.ABORT)
    sim.run(500)  # after the trip the box stays frozen
    ticks, samples = sim.station.black_box.snapshot()
    assert ticks.size == round(2.0 / DT_S)
    assert ticks[-1] <= trip_tick + 1
    assert np.all(np.diff(ticks) == 1)
    assert np.all(samples[:, CHANNEL_INDEX["safety_state"]][:-1] == SafetyState.RUNNING)


# ----------------------------------------------------------------------- return to range
def test_return_to_range_brings_a_crept_arm_back_slowly_and_holds_it_inside():
    from controller.control.safety import SafetyLimits
    from controller.control.station import RETURN_SPEED_RAD_S

    lo = np.deg2rad([-5.0, -20.0, -45.0, 10.0])
    patient = SafetyLimits(torque_limit_nm=(20.0,) * 4, power_limit_w=250.0, rom_min_rad=tuple(lo))
    q0 = START.copy()
    q0[0] = np.deg2rad(-7.0)  # the shoulder sank 2 degrees below the patient's minimum
    sim = build_simulation(q0_rad=q0, limits=patient, power_on=False)
    ok, reason = sim.station.handle(CommandKind.POWER_ON, np.array([]), sim.tick_index)
    assert not ok and "return_to_range" in reason
    reason = sim.command_or_raise(CommandKind.RETURN_TO_RANGE)
    assert "q1 (shoulder abduction) from -7.0 deg" in reason
    assert sim.station.safety.state == SafetyState.IDLE and sim.controller.mode == Mode.POSITION
    log = sim.run(4000)
    saf = sim.station.safety
    assert saf.state == SafetyState.IDLE and saf.latched == Fault.NONE, saf.describe()
    assert not saf.returning and not sim.station.returning
    assert sim.controller.mode == Mode.HOLD
    q1 = log.q_rad[:, 0]
    # back inside, near the soft wall's inner edge (limit + margin; the hold's impedance leaves
    # some of the arm's weight as an error), and it stays there
    margin = patient.soft_wall_margin_rad
    assert lo[0] + 0.5 * margin <= q1[-1] <= lo[0] + margin + 0.01
    back = int(np.argmax(q1 >= lo[0]))
    assert 0 < back < 1500
    assert np.all(q1[back:] >= lo[0])
    # slowly: the reference never moves faster than the return speed
    assert np.max(np.abs(np.diff(log.ref_q_rad[:, 0]))) <= RETURN_SPEED_RAD_S * DT_S + 1e-12
    assert np.max(np.abs(log.qd_rad_s[:, 0])) < 3 * RETURN_SPEED_RAD_S
    # the other joints were held where they were
    assert np.max(np.abs(log.q_rad[:, 1:] - q0[1:])) < 0.01
    # and trials may follow
    sim._programs[1] = hold_program(100, pose=sim.controller.state.q_rad.copy())
    sim.command_or_raise(CommandKind.ARM, 1, int(Mode.POSITION))
