"""Tests of the rigid-body model (controller.control.model) and the arm anthropometry."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import pytest

from controller.anthropometry import (
    WINTER_SEGMENTS,
    ArmLoad,
    SegmentLoad,
    patient_arm,
    rescue_dummy_arm,
)
from controller.control.model import (
    BODY_NAMES,
    CONTROLLER_MASS_ERROR,
    FRAME_NAMES,
    FRAME_PARENT,
    GRAVITY_M_S2,
    GRAVITY_TEST_POSES_RAD,
    MOVING_BODY_NAMES,
    ExoModel,
    exo_mass_table,
    gravity_test_forces,
    wrist_vertical_force,
)
from controller.device import MAX_TORQUE_NM, ROM_MAX_RAD, ROM_MIN_RAD

LENGTHS = [(0.30, 0.22), (0.261, 0.177), (0.338, 0.261)]
HALF_PI = math.pi / 2


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(ROM_MIN_RAD, ROM_MAX_RAD, size=(n, 4))


@pytest.fixture(scope="module")
def exo() -> ExoModel:
    return ExoModel()


def quat_rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return rot @ v


# --- dynamics identities -------------------------------------------------------------------


@pytest.mark.parametrize("load", [None, "dummy"])
def test_gravity_equals_rnea_with_zero_velocity_and_acceleration(load: str | None) -> None:
    arm = rescue_dummy_arm(0.30, 0.22) if load else None
    m = ExoModel(load=arm, mass_scale=CONTROLLER_MASS_ERROR)
    data = m.model.createData()
    zero = np.zeros(4)
    for q in random_poses(20):
        expected = pin.rnea(m.model, data, q, zero, zero)
        np.testing.assert_allclose(m.gravity(q), expected, rtol=1e-12, atol=1e-12)


def test_pose_held_by_gravity_torque_does_not_accelerate(exo: ExoModel) -> None:
    zero = np.zeros(4)
    for q in random_poses(20, seed=1):
        qdd = exo.forward_dynamics(q, zero, exo.gravity(q))
        np.testing.assert_allclose(qdd, 0.0, atol=1e-9)


@pytest.mark.parametrize(
    ("q", "joint"),
    [((0.0, HALF_PI, 0.0, 0.0), 1), ((HALF_PI, 0.0, 0.0, 0.0), 0)],
    ids=["flexed-horizontal", "abducted-horizontal"],
)
def test_unpowered_horizontal_arm_falls(exo: ExoModel, q: tuple[float, ...], joint: int) -> None:
    qv = np.array(q)
    qdd = exo.forward_dynamics(qv, np.zeros(4), np.zeros(4))
    # The raised joint accelerates back down, and hard (tens of rad/s^2 for an empty exo),
    # and so does the wrist (at rest its acceleration is J qdd).
    assert qdd[joint] < -5.0
    assert (exo.wrist_jacobian(qv) @ qdd)[2] < -1.0


def test_aba_consistent_with_mass_matrix_and_nonlinear_effects() -> None:
    m = ExoModel(0.32, 0.24, load=patient_arm(80.0, 0.32, 0.24))
    rng = np.random.default_rng(2)
    for q in random_poses(20, seed=3):
        v = rng.normal(0.0, 2.0, 4)
        tau = rng.normal(0.0, 10.0, 4)
        qdd = m.forward_dynamics(q, v, tau)
        lhs = m.mass_matrix(q) @ qdd + m.nonlinear_effects(q, v)
        np.testing.assert_allclose(lhs, tau, rtol=1e-10, atol=1e-10)


def test_mass_matrix_symmetric_positive_definite(exo: ExoModel) -> None:
    for q in random_poses(10, seed=4):
        mm = exo.mass_matrix(q)
        np.testing.assert_array_equal(mm, mm.T)
        assert np.all(np.linalg.eigvalsh(mm) > 0.0)


def test_per_tick_calls_accept_lists_and_return_fresh_arrays(exo: ExoModel) -> None:
    q = np.array([0.2, 0.5, -0.1, 1.0])
    g1 = exo.gravity(q)
    g_list = exo.gravity(q.tolist())
    np.testing.assert_array_equal(g1, g_list)
    exo.gravity(np.zeros(4))
    np.testing.assert_array_equal(g1, g_list)  # not overwritten by a later call
    qdd = exo.forward_dynamics(q.tolist(), [0.0] * 4, g1.tolist())
    np.testing.assert_allclose(qdd, 0.0, atol=1e-9)


# --- geometry -------------------------------------------------------------------------------


@pytest.mark.parametrize(("lu", "lf"), LENGTHS)
def test_wrist_at_zero_pose_hangs_below_shoulder(lu: float, lf: float) -> None:
    m = ExoModel(lu, lf)
    np.testing.assert_allclose(m.wrist_position(np.zeros(4)), [0.0, 0.0, -(lu + lf)], atol=1e-12)


def test_wrist_position_changes_with_lengths() -> None:
    q = np.array([0.3, 0.6, 0.2, 1.1])
    positions = [ExoModel(lu, lf).wrist_position(q) for lu, lf in LENGTHS]
    assert np.linalg.norm(positions[1] - positions[0]) > 0.05
    assert np.linalg.norm(positions[2] - positions[0]) > 0.05


@pytest.mark.parametrize(
    ("q", "expected"),
    [
        # abduction swings the right arm out to -y
        ((HALF_PI, 0.0, 0.0, 0.0), lambda lu, lf: (0.0, -(lu + lf), 0.0)),
        # flexion swings it forward
        ((0.0, HALF_PI, 0.0, 0.0), lambda lu, lf: (lu + lf, 0.0, 0.0)),
        # elbow flexion lifts the forearm forward
        ((0.0, 0.0, 0.0, HALF_PI), lambda lu, lf: (lf, 0.0, -lu)),
        # internal rotation with the elbow flexed swings the hand to the trunk (+y)
        ((0.0, 0.0, HALF_PI, HALF_PI), lambda lu, lf: (0.0, lf, -lu)),
        # external rotation of the abducted arm raises the hand
        ((HALF_PI, 0.0, -HALF_PI, HALF_PI), lambda lu, lf: (0.0, -lu, lf)),
    ],
    ids=["abduction", "flexion", "elbow", "internal-rotation", "abducted-external-rotation"],
)
def test_joint_directions(
    q: tuple[float, ...], expected: Callable[[float, float], tuple[float, float, float]]
) -> None:
    lu, lf = 0.31, 0.23
    m = ExoModel(lu, lf)
    np.testing.assert_allclose(m.wrist_position(np.array(q)), expected(lu, lf), atol=1e-12)


def test_joint_limits_are_device_rom(exo: ExoModel) -> None:
    np.testing.assert_array_equal(exo.model.lowerPositionLimit, ROM_MIN_RAD)
    np.testing.assert_array_equal(exo.model.upperPositionLimit, ROM_MAX_RAD)
    np.testing.assert_array_equal(exo.model.effortLimit, np.full(4, MAX_TORQUE_NM))


def test_wrist_jacobian_matches_finite_differences(exo: ExoModel) -> None:
    h = 1e-6
    for q in random_poses(5, seed=5):
        jac = exo.wrist_jacobian(q)
        numeric = np.empty((3, 4))
        for j in range(4):
            dq = np.zeros(4)
            dq[j] = h
            numeric[:, j] = (exo.wrist_position(q + dq) - exo.wrist_position(q - dq)) / (2 * h)
        np.testing.assert_allclose(jac, numeric, atol=1e-8)


def test_frame_placements_for_the_view(exo: ExoModel) -> None:
    frames = exo.frame_placements(np.zeros(4))
    assert tuple(frames) == FRAME_NAMES
    assert set(FRAME_PARENT) == set(FRAME_NAMES)
    for pos, wxyz in frames.values():
        assert pos.shape == (3,)
        np.testing.assert_allclose(wxyz, [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(frames["elbow"][0], [0.0, 0.0, -exo.upper_arm_m], atol=1e-12)
    np.testing.assert_allclose(frames["forearm"][0], frames["elbow"][0], atol=1e-12)

    for q in random_poses(5, seed=6):
        frames = exo.frame_placements(q)
        for _, wxyz in frames.values():
            assert np.linalg.norm(wxyz) == pytest.approx(1.0)
        np.testing.assert_allclose(frames["wrist"][0], exo.wrist_position(q), atol=1e-12)
        # The forearm's -z axis, rotated by its quaternion (w first), points elbow -> wrist.
        direction = frames["wrist"][0] - frames["elbow"][0]
        rotated = quat_rotate(frames["forearm"][1], np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(rotated * exo.forearm_m, direction, atol=1e-12)


# --- masses ---------------------------------------------------------------------------------


def test_mass_totals(exo: ExoModel) -> None:
    parts = exo_mass_table()
    motors = [p for p in parts if p.name.startswith("motor")]
    assert len(motors) == 4
    assert sum(p.mass_kg for p in motors) == pytest.approx(4.0)
    assert exo.total_mass_kg() == pytest.approx(8.0)
    # Motor 1 sits on the fixed base: the moving bodies carry the other 7 kg.
    assert exo.body_mass_kg("base") == pytest.approx(1.0)
    assert exo.joint_loading_mass_kg() == pytest.approx(7.0)
    assert sum(exo.body_mass_kg(b) for b in MOVING_BODY_NAMES) == pytest.approx(7.0)
    assert {p.body for p in parts} == set(BODY_NAMES)


@pytest.mark.parametrize(("lu", "lf"), LENGTHS)
def test_mass_total_does_not_depend_on_lengths(lu: float, lf: float) -> None:
    assert ExoModel(lu, lf).total_mass_kg() == pytest.approx(8.0)


def test_load_adds_its_mass_to_the_moving_bodies() -> None:
    arm = rescue_dummy_arm(0.30, 0.22)
    m = ExoModel(load=arm)
    assert arm.total_mass_kg == pytest.approx(0.723 + 1.134)
    assert m.total_mass_kg() == pytest.approx(8.0 + 1.857)
    assert m.joint_loading_mass_kg() == pytest.approx(7.0 + 1.857)


def test_load_gravity_matches_hand_calculation() -> None:
    lu, lf = 0.30, 0.22
    arm = rescue_dummy_arm(lu, lf)
    q = np.array([0.0, HALF_PI, 0.0, 0.0])  # arm straight forward, horizontal
    delta = ExoModel(lu, lf, load=arm).gravity(q) - ExoModel(lu, lf).gravity(q)
    up, fa = arm.upper_arm, arm.forearm
    expected_shoulder = GRAVITY_M_S2 * (
        up.mass_kg * up.com_from_proximal_m + fa.mass_kg * (lu + fa.com_from_proximal_m)
    )
    expected_elbow = GRAVITY_M_S2 * fa.mass_kg * fa.com_from_proximal_m
    np.testing.assert_allclose(delta, [0.0, expected_shoulder, 0.0, expected_elbow], atol=1e-10)


def test_uniform_mass_scale_scales_exoskeleton_gravity_not_the_load() -> None:
    arm = rescue_dummy_arm(0.30, 0.22)
    scale = dict.fromkeys(BODY_NAMES, 1.1)
    for q in GRAVITY_TEST_POSES_RAD:
        g_exo = ExoModel().gravity(q)
        g_scaled = ExoModel(mass_scale=scale).gravity(q)
        np.testing.assert_allclose(g_scaled, 1.1 * g_exo, rtol=1e-12, atol=1e-12)
        delta = ExoModel(load=arm, mass_scale=scale).gravity(q) - ExoModel(load=arm).gravity(q)
        np.testing.assert_allclose(delta, 0.1 * g_exo, atol=1e-12)


def test_controller_mass_error_pattern(exo: ExoModel) -> None:
    assert CONTROLLER_MASS_ERROR["forearm"] == pytest.approx(0.9)
    for body in ("abduction_link", "flexion_link", "upper_arm"):
        assert CONTROLLER_MASS_ERROR[body] == pytest.approx(1.1)
    wrong = ExoModel(mass_scale=CONTROLLER_MASS_ERROR)
    expected_total = sum(
        CONTROLLER_MASS_ERROR.get(b, 1.0) * exo.body_mass_kg(b) for b in BODY_NAMES
    )
    assert wrong.total_mass_kg() == pytest.approx(expected_total)
    assert wrong.body_mass_kg("forearm") == pytest.approx(0.9 * exo.body_mass_kg("forearm"))
    doubled = {b: ExoModel(mass_scale={b: 2.0}) for b in MOVING_BODY_NAMES}
    for q in GRAVITY_TEST_POSES_RAD:
        g_true = exo.gravity(q)
        g_wrong = wrong.gravity(q)
        # Only the forearm loads the elbow: exactly 10 % too little there.
        assert g_wrong[3] == pytest.approx(0.9 * g_true[3], rel=1e-12)
        # G is linear in the body masses: the error is the sum of +/-10 % of each body's part.
        expected = sum(
            (CONTROLLER_MASS_ERROR[b] - 1.0) * (doubled[b].gravity(q) - g_true)
            for b in MOVING_BODY_NAMES
        )
        np.testing.assert_allclose(g_wrong - g_true, expected, atol=1e-12)
        rel = np.linalg.norm(g_wrong - g_true) / np.linalg.norm(g_true)
        assert 0.01 < rel < 0.15


# --- the gravity test of Section V-D ----------------------------------------------------------


def test_gravity_test_poses_are_raised_and_inside_rom(exo: ExoModel) -> None:
    poses = GRAVITY_TEST_POSES_RAD
    assert poses.shape[1] == 4
    assert 8 <= poses.shape[0] <= 12
    assert np.all(poses >= ROM_MIN_RAD) and np.all(poses <= ROM_MAX_RAD)
    for q in poses:
        # the upper arm is lifted at least 60 deg from hanging, the wrist above the elbow
        frames = exo.frame_placements(q)
        elbow_z, wrist_z = frames["elbow"][0][2], frames["wrist"][0][2]
        assert elbow_z >= -exo.upper_arm_m * math.cos(math.radians(60))
        assert wrist_z > elbow_z


def test_wrist_force_without_compensation_is_45_pm_6_newton(exo: ExoModel) -> None:
    forces = gravity_test_forces(exo)
    assert np.all(forces > 0.0)  # the scale holds the wrist up
    assert 39.0 <= forces.mean() <= 51.0
    assert 4.0 <= forces.std(ddof=1) <= 8.0


def test_wrist_force_hand_calculation_flexed_forearm_up() -> None:
    # Upper arm straight forward, forearm straight up: only q2 moves the wrist vertically
    # (J_z = L_u), so f = G2 / L_u with G2 = g * sum(m * forward distance).
    lu, lf = 0.30, 0.22
    m = ExoModel(lu, lf)
    q = np.array([0.0, HALF_PI, 0.0, HALF_PI])
    np.testing.assert_allclose(m.wrist_jacobian(q)[2], [0.0, lu, 0.0, 0.0], atol=1e-12)
    moment = 0.0
    for p in exo_mass_table(lu, lf):
        if p.body in ("flexion_link", "upper_arm"):
            moment += p.mass_kg * -p.com_m[2]  # body -z turns to world +x
        elif p.body == "forearm":
            moment += p.mass_kg * (lu - p.com_m[0])
    expected = GRAVITY_M_S2 * moment / lu
    assert wrist_vertical_force(m, q, m.gravity(q)) == pytest.approx(expected, rel=1e-12)


def test_wrist_force_recovers_a_known_force_and_sign_matches_pinocchio(exo: ExoModel) -> None:
    for q in GRAVITY_TEST_POSES_RAD:
        jz = exo.wrist_jacobian(q)[2]
        assert wrist_vertical_force(exo, q, 30.0 * jz) == pytest.approx(30.0)
        # Apply the computed upward force at the wrist through pinocchio's external forces:
        # what remains for the motors is orthogonal to J_z (the least-squares residual).
        f = wrist_vertical_force(exo, q, exo.gravity(q))
        data = exo.model.createData()
        pin.forwardKinematics(exo.model, data, q)
        wrist = pin.updateFramePlacement(exo.model, data, exo.wrist_frame_id).translation
        force_world = pin.Force(np.array([0.0, 0.0, f]), np.cross(wrist, [0.0, 0.0, f]))
        fext = pin.StdVec_Force()
        for _ in range(exo.model.njoints):
            fext.append(pin.Force.Zero())
        fext[4] = data.oMi[4].actInv(force_world)
        zero = np.zeros(4)
        tau_left = pin.rnea(exo.model, data, q, zero, zero, fext)
        assert abs(jz @ tau_left) < 1e-9 * np.linalg.norm(jz) * np.linalg.norm(exo.gravity(q))
        assert np.linalg.norm(tau_left) < np.linalg.norm(exo.gravity(q))


def test_gravity_compensation_with_true_model_leaves_nothing(exo: ExoModel) -> None:
    np.testing.assert_allclose(gravity_test_forces(exo, ExoModel()), 0.0, atol=1e-10)


def test_gravity_compensation_with_wrong_masses_leaves_a_small_residual(exo: ExoModel) -> None:
    uncompensated = gravity_test_forces(exo)
    residual = gravity_test_forces(exo, ExoModel(mass_scale=CONTROLLER_MASS_ERROR))
    assert np.all(np.abs(residual) < 0.1 * uncompensated)
    assert np.any(np.abs(residual) > 0.1)  # but the model is wrong: not zero


# --- anthropometry --------------------------------------------------------------------------


def test_patient_arm_field_notes_example() -> None:
    arm = patient_arm(75.0, 0.326, 0.256)
    assert arm.upper_arm.mass_kg == pytest.approx(2.10, abs=0.005)
    assert arm.forearm.mass_kg == pytest.approx(1.65, abs=0.005)
    assert arm.forearm.com_from_proximal_m == pytest.approx(0.174, abs=0.001)
    assert arm.forearm.inertia_proximal_kgm2 == pytest.approx(0.074, abs=0.0005)
    assert arm.upper_arm.com_from_proximal_m == pytest.approx(0.436 * 0.326)


def test_winter_radii_about_proximal_joint_are_consistent() -> None:
    # Winter's forearm+hand radius of gyration about the elbow is 0.827 of the length.
    row = WINTER_SEGMENTS["forearm_hand"]
    assert math.hypot(row.gyration_fraction, row.com_fraction) == pytest.approx(0.827, abs=2e-3)
    assert row.mass_fraction == pytest.approx(
        WINTER_SEGMENTS["forearm"].mass_fraction + WINTER_SEGMENTS["hand"].mass_fraction
    )


def test_patient_arm_scales_with_body_mass() -> None:
    light, heavy = patient_arm(60.0, 0.30, 0.22), patient_arm(90.0, 0.30, 0.22)
    assert heavy.total_mass_kg / light.total_mass_kg == pytest.approx(1.5)
    assert heavy.forearm.com_from_proximal_m == light.forearm.com_from_proximal_m


def test_rescue_dummy_arm_is_rod_like() -> None:
    arm = rescue_dummy_arm(0.30, 0.22)
    assert arm.upper_arm.mass_kg == 0.723 and arm.forearm.mass_kg == 1.134
    assert arm.upper_arm.com_from_proximal_m == pytest.approx(0.15)
    assert arm.upper_arm.inertia_com_kgm2 == pytest.approx(0.723 * 0.30**2 / 12)
    # forearm + hand: centre of mass beyond mid-forearm, where Winter puts it
    assert arm.forearm.com_from_proximal_m == pytest.approx(0.682 * 0.22)


# --- argument errors ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"upper_arm_m": 0.20}, ["upper_arm_m", "0.2", "0.261", "0.338"]),
        ({"forearm_m": 0.30}, ["forearm_m", "0.3", "0.177", "0.261"]),
        ({"upper_arm_m": float("nan")}, ["upper_arm_m", "not a finite"]),
        ({"mass_scale": {"hand": 1.1}}, ["mass_scale", "hand", "forearm"]),
        ({"mass_scale": {"forearm": 3.0}}, ["mass_scale['forearm']", "3", "0.5", "2"]),
        ({"mass_scale": 1.1}, ["mass_scale", "mapping"]),
        ({"load": "dummy"}, ["load", "ArmLoad"]),
        ({"load": patient_arm(75.0, 0.326, 0.256)}, ["load.upper_arm.length_m", "0.326", "0.3"]),
    ],
)
def test_exo_model_argument_errors(kwargs: dict, words: list[str]) -> None:
    with pytest.raises(ValueError) as err:
        ExoModel(**kwargs)
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_joint_vector_errors(exo: ExoModel) -> None:
    with pytest.raises(ValueError, match=r"q has shape \(3,\); allowed shape \(4,\)"):
        exo.gravity(np.zeros(3))
    with pytest.raises(ValueError, match="tau has shape"):
        exo.forward_dynamics(np.zeros(4), np.zeros(4), np.zeros(5))
    with pytest.raises(ValueError, match="q 'abcd' is not an array"):
        exo.wrist_position("abcd")
    with pytest.raises(ValueError, match="q None"):
        exo.mass_matrix(None)  # type: ignore[arg-type]


def test_wrist_force_undefined_with_arm_hanging(exo: ExoModel) -> None:
    with pytest.raises(ValueError, match="no vertical motion"):
        wrist_vertical_force(exo, np.zeros(4), exo.gravity(np.zeros(4)))
    with pytest.raises(ValueError, match="tau_residual has shape"):
        wrist_vertical_force(exo, GRAVITY_TEST_POSES_RAD[0], np.zeros(2))
    with pytest.raises(ValueError, match="poses_rad has shape"):
        gravity_test_forces(exo, poses_rad=np.zeros((3, 3)))


def test_body_mass_error(exo: ExoModel) -> None:
    with pytest.raises(ValueError, match="body 'hand' is unknown"):
        exo.body_mass_kg("hand")


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ((10.0, 0.30, 0.22), ["body_mass_kg", "10", "30", "200"]),
        ((75.0, 0.40, 0.22), ["upper_arm_m", "0.4", "0.261"]),
        ((75.0, 0.30, 0.10), ["forearm_m", "0.1", "0.177"]),
        (("heavy", 0.30, 0.22), ["body_mass_kg", "not a number"]),
    ],
)
def test_patient_arm_argument_errors(args: tuple, words: list[str]) -> None:
    with pytest.raises(ValueError) as err:
        patient_arm(*args)
    for word in words:
        assert word in str(err.value)


def test_rescue_dummy_and_segment_errors() -> None:
    with pytest.raises(ValueError, match="forearm_m"):
        rescue_dummy_arm(0.30, 0.30)
    with pytest.raises(ValueError, match="mass_kg"):
        SegmentLoad(-1.0, 0.3, 0.15, 0.01, 0.001)
    with pytest.raises(ValueError, match="com_from_proximal_m"):
        SegmentLoad(1.0, 0.3, 0.9, 0.01, 0.001)
    good = SegmentLoad(1.0, 0.3, 0.15, 0.01, 0.001)
    assert ArmLoad(good, good).total_mass_kg == 2.0
