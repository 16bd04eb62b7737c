"""Tests of the simulated hydraulic series-elastic motors (controller.sim.hydraulics).

Each test drives :class:`HydraulicMotors` tick by tick and checks one physical property of the
plant: the spring law, the hose transport delay, valve saturation, the square-root orifice law,
no flow without power, and stick-slip of the motor.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from controller import device
from controller.device import DT_S, N_JOINTS
from controller.sim.hydraulics import HydraulicMotors, HydraulicParams, second_order_zoh

ZERO = np.zeros(N_JOINTS)


# The valve alone: no DAC steps and a supply that holds its pressure, so that flows and spool
# positions can be compared with the valve's own laws to the last digits.
VALVE_ONLY = HydraulicParams(dac_lsb_v=0.0)


def _hold_spool(motors: HydraulicMotors, opening: np.ndarray) -> np.ndarray:
    """Put the spool at rest at ``opening`` and return the command (V) that keeps it there
    (also what the DAQ's output latch holds from the tick before)."""
    motors.spool[:] = opening
    motors.spool_rate[:] = 0.0
    command = opening * motors.p.valve_full_scale_v
    motors.dac_output_v[:] = command
    return command


def _ramp_joint_and_hold(
    motors: HydraulicMotors, q_final: np.ndarray, ramp_ticks: int, hold_ticks: int
) -> np.ndarray:
    """Move the link side of the springs to ``q_final`` (valve closed), then hold it.

    The link moves at constant speed (its velocity is passed to the plant, as the simulator
    does), so the spring passes a torque ``K_s (theta_m - q)`` to the motor. Returns the motor
    angles of every tick, shape (ramp_ticks + hold_ticks, 4).
    """
    angles = np.empty((ramp_ticks + hold_ticks, N_JOINTS))
    speed = q_final / (ramp_ticks * DT_S)
    for i in range(ramp_ticks):
        motors.step(ZERO, q_final * (i + 1) / ramp_ticks, speed)
        angles[i] = motors.motor_angle_rad
    for i in range(hold_ticks):
        motors.step(ZERO, q_final, ZERO)
        angles[ramp_ticks + i] = motors.motor_angle_rad
    return angles


# ------------------------------------------------------------------------------ spring law


def test_second_order_zoh_has_unit_static_gain() -> None:
    a, b = second_order_zoh(300.0, 0.7, DT_S)
    x = np.zeros(2)
    for _ in range(2000):
        x = a @ x + b * 1.0
    assert x[0] == pytest.approx(1.0, abs=1e-9)
    assert x[1] == pytest.approx(0.0, abs=1e-6)


def test_spring_torque_is_stiffness_times_deflection_while_the_link_moves() -> None:
    motors = HydraulicMotors()
    amplitude = np.array([0.10, -0.20, 0.30, 0.05])
    for k in range(300):
        t = k * DT_S
        q = amplitude * math.sin(2 * math.pi * 3.0 * t)
        qd = amplitude * 2 * math.pi * 3.0 * math.cos(2 * math.pi * 3.0 * t)
        cmd = 0.2 * math.sin(2 * math.pi * 7.0 * t) * np.array([1.0, -1.0, 0.7, 0.4])
        tau = motors.step(cmd, q, qd)
        expected = device.SPRING_STIFFNESS_NM_PER_RAD * (motors.motor_angle_rad - q)
        np.testing.assert_allclose(tau, expected, rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(tau) > 0.1)


def test_steady_spring_torque_is_stiffness_times_deflection() -> None:
    # Without leakage a closed valve holds the oil, so the torque settles to a steady value.
    motors = HydraulicMotors(HydraulicParams(leakage_m3_s_per_pa=0.0))
    q_link = np.array([0.10, -0.20, 0.30, 0.05])
    motors.reset(q_link)
    # wind the springs up with the valve open, then close it and let everything settle
    for k in range(100):
        cmd = 0.05 * math.sin(2 * math.pi * 5.0 * k * DT_S) * np.array([1.0, -1.0, 0.7, 0.4])
        motors.step(cmd, q_link, ZERO)
    history = np.array([motors.step(ZERO, q_link, ZERO).copy() for _ in range(400)])
    last = history[-100:]
    np.testing.assert_allclose(last, np.broadcast_to(last[-1], last.shape), rtol=0, atol=1e-12)
    deflection = motors.motor_angle_rad - q_link
    expected = device.SPRING_STIFFNESS_NM_PER_RAD * deflection
    np.testing.assert_allclose(last[-1], expected, rtol=1e-12, atol=1e-12)
    # the springs really carry a torque (the test is not 0 == 0) ...
    assert np.all(np.abs(last[-1]) > 0.5)
    # ... which the oil pressure balances, up to the motor's breakaway friction
    oil_torque = motors.p.displacement_m3_per_rad * motors.load_pressure_pa
    assert np.all(np.abs(oil_torque - last[-1]) <= motors.p.breakaway_friction_nm)


# ------------------------------------------------------------------------------ hose delay


@pytest.mark.parametrize("hose_delay_s", [0.001, 0.004, 0.012])
def test_hose_transport_delay_is_measured_from_a_valve_step(hose_delay_s: float) -> None:
    motors = HydraulicMotors(HydraulicParams(hose_delay_s=hose_delay_s))
    n = 60
    valve_flow = np.empty(n)
    motor_flow = np.empty(n)
    for i in range(n):
        motors.step(np.full(N_JOINTS, 0.3), ZERO, ZERO)
        valve_flow[i] = motors.valve_flow_m3_s[0]
        motor_flow[i] = motors.hose_flow[0]
    threshold = 0.01 * float(np.max(np.abs(valve_flow)))
    first_valve = int(np.argmax(np.abs(valve_flow) > threshold))
    first_motor = int(np.argmax(np.abs(motor_flow) > threshold))
    assert abs(valve_flow[first_valve]) > threshold  # the valve responded at all
    measured_s = (first_motor - first_valve) * DT_S
    assert measured_s == pytest.approx(hose_delay_s, abs=DT_S)


# ------------------------------------------------------------------------------- the valve


def test_valve_flow_is_bounded_at_full_stroke_and_full_scale_voltage() -> None:
    p = VALVE_ONLY

    def run(command_v: float) -> tuple[np.ndarray, np.ndarray]:
        motors = HydraulicMotors(p, shared_supply=False)
        flows = np.empty((50, N_JOINTS))
        spools = np.empty((50, N_JOINTS))
        for i in range(50):
            motors.load_pressure_pa[:] = 0.0  # full supply pressure across the valve
            motors.step(np.full(N_JOINTS, command_v), ZERO, ZERO)
            flows[i] = motors.valve_flow_m3_s
            spools[i] = motors.spool
        return flows, spools

    full_flow, full_spool = run(p.valve_full_scale_v)
    assert np.max(np.abs(full_spool)) <= 1.0
    assert np.max(full_flow) <= p.valve_max_flow_m3_s * (1 + 1e-12)
    # at full stroke the valve delivers exactly its rated flow
    np.testing.assert_allclose(full_flow[-1], p.valve_max_flow_m3_s, rtol=1e-9)
    # half the voltage gives about half the flow: the bound is not reached below full scale
    half_flow, _ = run(0.5 * p.valve_full_scale_v)
    np.testing.assert_allclose(half_flow[-1], 0.5 * p.valve_max_flow_m3_s, rtol=1e-3)
    # beyond the full-scale voltage nothing changes, in either direction
    for factor in (1.5, 7.0):
        flow, spool = run(factor * p.valve_full_scale_v)
        np.testing.assert_array_equal(flow, full_flow)
        np.testing.assert_array_equal(spool, full_spool)
    neg_flow, _ = run(-p.valve_full_scale_v)
    np.testing.assert_array_equal(run(-3.0 * p.valve_full_scale_v)[0], neg_flow)
    np.testing.assert_allclose(neg_flow[-1], -p.valve_max_flow_m3_s, rtol=1e-9)


@pytest.mark.parametrize("opening", [0.5, -0.5, 0.9])
def test_valve_flow_follows_the_square_root_of_the_pressure_drop(opening: float) -> None:
    p = VALVE_ONLY
    ps = p.supply_pressure_pa
    motors = HydraulicMotors(p, shared_supply=False)
    cmd = _hold_spool(motors, np.full(N_JOINTS, opening))
    load = np.array([0.0, 0.25, 0.5, 0.75]) * ps * math.copysign(1.0, opening)
    motors.load_pressure_pa[:] = load
    motors.step(cmd, ZERO, ZERO)
    flow = motors.valve_flow_m3_s.copy()
    np.testing.assert_allclose(motors.spool, opening, rtol=1e-12)
    # the drop across the metering edge: supply minus load pressure in the flow direction
    drop = ps - np.abs(load)
    expected = p.valve_max_flow_m3_s * opening * np.sqrt(drop / ps)
    np.testing.assert_allclose(flow, expected, rtol=1e-9)
    # compared two by two: the flow ratio is the square root of the drop ratio, not linear
    assert flow[3] / flow[0] == pytest.approx(0.5, rel=1e-9)
    assert flow[2] / flow[1] == pytest.approx(math.sqrt(0.5 / 0.75), rel=1e-9)


def test_no_flow_and_no_motion_with_power_off() -> None:
    motors = HydraulicMotors()
    motors.powered = False
    theta0 = motors.motor_angle_rad.copy()
    for _ in range(200):
        motors.step(np.array([1.0, -1.0, 5.0, -5.0]), ZERO, ZERO)
        assert np.all(motors.valve_flow_m3_s == 0.0)
        assert np.all(motors.hose_flow == 0.0)
    np.testing.assert_array_equal(motors.motor_angle_rad, theta0)
    np.testing.assert_array_equal(motors.spring_torque_nm, ZERO)
    # the pump keeps its pressure; with no load both chambers sit at half of it
    pa, pb = motors.chamber_pressures_pa
    np.testing.assert_allclose(pa, 0.5 * motors.supply_pressure_pa)
    np.testing.assert_allclose(pb, 0.5 * motors.supply_pressure_pa)
    # the same commands with power on do make the oil flow
    motors.powered = True
    motors.step(np.array([1.0, -1.0, 5.0, -5.0]), ZERO, ZERO)
    assert np.all(np.abs(motors.valve_flow_m3_s) > 1e-6)


# ------------------------------------------------------------------------------ stick-slip


@pytest.mark.parametrize("torque_factor", [0.5, 0.9])
def test_torque_below_breakaway_does_not_move_the_motor(torque_factor: float) -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p)
    ks = motors.k_spring
    torque = torque_factor * p.breakaway_friction_nm
    angles = _ramp_joint_and_hold(motors, -torque / ks, ramp_ticks=100, hold_ticks=300)
    np.testing.assert_array_equal(angles, 0.0)
    # the spring keeps pressing on the motor with the constant torque
    np.testing.assert_allclose(motors.spring_torque_nm, torque, rtol=1e-12)


@pytest.mark.parametrize("torque_factor", [2.0, 5.0])
def test_torque_above_breakaway_moves_the_motor(torque_factor: float) -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p)
    ks = motors.k_spring
    torque = torque_factor * p.breakaway_friction_nm
    q_final = -torque / ks
    angles = _ramp_joint_and_hold(motors, q_final, ramp_ticks=100, hold_ticks=300)
    # the motor gives way in the direction the spring pushes it, by a good part of the motion
    assert np.all(angles[-1] < 0.0)
    assert np.all(np.abs(angles[-1]) > 0.1 * np.abs(q_final))
    # and the torque it lets through stays above the breakaway level
    assert np.all(motors.spring_torque_nm > p.breakaway_friction_nm)
    assert np.all(motors.spring_torque_nm < torque)


def test_breakaway_level_is_the_parameter() -> None:
    # 2 N m moves the motor with the default 1 N m breakaway, not with a 3 N m one
    strong = HydraulicParams(breakaway_friction_nm=3.0, coulomb_friction_nm=2.5)
    motors = HydraulicMotors(strong)
    angles = _ramp_joint_and_hold(motors, -2.0 / motors.k_spring, ramp_ticks=100, hold_ticks=100)
    np.testing.assert_array_equal(angles, 0.0)


@pytest.mark.parametrize(
    "params",
    [
        HydraulicParams(),
        HydraulicParams(valve_null_bias=0.02, valve_hysteresis=0.03, daq_output_delay_ticks=0),
    ],
    ids=["defaults", "bias-hysteresis-no-latch"],
)
def test_the_compiled_step_equals_the_python_reference_bit_for_bit(
    params: HydraulicParams,
) -> None:
    """_motor_kernel (numba) and _step_python do the same arithmetic: identical states over
    saturating commands, stick-slip, power cuts and a supply pressure change."""
    a, b = HydraulicMotors(params), HydraulicMotors(params)
    rng = np.random.default_rng(3)
    q, qd = np.zeros(4), np.zeros(4)
    for i in range(6000):
        v = rng.standard_normal(4) * (3.0 if i % 1500 < 700 else 0.05)
        if i == 2000:
            a.powered = b.powered = False
        if i == 3000:
            a.powered = b.powered = True
            a.set_supply_pressure(5e6)
            b.set_supply_pressure(5e6)
        ta = a.step(v, q, qd).copy()
        tb = b._step_python(v, q, qd).copy()
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(a._state, b._state)
        assert a.spring_torque_list == b.spring_torque_list
        q = q + 1e-3 * qd
        qd = 0.95 * qd + 0.02 * ta
    assert np.abs(a.motor_velocity_rad_s).max() > 0 or np.abs(a.spring_torque_nm).max() > 1.0


# ----------------------------------------------------------------- the shared supply


def _run_free(motors: HydraulicMotors, command_v: np.ndarray, ticks: int) -> np.ndarray:
    """Drive the motors with the links following them (springs relaxed, so the oil flows
    through the motors instead of winding the springs up); return the supply pressure of
    every tick (Pa)."""
    ps = np.empty(ticks)
    for i in range(ticks):
        motors.step(command_v, motors.motor_angle_rad.copy(), motors.motor_velocity_rad_s.copy())
        ps[i] = motors.supply_pressure_pa
    return ps


@pytest.mark.parametrize("n_open", [2, 3, 4])
def test_the_supply_sags_until_the_valves_draw_what_the_pump_delivers(n_open: int) -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p)
    command = np.zeros(N_JOINTS)
    command[:n_open] = 2.0 * p.valve_full_scale_v  # full stroke
    ps = _run_free(motors, command, 400)
    # each open valve alone would draw 5.5e-4 m^3/s, more than half the pump's 8.0e-4
    assert n_open * p.valve_max_flow_m3_s > p.pump_flow_m3_s
    assert ps[-1] < 0.8 * p.supply_pressure_pa
    # steady: the last 50 ticks agree to 0.1 %, and the draw equals the pump's flow
    np.testing.assert_allclose(ps[-50:], ps[-1], rtol=1e-3)
    assert motors.supply_draw_m3_s == pytest.approx(p.pump_flow_m3_s, rel=1e-3)
    flows = motors.valve_flow_m3_s
    np.testing.assert_allclose(flows[n_open:], 0.0)
    # each open valve's flow is its orifice law at the sagged pressure
    kv = p.valve_max_flow_m3_s / math.sqrt(p.supply_pressure_pa)
    drop = motors.supply_pressure_pa - motors.load_pressure_pa[:n_open]
    np.testing.assert_allclose(flows[:n_open], kv * np.sqrt(drop), rtol=1e-9)


def test_one_valve_at_full_stroke_does_not_sag_the_supply() -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p)
    command = np.array([2.0 * p.valve_full_scale_v, 0.0, 0.0, 0.0])
    ps = _run_free(motors, command, 300)
    assert motors.valve_flow_m3_s[0] > 0.8 * p.valve_max_flow_m3_s  # it does draw
    np.testing.assert_array_equal(ps, p.supply_pressure_pa)


def test_without_a_shared_supply_every_valve_keeps_the_full_pressure() -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p, shared_supply=False)
    ps = _run_free(motors, np.full(N_JOINTS, 2.0 * p.valve_full_scale_v), 300)
    np.testing.assert_array_equal(ps, p.supply_pressure_pa)
    assert motors.supply_draw_m3_s > 2.0 * p.pump_flow_m3_s


def test_the_low_setting_drops_at_once_and_the_pump_builds_the_high_one_again() -> None:
    motors = HydraulicMotors()
    motors.set_supply_pressure(device.SUPPLY_PRESSURE_LOW_PA)
    assert motors.supply_pressure_pa == device.SUPPLY_PRESSURE_LOW_PA
    ps = _run_free(motors, ZERO, 5)
    np.testing.assert_array_equal(ps, device.SUPPLY_PRESSURE_LOW_PA)  # the relief holds it
    motors.set_supply_pressure(device.SUPPLY_PRESSURE_HIGH_PA)
    ps = _run_free(motors, ZERO, 20)
    # the pump's 8.0e-4 m^3/s fills the line's 1e-12 m^3/Pa at 0.8 MPa per tick
    rise = motors.p.pump_flow_m3_s * DT_S / motors.p.supply_compliance_m3_per_pa
    assert ps[0] == pytest.approx(device.SUPPLY_PRESSURE_LOW_PA + rise, rel=1e-9)
    assert ps[1] > ps[0]
    assert ps[-1] == device.SUPPLY_PRESSURE_HIGH_PA


# ------------------------------------------------------------- the DAQ's analog outputs


def test_the_dac_quantises_and_limits_the_valve_command() -> None:
    p = HydraulicParams()
    motors = HydraulicMotors(p)
    commands = np.array([0.1234567, -0.0001, 12.0, -30.0])
    motors.step(commands, ZERO, ZERO)
    lsb = 20.0 / 65536.0  # 16 bits over +/-10 V
    expected = np.array([round(0.1234567 / lsb) * lsb, 0.0, 10.0, -10.0])
    np.testing.assert_allclose(motors.dac_output_v, expected, rtol=0, atol=1e-15)
    assert motors.dac_output_v[0] != commands[0]


@pytest.mark.parametrize("delay_ticks", [0, 1])
def test_a_command_reaches_the_spool_after_the_daq_latch(delay_ticks: int) -> None:
    motors = HydraulicMotors(HydraulicParams(daq_output_delay_ticks=delay_ticks))
    spools = []
    for _ in range(3):
        motors.step(np.full(N_JOINTS, 0.5), ZERO, ZERO)
        spools.append(float(motors.spool[0]))
    moved = [abs(s) > 1e-6 for s in spools]
    assert moved.index(True) == delay_ticks


def test_a_daq_delay_other_than_0_or_1_tick_is_refused() -> None:
    with pytest.raises(ValueError, match=r"daq_output_delay_ticks 2: allowed are 0"):
        HydraulicMotors(HydraulicParams(daq_output_delay_ticks=2))


# ------------------------------------------------- the valve's rate limit, bias, hysteresis


def _spool_after(motors: HydraulicMotors, commands_v: list[float]) -> list[float]:
    """Joint 1's spool position after each of ``commands_v`` (the same on every joint)."""
    out = []
    for v in commands_v:
        motors.step(np.full(N_JOINTS, v), ZERO, ZERO)
        out.append(float(motors.spool[0]))
    return out


def test_the_spool_moves_no_faster_than_its_rate_limit() -> None:
    limited = HydraulicParams(valve_max_spool_rate_per_s=500.0, daq_output_delay_ticks=0)
    free = HydraulicParams(valve_max_spool_rate_per_s=0.0, daq_output_delay_ticks=0)
    full = [2.0 * limited.valve_full_scale_v] * 10
    x_lim = np.array(_spool_after(HydraulicMotors(limited, shared_supply=False), full))
    x_free = np.array(_spool_after(HydraulicMotors(free, shared_supply=False), full))
    steps = np.diff(np.concatenate([[0.0], x_lim]))
    assert steps.max() <= 500.0 * DT_S + 1e-12
    assert steps[0] == pytest.approx(0.5)  # the limit binds on a full-stroke step
    assert x_free[0] > 0.5  # the 300 Hz spool alone is faster
    assert x_lim[-1] == pytest.approx(1.0, abs=0.01)  # and still gets to full stroke


def test_the_default_rate_limit_leaves_a_small_step_to_the_spools_dynamics() -> None:
    p = HydraulicParams(daq_output_delay_ticks=0)
    assert p.valve_max_spool_rate_per_s == 800.0
    small = [0.1 * p.valve_full_scale_v] * 5
    x_def = _spool_after(HydraulicMotors(p, shared_supply=False), small)
    x_free = _spool_after(
        HydraulicMotors(HydraulicParams(valve_max_spool_rate_per_s=0.0, daq_output_delay_ticks=0)),
        small,
    )
    np.testing.assert_array_equal(x_def, x_free)


def test_the_null_bias_opens_the_valve_at_zero_command_only_while_powered() -> None:
    p = HydraulicParams(valve_null_bias=0.02, dac_lsb_v=0.0)
    motors = HydraulicMotors(p, shared_supply=False)
    x = _spool_after(motors, [0.0] * 50)
    assert x[-1] == pytest.approx(0.02, rel=1e-6)
    assert motors.valve_flow_m3_s[0] > 0.0  # oil flows with no command
    motors.powered = False
    x = _spool_after(motors, [0.0] * 50)
    assert abs(x[-1]) < 1e-9
    assert np.abs(motors.valve_flow_m3_s).max() < 1e-12  # the spring-centred spool


def test_hysteresis_puts_the_spool_behind_the_command_by_half_the_width() -> None:
    width = 0.04
    p = HydraulicParams(valve_hysteresis=width, dac_lsb_v=0.0, daq_output_delay_ticks=0)
    fs = p.valve_full_scale_v
    motors = HydraulicMotors(p, shared_supply=False)
    # slow up to 30 % of stroke and down to -30 %, reading the spool at +/-10 % both ways
    up = list(np.linspace(0.0, 0.3, 600) * fs)
    down = list(np.linspace(0.3, -0.3, 1200) * fs)
    x_up = _spool_after(motors, up)
    x_down = _spool_after(motors, down)
    at_up = x_up[int(np.argmin(np.abs(np.array(up) - 0.1 * fs)))]
    at_down = x_down[int(np.argmin(np.abs(np.array(down) - 0.1 * fs)))]
    assert at_up == pytest.approx(0.1 - width / 2, abs=2e-3)
    assert at_down == pytest.approx(0.1 + width / 2, abs=2e-3)
    # a command reversal smaller than the play leaves the spool where it is
    held = _spool_after(motors, [float(down[-1]) + 0.4 * width * fs] * 100)
    assert held[-1] == pytest.approx(-0.3 + width / 2, abs=1e-6)
    motors.powered = False
    _spool_after(motors, [0.0] * 5)
    np.testing.assert_array_equal(motors.valve_hysteresis_out, 0.0)


# ------------------------------------------------------ the hose as a transmission line


def _line(diameter_m: float = 0.008, **kw: object) -> HydraulicParams:
    return HydraulicParams(
        hose_model="line", hose_inner_diameter_m=diameter_m, daq_output_delay_ticks=0, **kw
    )


@pytest.mark.parametrize("diameter_m", [0.006, 0.010])
def test_a_valve_step_reaches_the_motor_after_the_hose_wave_travel_time(
    diameter_m: float,
) -> None:
    p = _line(diameter_m)
    beta = HydraulicMotors.equivalent_bulk_modulus_pa(p)
    travel_s = p.hose_length_m / math.sqrt(beta / p.oil_density_kg_m3)
    motors = HydraulicMotors(p, shared_supply=False)
    valve, motor = [], []
    for _ in range(30):
        motors.step(np.full(N_JOINTS, 0.3), ZERO, ZERO)
        valve.append(motors.valve_flow_m3_s[0])
        motor.append(motors.hose_flow[0])
    half = 0.5 * valve[-1]
    first_valve = next(i for i, q in enumerate(valve) if q > half)
    first_motor = next(i for i, q in enumerate(motor) if q > half)
    assert (first_motor - first_valve) * DT_S == pytest.approx(travel_s, abs=1.5 * DT_S)
    # the lumped model's compliance, spread along the hose: the 6 mm hose's round trip is the
    # paper's "approximately 12 ms" (docs/plant.md)
    if diameter_m == 0.006:
        assert 2 * travel_s == pytest.approx(0.012, abs=0.0005)


def test_the_line_holds_the_lumped_models_compliance() -> None:
    p = _line(0.008)
    beta = HydraulicMotors.equivalent_bulk_modulus_pa(p)
    area = math.pi * 0.008**2 / 4
    line_c = area * p.hose_length_m / (2 * beta) + p.motor_chamber_compliance_m3_per_pa
    assert line_c == pytest.approx(p.chamber_compliance_m3_per_pa, rel=1e-12)
    assert 0.3e9 < beta < 1.5e9  # a compliant hose's, under oil's 1.4-1.8 GPa


def test_steady_flow_drops_the_pressure_along_the_line_by_its_laminar_resistance() -> None:
    # The motor held by its friction; the oil flows on through a wide cross-port leak.
    p = _line(0.010, leakage_m3_s_per_pa=1e-10, breakaway_friction_nm=1e9, coulomb_friction_nm=1e9)
    motors = HydraulicMotors(p, shared_supply=False)
    command = np.full(N_JOINTS, 0.2 * p.valve_full_scale_v)
    for _ in range(600):
        motors.step(command, ZERO, ZERO)
    flow = motors.hose_flow[0]
    assert flow > 0.1 * p.valve_max_flow_m3_s
    assert motors.valve_flow_m3_s[0] == pytest.approx(flow, rel=1e-6)  # steady
    assert flow == pytest.approx(p.leakage_m3_s_per_pa * motors.load_pressure_pa[0], rel=1e-6)
    r_total = 2 * 128 * p.oil_viscosity_pa_s * p.hose_length_m / (math.pi * 0.010**4)
    drops = np.diff(np.append(motors.line_pressures_pa[:, 0], motors.load_pressure_pa[0]))
    # every segment drops its share of the laminar resistance times the flow
    np.testing.assert_allclose(-drops, r_total / p.hose_segments * flow, rtol=1e-6)


def test_the_line_settles_to_one_pressure_and_the_spring_law_holds() -> None:
    p = _line(0.008, leakage_m3_s_per_pa=0.0)
    motors = HydraulicMotors(p, shared_supply=False)
    q_link = np.array([0.10, -0.20, 0.30, 0.05])
    motors.reset(q_link)
    for k in range(100):
        cmd = 0.05 * math.sin(2 * math.pi * 5.0 * k * DT_S) * np.array([1.0, -1.0, 0.7, 0.4])
        motors.step(cmd, q_link, ZERO)
    for _ in range(3000):
        motors.step(ZERO, q_link, ZERO)
    tau = motors.spring_torque_nm
    np.testing.assert_allclose(
        tau, device.SPRING_STIFFNESS_NM_PER_RAD * (motors.motor_angle_rad - q_link), rtol=1e-12
    )
    assert np.all(np.abs(tau) > 0.5)
    pl = motors.load_pressure_pa
    np.testing.assert_allclose(motors.line_pressures_pa, np.broadcast_to(pl, (8, 4)), rtol=1e-3)


def test_holding_a_pressure_sets_every_node_of_the_line() -> None:
    motors = HydraulicMotors(_line(leakage_m3_s_per_pa=0.0))
    held = np.array([1e6, -2e6, 0.5e6, 0.0])
    # the springs wound up to balance it, as SimBackend prestresses the motors
    motors.motor_angle_rad[:] = held * motors.p.displacement_m3_per_rad / motors.k_spring
    motors.set_load_pressure(held)
    np.testing.assert_array_equal(motors.load_pressure_pa, held)
    np.testing.assert_array_equal(motors.line_pressures_pa, np.broadcast_to(held, (8, 4)))
    for _ in range(10):  # at rest it stays there: nothing flows
        motors.step(ZERO, ZERO, ZERO)
    np.testing.assert_allclose(motors.line_pressures_pa, np.broadcast_to(held, (8, 4)), atol=1.0)
    np.testing.assert_allclose(motors.load_pressure_pa, held, atol=1.0)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("hose_model", "pipe", "hose_model 'pipe': allowed are 'lumped' and 'line'"),
        ("hose_segments", 1, "hose_segments 1: allowed is a whole number from 2 to 64"),
        ("hose_substeps", 0, "hose_substeps 0: allowed is a whole number from 1 to 200"),
    ],
)
def test_a_bad_hose_setting_is_refused_by_name(field: str, value: object, message: str) -> None:
    kw: dict[str, object] = {"hose_model": "line", field: value}
    with pytest.raises(ValueError, match=re.escape(message)):
        HydraulicMotors(HydraulicParams(**kw))  # type: ignore[arg-type]


def test_the_python_reference_says_it_covers_the_lumped_hose_only() -> None:
    motors = HydraulicMotors(_line())
    with pytest.raises(NotImplementedError, match="lumped hose only"):
        motors._step_python(ZERO, ZERO, ZERO)
