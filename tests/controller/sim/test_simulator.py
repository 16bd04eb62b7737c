"""Tests of the simulated LIMPACT (controller.sim.simulator).

Locking, end stops, power off, determinism.

A small rig drives :class:`SimBackend` through ``read -> Controller.tick -> write`` exactly as
the runner does; where the test needs raw valve commands it writes them itself.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import pytest

from controller import device
from controller.backend import ActuatorCommand, SensorFrame
from controller.control.model import ExoModel
from controller.control.tick import Controller, Mode
from controller.device import DT_S, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.sim.design import sim_design
from controller.sim.runner import build_simulation
from controller.sim.simulator import END_STOP_MARGIN_RAD, END_STOP_STIFFNESS_NM_PER_RAD, SimBackend

Q0 = np.deg2rad(np.array([20.0, 20.0, -35.0, 80.0]))
STOP_LO = ROM_MIN_RAD - END_STOP_MARGIN_RAD
STOP_HI = ROM_MAX_RAD + END_STOP_MARGIN_RAD


class Rig:
    """A controller and the simulated plant, stepped read -> tick -> write."""

    def __init__(
        self, q0_rad: np.ndarray = Q0, *, mode: Mode = Mode.ZERO_IMPEDANCE, seed: int = 0
    ) -> None:
        self.backend = SimBackend(ExoModel(0.30, 0.22), q0_rad=q0_rad, seed=seed)
        self.controller = Controller(ExoModel(0.30, 0.22), sim_design())
        self.frame = SensorFrame()
        self.command = ActuatorCommand(power_enable=True)
        self.step()  # one tick in OFF initialises the filters from real sensor values
        self.controller.set_mode(mode)
        self.controller.ref_q_rad[:] = q0_rad

    def step(self, valve_v: np.ndarray | None = None) -> None:
        self.backend.read(self.frame)
        self.controller.tick(self.frame, self.command)
        if valve_v is not None:  # bypass the controller's command
            self.command.valve_command_v[:] = valve_v
        self.backend.write(self.command)

    def run(
        self, n: int, *, ref_q: np.ndarray | None = None, valve_v: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        log = {k: np.empty((n, N_JOINTS)) for k in ("q", "motor", "tau_meas", "valve")}
        # the measured torques, an array the tick refills in place (ControllerState does not
        # declare its arrays for mypy, hence the cast)
        tau_meas: np.ndarray = cast(Any, self.controller.state).tau_meas_nm
        for i in range(n):
            if ref_q is not None:
                self.controller.ref_q_rad[:] = ref_q[i]
            self.step(None if valve_v is None else valve_v[i])
            log["q"][i] = self.backend.q
            log["motor"][i] = self.backend.motors.motor_angle_rad
            log["tau_meas"][i] = tau_meas
            log["valve"][i] = self.command.valve_command_v
        return log


# ------------------------------------------------------------------------------- locking


def test_a_locked_joint_does_not_move() -> None:
    rig = Rig()
    rig.backend.lock([False, True, False, False])
    rig.backend.tau_ext_nm[:] = 3.0  # pushes every joint
    log = rig.run(500)
    np.testing.assert_array_equal(log["q"][:, 1], Q0[1])
    assert rig.backend.qd[1] == 0.0
    moved = np.max(np.abs(log["q"] - Q0), axis=0)
    assert np.all(moved[[0, 2, 3]] > 0.005)  # the free joints do move


def test_locking_every_joint_holds_the_whole_arm() -> None:
    rig = Rig(mode=Mode.TORQUE)
    rig.backend.lock(True)
    rig.controller.set_reference(tau_nm=np.array([5.0, -5.0, 3.0, -3.0]))
    log = rig.run(400)
    np.testing.assert_array_equal(log["q"], np.broadcast_to(Q0, log["q"].shape))
    # the motors still work against the fixture: the spring torques follow the reference
    expected = ExoModel(0.30, 0.22).gravity(Q0) + np.array([5.0, -5.0, 3.0, -3.0])
    np.testing.assert_allclose(log["tau_meas"][-50:].mean(axis=0), expected, atol=0.3)


# ------------------------------------------------------------------------------ end stops


@pytest.mark.parametrize("push_nm", [8.0, -8.0])
def test_end_stops_push_back_beyond_the_rom(push_nm: float) -> None:
    rig = Rig()
    rig.backend.tau_ext_nm[3] = push_nm  # drive the free elbow into its end stop
    log = rig.run(1500)
    q4 = log["q"][:, 3]
    if push_nm > 0:
        assert q4.max() > ROM_MAX_RAD[3]  # it did leave the ROM ...
        assert q4.max() < STOP_HI[3] + 0.03  # ... but the stop caught it
        final_penetration = q4[-100:].max() - STOP_HI[3]
    else:
        assert q4.min() < ROM_MIN_RAD[3]
        assert q4.min() > STOP_LO[3] - 0.03
        final_penetration = STOP_LO[3] - q4[-100:].min()
    # at rest against the stop, the stop spring carries the push
    assert 0.0 < final_penetration < 2.0 * abs(push_nm) / END_STOP_STIFFNESS_NM_PER_RAD


def test_end_stop_pushes_a_joint_started_beyond_it_back() -> None:
    q0 = Q0.copy()
    q0[3] = STOP_HI[3] + 0.05
    rig = Rig(q0)
    log = rig.run(400)
    assert log["q"][0, 3] < q0[3]  # pushed back from the first tick
    assert log["q"][-1, 3] < STOP_HI[3] + 0.01


# ------------------------------------------------------------------------------ power off


def _random_valve(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, N_JOINTS))


def test_with_power_off_the_valves_do_nothing_and_the_arm_stays_on_its_springs() -> None:
    n = 800
    off_quiet = Rig(mode=Mode.OFF)
    off_quiet.command.power_enable = False
    quiet = off_quiet.run(n, valve_v=np.zeros((n, N_JOINTS)))
    off_busy = Rig(mode=Mode.OFF)
    off_busy.command.power_enable = False
    busy = off_busy.run(n, valve_v=_random_valve(n))
    np.testing.assert_array_equal(busy["q"], quiet["q"])
    np.testing.assert_array_equal(busy["motor"], quiet["motor"])
    # the prestressed springs keep carrying the arm on motors that hold their oil: it hardly
    # moves (the motors' cross-port leakage lets a loaded joint creep a little)
    assert np.max(np.abs(quiet["q"] - Q0)) < 2e-3
    # the same valve commands with power on move the arm a lot
    on = Rig(mode=Mode.OFF)
    powered = on.run(n, valve_v=_random_valve(n))
    assert np.max(np.abs(powered["q"] - Q0)) > 0.05


def test_with_power_off_an_external_torque_deflects_the_spring_and_the_trapped_oil() -> None:
    rig = Rig(mode=Mode.OFF)
    rig.command.power_enable = False
    rig.backend.safe_state()
    push = 3.0
    rig.backend.tau_ext_nm[3] = push
    log = rig.run(1500)
    motor_moved = np.max(np.abs(log["motor"][:, 3] - log["motor"][0, 3]))
    # the motor is held by the oil trapped behind the centred valve, whose stiffness is
    # D^2 / Ct: it gives way at most by push / k_oil (less while friction holds it)
    p = rig.backend.motors.p
    k_oil = p.displacement_m3_per_rad**2 / p.chamber_compliance_m3_per_pa
    assert motor_moved <= 1.2 * push / k_oil
    deflection = log["q"][-1, 3] - Q0[3]
    # the elbow gives way by the spring's compliance plus what the oil yields (and its gravity
    # torque changes a little as it moves)
    ks = device.SPRING_STIFFNESS_NM_PER_RAD[3]
    assert 0.95 * push / ks <= deflection <= 1.25 * (push / ks + motor_moved)
    assert abs(rig.backend.qd[3]) < 1e-3  # and comes to rest there


# ---------------------------------------------------------------------------- determinism


def _tracking_piece(n: int) -> np.ndarray:
    t = np.arange(n) * DT_S
    return Q0 + 0.1 * np.sin(2 * np.pi * np.outer(t, [1.0, 1.5, 2.0, 2.5]))


def test_runs_are_deterministic_for_a_seed_and_differ_for_another() -> None:
    ref = _tracking_piece(600)
    first = Rig(mode=Mode.POSITION, seed=3).run(600, ref_q=ref)
    second = Rig(mode=Mode.POSITION, seed=3).run(600, ref_q=ref)
    other = Rig(mode=Mode.POSITION, seed=4).run(600, ref_q=ref)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
    assert not np.array_equal(first["tau_meas"], other["tau_meas"])
    assert not np.array_equal(first["q"], other["q"])
    # the seed changes the noise, not the behaviour: both track the same reference
    assert np.max(np.abs(first["q"] - other["q"])) < 0.01


def test_the_offline_runner_is_deterministic_for_a_seed() -> None:
    def run(seed: int) -> dict[str, np.ndarray]:
        sim = build_simulation(q0_rad=Q0, seed=seed)
        sim.backend.tau_ext_nm[:] = [1.0, -1.0, 0.5, 0.5]
        log = sim.run(500)
        return {"q": log.q_rad, "tau": log.tau_meas_nm, "valve": log.valve_v}

    first, second, other = run(3), run(3), run(4)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])
        assert not np.array_equal(first[key], other[key])


def _power_on_swing_nm(*, cold: bool) -> float:
    """Largest change of the measured shoulder torques over the first 0.1 s after POWER_ON,
    with a patient's arm hanging on the springs (N m). ``cold`` restarts the torque loop from
    zero as it did before the bumpless start."""
    from controller.commands import CommandKind
    from controller.control.model import rescue_dummy_arm

    q0 = np.array([0.35, 0.35, 0.0, 1.4])
    sim = build_simulation(load=rescue_dummy_arm(0.30, 0.22), q0_rad=q0, seed=3, power_on=False)
    before = sim.run(50).tau_meas_nm[-20:, :2].mean(axis=0)
    assert np.all(np.abs(before) > 5.0)  # the springs carry the arm before the power-on
    sim.command_or_raise(CommandKind.POWER_ON)
    if cold:
        sim.controller.loop.reset()
    after = sim.run(100).tau_meas_nm[:, :2]
    assert not sim.station.tripped, sim.station.describe_faults()
    return float(np.max(np.abs(after - before)))


def test_power_on_with_the_arm_hanging_gives_no_jolt() -> None:
    warm = _power_on_swing_nm(cold=False)
    cold = _power_on_swing_nm(cold=True)
    # the loop starts at rest on the held torque: only sensor noise and the model's small
    # gravity error move it; started from zero it swung by several N m within 10 ms
    assert warm < 0.5, f"power-on swing {warm:.2f} N m (a cold start: {cold:.2f} N m)"
    assert cold > 3.0 * max(warm, 0.3), f"cold start {cold:.2f} N m, warm {warm:.2f} N m"
