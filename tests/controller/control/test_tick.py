"""Tests of the control tick (controller.control.tick): what each mode asks of the torque loops.

The controller is fed hand-made sensor frames, so every expected reference torque is computed
here from the frame (joint angle = motor angle - spring deflection), an independent model and
the gains.
"""

from __future__ import annotations

import math
from typing import Protocol, cast

import numpy as np
import pytest

from controller import device
from controller.backend import ActuatorCommand, SensorFrame
from controller.control.model import ExoModel
from controller.control.tick import TABLE_IV_GAINS, Controller, ImpedanceGains, Mode
from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.sim.design import sim_design

K = np.asarray(TABLE_IV_GAINS.stiffness_nm_per_rad)
D = np.asarray(TABLE_IV_GAINS.damping_nm_s_per_rad)
VELOCITY_CUTOFF_HZ = 10.0


class StateView(Protocol):
    """The telemetry arrays of ``Controller.state`` (ControllerState sets them in ``__init__``
    without declaring them, so mypy cannot see them; this view can go once it does)."""

    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    tau_meas_nm: np.ndarray
    tau_ref_nm: np.ndarray
    gravity_nm: np.ndarray
    valve_v: np.ndarray


def state(ctl: Controller) -> StateView:
    return cast(StateView, ctl.state)


def _frame(q_rad: np.ndarray, deflection_rad: np.ndarray | None = None) -> SensorFrame:
    """A sensor frame whose joint angle is ``q_rad`` (motor angle minus spring deflection)."""
    defl = np.full(N_JOINTS, 0.01) if deflection_rad is None else deflection_rad
    frame = SensorFrame()
    frame.spring_deflection_rad[:] = defl
    frame.motor_angle_rad[:] = q_rad + defl
    frame.potentiometer_angle_rad[:] = q_rad + defl
    return frame


def _controller(torque_limit_nm: float = MAX_TORQUE_NM) -> tuple[Controller, ActuatorCommand]:
    ctl = Controller(ExoModel(0.30, 0.22), sim_design(), torque_limit_nm=torque_limit_nm)
    return ctl, ActuatorCommand()


def _poses(n: int, seed: int = 0) -> np.ndarray:
    """Random poses well inside the ROM."""
    rng = np.random.default_rng(seed)
    span = ROM_MAX_RAD - ROM_MIN_RAD
    return rng.uniform(ROM_MIN_RAD + 0.1 * span, ROM_MAX_RAD - 0.1 * span, size=(n, N_JOINTS))


def test_mode_off_writes_zero_volts() -> None:
    ctl, cmd = _controller()
    cmd.valve_command_v[:] = 3.0  # stale values must be overwritten
    ctl.set_reference(q_rad=np.ones(N_JOINTS), tau_nm=np.full(N_JOINTS, 10.0))
    for q in _poses(5):
        ctl.tick(_frame(q), cmd)
        np.testing.assert_array_equal(cmd.valve_command_v, 0.0)
        np.testing.assert_array_equal(state(ctl).valve_v, 0.0)
        np.testing.assert_array_equal(state(ctl).tau_ref_nm, 0.0)
    # ... while the same frames in a powered mode do command the valves
    ctl.set_mode(Mode.TORQUE)
    ctl.tick(_frame(_poses(1)[0]), cmd)
    assert np.all(cmd.valve_command_v != 0.0)


def test_measured_angle_and_torque_come_from_the_encoders() -> None:
    ctl, cmd = _controller()
    q = _poses(1)[0]
    defl = np.array([0.01, -0.02, 0.005, 0.03])
    ctl.tick(_frame(q, defl), cmd)
    np.testing.assert_allclose(state(ctl).q_rad, q, atol=1e-15)
    np.testing.assert_allclose(state(ctl).tau_meas_nm, device.SPRING_STIFFNESS_NM_PER_RAD * defl)


def test_zero_impedance_asks_exactly_the_gravity_torque() -> None:
    ctl, cmd = _controller()
    reference_model = ExoModel(0.30, 0.22)
    ctl.tick(_frame(_poses(1, seed=9)[0]), cmd)
    ctl.set_mode(Mode.ZERO_IMPEDANCE)
    for q in _poses(20, seed=1):
        ctl.tick(_frame(q), cmd)
        g = reference_model.gravity(q)
        assert np.all(np.abs(g) < MAX_TORQUE_NM)
        np.testing.assert_allclose(state(ctl).tau_ref_nm, g, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(state(ctl).gravity_nm, g, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(cmd.valve_command_v, state(ctl).valve_v)


def test_position_mode_adds_stiffness_and_damping_to_gravity() -> None:
    ctl, cmd = _controller()
    reference_model = ExoModel(0.30, 0.22)
    q0, q1 = _poses(2, seed=3)
    q1 = q0 + 0.2 * (q1 - q0) * DT_S  # a realistic step for one tick
    ctl.tick(_frame(q0), cmd)  # first sample: starts the velocity filter
    ctl.set_mode(Mode.POSITION)
    r = q1 + np.array([0.02, -0.03, 0.01, -0.05])
    rd = np.array([0.5, -0.2, 0.1, 0.3])
    ctl.set_reference(q_rad=r, qd_rad_s=rd)
    ctl.tick(_frame(q1), cmd)
    # the velocity estimate: the differentiated angle through a first-order 10 Hz low-pass
    a = math.exp(-2 * math.pi * VELOCITY_CUTOFF_HZ * DT_S)
    qd = (1 - a) * (q1 - q0) / DT_S
    np.testing.assert_allclose(state(ctl).qd_rad_s, qd, rtol=1e-9, atol=1e-12)
    expected = K * (r - q1) + D * (rd - qd) + reference_model.gravity(q1)
    assert np.all(np.abs(expected) < MAX_TORQUE_NM)
    np.testing.assert_allclose(state(ctl).tau_ref_nm, expected, rtol=1e-12, atol=1e-12)


def test_position_mode_velocity_error_uses_the_filtered_velocity_over_many_ticks() -> None:
    ctl, cmd = _controller()
    ctl.tick(_frame(np.zeros(N_JOINTS) + 0.5), cmd)
    ctl.set_mode(Mode.POSITION)
    speed = np.array([0.3, -0.2, 0.4, 0.1])
    for k in range(1, 400):  # 0.4 s = 25 time constants of the 10 Hz filter
        q = 0.5 + speed * k * DT_S
        ctl.set_reference(q_rad=q, qd_rad_s=np.zeros(N_JOINTS))
        ctl.tick(_frame(q), cmd)
    np.testing.assert_allclose(state(ctl).qd_rad_s, speed, rtol=1e-6)
    g = ExoModel(0.30, 0.22).gravity(q)
    np.testing.assert_allclose(state(ctl).tau_ref_nm, g - D * speed, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("limit", [MAX_TORQUE_NM, 20.0, 50.0])
def test_reference_torque_is_clamped_to_the_torque_limit(limit: float) -> None:
    ctl, cmd = _controller(torque_limit_nm=limit)
    q = _poses(1, seed=4)[0]
    ctl.tick(_frame(q), cmd)
    ctl.set_mode(Mode.POSITION)
    ctl.set_reference(q_rad=q + np.array([1.0, -1.0, 0.5, -0.5]), qd_rad_s=np.zeros(N_JOINTS))
    ctl.tick(_frame(q), cmd)
    allowed = min(limit, MAX_TORQUE_NM)  # never above 36 N m, whatever is asked
    np.testing.assert_array_equal(state(ctl).tau_ref_nm, [allowed, -allowed, allowed, -allowed])
    ctl.set_mode(Mode.TORQUE)
    ctl.set_reference(tau_nm=np.array([500.0, -500.0, 0.0, 0.0]))
    ctl.tick(_frame(q), cmd)
    assert state(ctl).tau_ref_nm[0] == allowed
    assert state(ctl).tau_ref_nm[1] == -allowed
    assert np.all(np.abs(state(ctl).tau_ref_nm) <= allowed)


def test_torque_mode_adds_the_reference_to_gravity() -> None:
    ctl, cmd = _controller()
    q = _poses(1, seed=5)[0]
    ctl.tick(_frame(q), cmd)
    ctl.set_mode(Mode.TORQUE)
    tau = np.array([2.0, -3.0, 1.0, 0.5])
    ctl.set_reference(tau_nm=tau)
    ctl.tick(_frame(q), cmd)
    np.testing.assert_allclose(state(ctl).tau_ref_nm, tau + ExoModel(0.30, 0.22).gravity(q))


def test_hold_keeps_the_angle_measured_at_entry() -> None:
    ctl, cmd = _controller()
    reference_model = ExoModel(0.30, 0.22)
    q_entry, q_later = _poses(2, seed=6)
    q_later = q_entry + 0.02 * np.sign(q_later - q_entry)
    ctl.tick(_frame(q_entry), cmd)
    ctl.set_mode(Mode.ZERO_IMPEDANCE)
    ctl.set_reference(q_rad=np.zeros(N_JOINTS), qd_rad_s=np.ones(N_JOINTS))  # must be ignored
    ctl.tick(_frame(q_entry), cmd)
    ctl.set_mode(Mode.HOLD)
    np.testing.assert_array_equal(ctl.ref_q_rad, q_entry)
    np.testing.assert_array_equal(ctl.ref_qd_rad_s, 0.0)
    for _ in range(300):
        ctl.tick(_frame(q_later), cmd)
    np.testing.assert_array_equal(ctl.ref_q_rad, q_entry)
    qd = state(ctl).qd_rad_s  # decayed after the one-tick jump
    assert np.all(np.abs(qd) < 1e-3)
    expected = K * (q_entry - q_later) - D * qd + reference_model.gravity(q_later)
    np.testing.assert_allclose(state(ctl).tau_ref_nm, expected, rtol=1e-12, atol=1e-12)
    # entering HOLD again takes the new angle
    ctl.set_mode(Mode.HOLD)
    np.testing.assert_array_equal(ctl.ref_q_rad, q_later)


def _four(values: list[float]) -> tuple[float, float, float, float]:
    a, b, c, d = values
    return (a, b, c, d)


def test_impedance_gains_refuse_stiffness_at_or_above_the_spring() -> None:
    ks = device.SPRING_STIFFNESS_NM_PER_RAD
    damping = (1.0, 1.0, 1.0, 1.0)
    for i in range(N_JOINTS):
        stiff = [0.0] * N_JOINTS
        stiff[i] = float(ks[i])
        with pytest.raises(ValueError, match=rf"stiffness_nm_per_rad\[q{i + 1}\].*{ks[i]:g}"):
            ImpedanceGains(_four(stiff), damping)
        stiff[i] = float(ks[i]) + 50.0
        with pytest.raises(ValueError, match=rf"q{i + 1}"):
            ImpedanceGains(_four(stiff), damping)
        stiff[i] = float(ks[i]) - 0.5
        ImpedanceGains(_four(stiff), damping)  # just below: accepted
    # Table IV itself is allowed, and negative or non-finite values are not
    assert TABLE_IV_GAINS.stiffness_nm_per_rad == (160.0, 160.0, 160.0, 90.0)
    with pytest.raises(ValueError, match="damping"):
        ImpedanceGains((1.0, 1.0, 1.0, 1.0), (1.0, -1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="stiffness"):
        ImpedanceGains((math.nan, 1.0, 1.0, 1.0), damping)
