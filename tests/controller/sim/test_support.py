"""The weight-support linkage (Section II-B) as a plant element: its force, its joint torque
against a hand computation, the load it takes off the patient's shoulder, and that without it
(and, as derived, with it) the plant runs bit for bit as before."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.anthropometry import patient_arm
from controller.control.model import GRAVITY_M_S2, ExoModel
from controller.control.station import CHANNELS
from controller.control.tick import Mode
from controller.device import N_JOINTS
from controller.sim.runner import RunLog, build_simulation
from controller.sim.support import SupportLinkage, linkage_force_n, shoulder_load_n

UPPER_M, FORE_M = 0.30, 0.24
# Two poses of the hand computation: upper arm forward and horizontal (q2 = 90 deg), and out to
# the side and horizontal (q1 = 90 deg); the elbow is then at (0.30, 0, 0) / (0, -0.30, 0) m.
FLEXED = np.array([0.0, math.pi / 2, 0.0, 0.0])
ABDUCTED = np.array([math.pi / 2, 0.0, 0.0, 0.0])


def test_the_force_is_k_a_r1_over_r2_over_table_ii_range() -> None:
    # Table II: 5.47 N/mm x 85 mm x r1 / 400 mm; the paper rounds the ends to 87 and 184 N.
    assert linkage_force_n(0.075) == pytest.approx(5470.0 * 0.085 * 0.075 / 0.400)
    assert SupportLinkage(0.075).force_n == pytest.approx(87.18, abs=0.005)
    assert SupportLinkage(0.158).force_n == pytest.approx(183.66, abs=0.005)
    # a fit's r1 that rounds a hair past the end is the end
    assert SupportLinkage(0.158 + 1e-12).r1_m == 0.158


@pytest.mark.parametrize("r1", [0.05, 0.2, math.nan, -0.1])
def test_an_r1_outside_the_linkage_is_refused_with_the_range(r1: float) -> None:
    with pytest.raises(ValueError, match=r"support_r1_m .*allowed.*0\.075.*0\.158") as exc:
        SupportLinkage(r1)
    assert "support_r1_m" in str(exc.value)


@pytest.mark.parametrize(("pose", "joint"), [(FLEXED, 1), (ABDUCTED, 0)])
def test_at_the_base_the_linkage_puts_no_torque_on_a_joint(pose: np.ndarray, joint: int) -> None:
    model = ExoModel(UPPER_M, FORE_M, load=patient_arm(75.0, UPPER_M, FORE_M))
    link = SupportLinkage(0.0833)
    # By hand: the base does not move with q, J_base = 0, so tau = J^T F = 0 in every pose ...
    np.testing.assert_array_equal(link.joint_torques_nm(model, pose), np.zeros(N_JOINTS))
    # ... while the same computation for F_g at the elbow gives the lever arm by hand: the
    # elbow 0.30 m out, F_g vertical, a moment of 0.30 m x F_g on the joint that lifts it.
    at_elbow = link.joint_torques_nm(model, pose, frame="elbow")
    expected = np.zeros(N_JOINTS)
    expected[joint] = UPPER_M * link.force_n
    np.testing.assert_allclose(at_elbow, expected, atol=1e-9)


def test_the_shoulder_carries_the_weight_less_the_linkage_force() -> None:
    arm = patient_arm(75.0, UPPER_M, FORE_M)
    model = ExoModel(UPPER_M, FORE_M, load=arm)
    link = SupportLinkage(0.0833)
    # By hand: 8.0 kg of exoskeleton (motor 1 on the base included) plus the arm, less F_g.
    weight = GRAVITY_M_S2 * (8.0 + arm.total_mass_kg)
    assert shoulder_load_n(model, None) == pytest.approx(weight)
    assert shoulder_load_n(model, link) == pytest.approx(weight - 5470.0 * 0.085 * 0.0833 / 0.4)
    sim = build_simulation(upper_arm_m=UPPER_M, forearm_m=FORE_M, load=arm, support_r1_m=0.0833)
    assert sim.backend.shoulder_load_n == pytest.approx(weight - link.force_n)


# Every channel but the wall clock's (UTC stamp, lateness and compute time of the tick).
_PHYSICAL_CHANNELS = [
    i for i, (name, _) in enumerate(CHANNELS) if name not in ("utc_s", "lateness_us", "compute_us")
]


def _play(r1: float | None, *, pass_r1: bool = True) -> RunLog:
    """Every telemetry sample of a 5 N m shoulder-flexion torque step (noise seeded)."""
    arm = patient_arm(75.0, UPPER_M, FORE_M)
    q0 = np.array([0.35, 0.35, 0.0, 1.4])
    if pass_r1:
        sim = build_simulation(
            upper_arm_m=UPPER_M, forearm_m=FORE_M, load=arm, q0_rad=q0, support_r1_m=r1
        )
    else:
        sim = build_simulation(upper_arm_m=UPPER_M, forearm_m=FORE_M, load=arm, q0_rad=q0)
    n = 400
    ref_q = np.tile(q0, (n, 1))
    tau = np.zeros((n, N_JOINTS))
    tau[100:300, 1] = 5.0
    return sim.run_program(ref_q, ref_tau_nm=tau, mode=Mode.TORQUE)


def test_without_a_linkage_the_plant_is_unchanged_and_with_it_the_joints_see_nothing() -> None:
    default = _play(None, pass_r1=False)
    step = np.ptp(default.tau_meas_nm[:, 1])
    assert step > 3.0, f"the 5 N m step moved the measured q2 torque by only {step:.2f} N m"
    physical = _PHYSICAL_CHANNELS
    np.testing.assert_array_equal(_play(None).samples[:, physical], default.samples[:, physical])
    # derived (the module doc): the linkage carries the fixed base, so every sample is the same
    np.testing.assert_array_equal(_play(0.0833).samples[:, physical], default.samples[:, physical])
