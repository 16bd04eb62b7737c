"""Protocols: validation problems with paths, compilation into programs, and dry-runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.anthropometry import patient_arm
from controller.control.safety import SafetyLimits
from controller.control.tick import Mode
from controller.device import DT_S, N_JOINTS
from controller.protocols.dryrun import dry_run
from controller.protocols.protocol import (
    Block,
    Protocol,
    ProtocolError,
    compile_protocol,
    protocol_mode,
    validate,
)
from controller.protocols.signals import prbs

POSE = (0.35, 0.35, 0.0, 1.0)


def prbs_protocol(**kw) -> Protocol:
    block = Block(
        "torque_prbs",
        joints=(4,),
        amplitude=2.0,
        prbs_bits=8,
        periods=2,
        repetitions=kw.pop("repetitions", 1),
        rest_after_s=0.5,
    )
    return Protocol("prbs", (block,), start_pose_rad=POSE, **kw)


def paths(problems):
    return {p.path for p in problems}


def test_a_valid_protocol_has_no_problems():
    assert validate(prbs_protocol()) == []


@pytest.mark.parametrize(
    ("block", "path", "needle"),
    [
        (Block("torque_prbs", joints=(4,), amplitude=40.0), "blocks[0].amplitude", "36"),
        (Block("torque_prbs", joints=(5,), amplitude=1.0), "blocks[0].joints[0]", "1, 2, 3 or 4"),
        (Block("torque_prbs", joints=(), amplitude=1.0), "blocks[0].joints", "one or more"),
        (
            Block("torque_prbs", joints=(4,), amplitude=1.0, prbs_bits=30),
            "blocks[0].prbs_bits",
            "2 <= x <= 16",
        ),
        (
            Block("torque_prbs", joints=(4,), amplitude=1.0, bit_period_s=0.0015),
            "blocks[0].bit_period_s",
            "whole number",
        ),
        (
            Block("torque_multisine", joints=(2,), amplitude=3.0, f_max_hz=800.0),
            "blocks[0].f_max_hz",
            "500",
        ),
        (
            Block("torque_multisine", joints=(2,), amplitude=3.0, f_min_hz=30.0, f_max_hz=20.0),
            "blocks[0].f_min_hz",
            "< f_max_hz",
        ),
        (
            Block("torque_multisine", joints=(2,), amplitude=3.0, phase="pink"),
            "blocks[0].phase",
            "schroeder or random",
        ),
        (
            Block("ramp_and_hold", joints=(4,), amplitude=0.5, velocity_rad_s=50.0),
            "blocks[0].velocity_rad_s",
            "10 rad/s",
        ),
        (
            Block("ramp_and_hold", joints=(4,), amplitude=2.0, velocity_rad_s=5.0),
            "blocks[0].amplitude",
            "outside the patient's range",
        ),
        (
            Block("cycloid", joints=(1,), amplitude=1.0, period_s=0.1),
            "blocks[0].period_s",
            "peak velocity",
        ),
        (Block("rest", duration_s=-1.0), "blocks[0].duration_s", "0.001 <= x"),
        (Block("wiggle", joints=(1,)), "blocks[0].kind", "one of"),
        (Block("torque_prbs", joints=(4,), amplitude=math.nan), "blocks[0].amplitude", "N m"),
    ],
)
def test_each_problem_names_its_path_value_and_allowed_range(block, path, needle):
    problems = validate(Protocol("p", (block,), start_pose_rad=POSE))
    assert path in paths(problems), [p.as_dict() for p in problems]
    text = " ".join(p.allowed + " " + p.message for p in problems if p.path == path)
    assert needle in text


def test_patient_limits_narrow_what_is_allowed():
    lim = SafetyLimits(torque_limit_nm=(20.0, 20.0, 20.0, 5.0))
    problems = validate(
        prbs_protocol().__class__(
            "p", (Block("torque_prbs", joints=(4,), amplitude=6.0),), start_pose_rad=POSE
        ),
        lim,
    )
    assert paths(problems) == {"blocks[0].amplitude"}
    assert "5 N m" in problems[0].allowed


def test_torque_and_position_blocks_cannot_be_mixed():
    p = Protocol(
        "mix",
        (
            Block("torque_prbs", joints=(4,), amplitude=1.0),
            Block("ramp_and_hold", joints=(4,), amplitude=0.2, velocity_rad_s=5.0),
        ),
        start_pose_rad=POSE,
    )
    problems = validate(p)
    assert paths(problems) == {"blocks[1].kind"}


def test_too_long_a_protocol_is_refused():
    p = Protocol("long", (Block("rest", duration_s=200.0, repetitions=2),), start_pose_rad=POSE)
    assert "blocks" in paths(validate(p))


def test_the_move_from_the_current_pose_counts_toward_the_program_buffer():
    hold = Block("hold", duration_s=298.0)
    p = Protocol("near full", (hold,), start_pose_rad=POSE)
    assert validate(p) == []  # 298 s + 1 s lead/tail fits
    assert compile_protocol(p, current_pose_rad=np.array(POSE)).duration_s <= 300.0
    far = np.array(POSE) + np.array([0.0, 0.0, 0.0, -0.8])  # 0.8 rad away: a ~1.6 s move
    with pytest.raises(ProtocolError) as err:
        compile_protocol(p, current_pose_rad=far)
    (problem,) = err.value.problems
    assert problem.path == "start_pose_rad" and "300 s" in problem.message


def test_compile_refuses_a_protocol_with_problems():
    with pytest.raises(ProtocolError) as err:
        compile_protocol(Protocol("", (Block("torque_prbs", joints=(9,), amplitude=1.0),)))
    assert len(err.value.problems) == 2


def test_torque_program_carries_the_prbs_on_its_joint_only():
    prog = compile_protocol(prbs_protocol(repetitions=2))
    assert prog.mode == Mode.TORQUE
    ev = prog.events
    assert [e.repetition for e in ev] == [0, 1]
    n_block = 2 * (2**8 - 1)
    assert ev[0].duration_s == pytest.approx(n_block * DT_S)
    i0 = round(ev[0].onset_s / DT_S)
    np.testing.assert_array_equal(prog.ref_torque_nm[i0 : i0 + n_block, 3], prbs(8, 2.0, periods=2))
    assert np.all(prog.ref_torque_nm[:, :3] == 0.0)
    # the rest after each repetition and the lead-in/tail carry no torque
    assert np.all(prog.ref_torque_nm[:i0] == 0.0)
    assert prog.duration_s == pytest.approx(0.5 + 2 * (n_block * DT_S + 0.5) + 0.5)


def test_randomised_order_is_seeded_and_recorded():
    blocks = (
        Block("torque_prbs", joints=(1,), amplitude=1.0, prbs_bits=6, repetitions=3),
        Block("torque_multisine", joints=(2,), amplitude=1.0, period_s=1.0, repetitions=3),
    )
    a = compile_protocol(Protocol("r", blocks, randomize_order=True, seed=7))
    b = compile_protocol(Protocol("r", blocks, randomize_order=True, seed=7))
    c = compile_protocol(Protocol("r", blocks, randomize_order=True, seed=8))
    plain = compile_protocol(Protocol("r", blocks))
    assert a.order == b.order and a.order != c.order
    assert sorted(a.order) == sorted(plain.order) == plain.order
    np.testing.assert_array_equal(a.ref_torque_nm, b.ref_torque_nm)


def test_multisine_joints_get_uncorrelated_excitation():
    block = Block(
        "torque_multisine",
        joints=(1, 2),
        amplitude=2.0,
        f_min_hz=0.5,
        f_max_hz=20.0,
        period_s=4.0,
        phase="random",
        periods=2,
    )
    prog = compile_protocol(Protocol("ms", (block,)))
    x, y = prog.ref_torque_nm[:, 0], prog.ref_torque_nm[:, 1]
    assert np.max(np.abs(x)) == pytest.approx(2.0, rel=1e-6)
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.2


def test_position_program_moves_smoothly_from_the_current_pose_to_the_start():
    block = Block("ramp_and_hold", joints=(4,), amplitude=0.5, velocity_rad_s=5.0, hold_s=0.5)
    p = Protocol("stretch", (block,), start_pose_rad=POSE)
    now = np.array([0.30, 0.30, 0.05, 0.8])
    prog = compile_protocol(p, current_pose_rad=now)
    assert protocol_mode(p) == Mode.POSITION and prog.mode == Mode.POSITION
    np.testing.assert_allclose(prog.ref_angle_rad[0], now, atol=1e-12)
    ev = prog.events[0]
    i0 = round(ev.onset_s / DT_S)
    np.testing.assert_allclose(prog.ref_angle_rad[i0], POSE, atol=1e-12)
    # the transfer never exceeds 0.5 rad/s and the ramp reaches 5 rad/s
    v = np.abs(prog.ref_velocity_rad_s)
    assert v[:i0].max() <= 0.5 + 1e-9
    assert v[i0:, 3].max() == pytest.approx(5.0)
    assert prog.ref_angle_rad[:, 3].max() == pytest.approx(POSE[3] + 0.5)
    np.testing.assert_allclose(
        np.diff(prog.ref_angle_rad[:i0], axis=0).max() / DT_S, v[:i0].max(), rtol=0.05
    )


def test_dry_run_predicts_peaks_and_completes_a_safe_protocol():
    prog = compile_protocol(prbs_protocol())
    report = dry_run(prog, load=patient_arm(70.0, 0.30, 0.22))
    assert report.completed and report.trip is None
    q4 = report.joints[3]
    # the PRBS of 2 N m rides on the elbow's gravity torque
    assert 2.0 < q4.peak_torque_nm < 20.0
    assert q4.peak_velocity_rad_s > 0.01
    assert all(j.closest_to_limit_rad > 0 for j in report.joints)
    assert report.simulated_s == pytest.approx(prog.duration_s, abs=0.01)


def test_dry_run_says_where_the_safety_layer_would_trip():
    lim = SafetyLimits(torque_limit_nm=(30.0, 30.0, 30.0, 8.0))
    block = Block("torque_prbs", joints=(4,), amplitude=7.0, prbs_bits=8, periods=2)
    prog = compile_protocol(Protocol("big", (block,), start_pose_rad=POSE), lim)
    report = dry_run(prog, load=patient_arm(70.0, 0.30, 0.22), limits=lim)
    assert not report.completed
    trip = report.trip
    assert trip is not None and trip["fault"] == "TORQUE_LIMIT"
    assert "q4" in trip["description"]
    assert trip["block_index"] == 0 and trip["block"].startswith("torque_prbs")
    assert 0.5 <= trip["time_s"] <= prog.duration_s


def test_program_arrays_have_the_controller_shape():
    prog = compile_protocol(prbs_protocol())
    for arr in (prog.ref_angle_rad, prog.ref_velocity_rad_s, prog.ref_torque_nm):
        assert arr.shape == (prog.n_samples, N_JOINTS) and arr.dtype == np.float64
        assert np.all(np.isfinite(arr))
