"""Acceptance tests of the paper's experiments on the simulated LIMPACT (issue 2).

Every figure is computed by running the experiment; the paper's values come from
``experiments.PAPER_TABLE_III`` / ``PAPER_TABLE_V``. Each experiment runs once per session
(cached), and several tests read its result.
"""

from __future__ import annotations

import functools
import json
import math
from typing import Any

import numpy as np
import pytest

from controller.cli import Parser
from controller.cli.commands import _add_sim_arguments
from controller.control.model import CONTROLLER_MASS_ERROR, GRAVITY_TEST_POSES_RAD, ExoModel
from controller.design import experiments as ex
from controller.device import N_JOINTS

TRACKING_RUNS = [(p, load) for p in ("slow", "fast") for load in ("none", "dummy")]
JOINT_KEYS = {
    "joint",
    "tracking_error_mrad",
    "overshoot_pct",
    "static_error_mrad",
    "settling_time_ms",
    "coupling_error_mrad",
    "coupling_from_joint",
}
BANDWIDTH_AMPLITUDES_NM = [1.0, 5.0, 10.0, 15.0, 20.0]
BANDWIDTH_FACTOR = 1.5


def _strict_json(result: dict[str, Any]) -> Any:
    """Round-trip through JSON, refusing NaN and infinity (they are not JSON)."""
    return json.loads(json.dumps(result, allow_nan=False))


# ------------------------------------------------------------------------------ tracking


@functools.cache
def _tracking(profile: str, load: str) -> dict[str, Any]:
    return ex.tracking(profile, load, model_error_seeds=0)


@pytest.mark.slow
@pytest.mark.parametrize(("profile", "load"), TRACKING_RUNS)
def test_tracking_result_has_the_issue_keys(profile: str, load: str) -> None:
    r = _strict_json(_tracking(profile, load))
    assert {"joints", "realtime_factor"} <= set(r)
    assert [j["joint"] for j in r["joints"]] == list(range(1, N_JOINTS + 1))
    for j in r["joints"]:
        assert set(j) >= JOINT_KEYS
        for key in ("tracking_error_mrad", "overshoot_pct", "static_error_mrad"):
            assert isinstance(j[key], float) and math.isfinite(j[key])
        assert j["coupling_from_joint"] in {1, 2, 3, 4} - {j["joint"]}
    assert r["realtime_factor"] > 0


@pytest.mark.slow
@pytest.mark.parametrize(("profile", "load"), TRACKING_RUNS)
def test_tracking_errors_lie_between_half_the_sim_and_1_5_times_the_experiment(
    profile: str, load: str
) -> None:
    r = _tracking(profile, load)
    paper = ex.PAPER_TABLE_V[profile]
    exp_column = "tracking_error_mrad_exp_dummy" if load == "dummy" else "tracking_error_mrad_exp"
    for i, j in enumerate(r["joints"]):
        sim_value = paper["tracking_error_mrad_sim"][i]
        exp_value = paper[exp_column][i]
        assert sim_value is not None and exp_value is not None
        low, high = 0.5 * sim_value, 1.5 * exp_value
        assert low <= j["tracking_error_mrad"] <= high, (
            f"q{i + 1} {profile}/{load}: {j['tracking_error_mrad']:.1f} mrad not in "
            f"[{low:g}, {high:g}]"
        )


@pytest.mark.slow
@pytest.mark.parametrize(("profile", "load"), TRACKING_RUNS)
def test_tracking_is_stable_without_much_overshoot(profile: str, load: str) -> None:
    r = _tracking(profile, load)
    assert r["stable"] is True
    for j in r["joints"]:
        assert j["overshoot_pct"] <= 10.0, f"q{j['joint']}: {j['overshoot_pct']:.1f} %"


@pytest.mark.slow
def test_tracking_is_harder_fast_and_with_the_dummy() -> None:
    # sanity of the metrics: on every joint the fast profile errs more than the slow one
    for load in ("none", "dummy"):
        slow = _tracking("slow", load)["joints"]
        fast = _tracking("fast", load)["joints"]
        for s, f in zip(slow, fast, strict=True):
            assert f["tracking_error_mrad"] > s["tracking_error_mrad"]
    bare = _tracking("fast", "none")["joints"]
    dummy = _tracking("fast", "dummy")["joints"]
    for n, d in zip(bare, dummy, strict=True):
        assert d["tracking_error_mrad"] >= n["tracking_error_mrad"]


# ----------------------------------------------------------------------- torque bandwidth


@pytest.fixture(scope="module")
def bandwidth() -> dict[str, Any]:
    result, _frfs = ex.torque_bandwidth()
    return result


@pytest.mark.slow
def test_torque_bandwidth_json_shape(bandwidth: dict[str, Any]) -> None:
    r = _strict_json(bandwidth)
    assert [a["amplitude_nm"] for a in r["amplitudes"]] == BANDWIDTH_AMPLITUDES_NM
    for a in r["amplitudes"]:
        assert {"amplitude_nm", "bandwidth_3db_hz", "bandwidth_90deg_hz"} <= set(a)
    assert {"phase_margin_deg", "gain_margin_db", "bandwidth_hz"} <= set(r["design"])
    # the defaults are the paper's excitation: 14-bit PRBS, 5 repetitions
    assert r["prbs"]["bits"] == 14
    assert r["prbs"]["repetitions"] == 5


@pytest.mark.slow
def test_torque_bandwidths_are_within_a_factor_1_5_of_table_iii(
    bandwidth: dict[str, Any],
) -> None:
    for a in bandwidth["amplitudes"]:
        paper_3db, paper_90 = ex.PAPER_TABLE_III[a["amplitude_nm"]]
        pairs = ((a["bandwidth_3db_hz"], paper_3db), (a["bandwidth_90deg_hz"], paper_90))
        for ours, paper in pairs:
            assert ours is not None
            assert paper / BANDWIDTH_FACTOR <= ours <= paper * BANDWIDTH_FACTOR, (
                f"{a['amplitude_nm']:g} Nm: {ours:.1f} Hz vs paper {paper:g} Hz"
            )


@pytest.mark.slow
def test_torque_bandwidth_changes_with_amplitude(bandwidth: dict[str, Any]) -> None:
    bw3 = {a["amplitude_nm"]: a["bandwidth_3db_hz"] for a in bandwidth["amplitudes"]}
    bw90 = {a["amplitude_nm"]: a["bandwidth_90deg_hz"] for a in bandwidth["amplitudes"]}
    # friction makes the 1 N m response clearly slower than the 5 and 10 N m ones
    assert bw3[1.0] < 0.8 * min(bw3[5.0], bw3[10.0])
    assert bw90[1.0] < 0.8 * min(bw90[5.0], bw90[10.0])
    # and the spread over the amplitudes is more than a few Hz (the plant is nonlinear)
    assert max(bw3.values()) - min(bw3.values()) > 5.0
    assert max(bw90.values()) - min(bw90.values()) > 5.0


@pytest.mark.slow
def test_designed_torque_loop_has_safe_margins(bandwidth: dict[str, Any]) -> None:
    d = bandwidth["design"]
    assert d["phase_margin_deg"] is not None and d["phase_margin_deg"] >= 45.0
    gm = math.inf if d["gain_margin_db"] is None else d["gain_margin_db"]  # None: infinite
    assert gm >= 6.0


# -------------------------------------------------------------------------------- gravity


@pytest.fixture(scope="module")
def gravity() -> dict[str, Any]:
    return ex.gravity()


def test_gravity_wrist_force_without_compensation(gravity: dict[str, Any]) -> None:
    r = _strict_json(gravity)
    assert 39.0 <= r["without"]["mean_n"] <= 51.0


def test_model_errors_are_seeded_bounded_and_differ_between_seeds() -> None:
    a, b = ex.model_error(3), ex.model_error(3)
    assert a == b  # the same seed, the same error, on every machine
    errors = [ex.model_error(k) for k in range(40)]
    masses = np.array([list(e.mass_scale.values()) for e in errors])
    k = np.array([e.stiffness_scale for e in errors])
    assert list(errors[0].mass_scale) == list(CONTROLLER_MASS_ERROR)
    assert masses.min() >= 0.7 and masses.max() <= 1.3 and k.min() >= 0.85 and k.max() <= 1.15
    assert 0.06 < float(masses.std()) < 0.14 and 0.03 < float(k.std()) < 0.07
    assert len({tuple(m) for m in masses}) == 40
    with pytest.raises(ValueError, match="model error seed -1"):
        ex.model_error(-1)


def test_a_controller_that_overrates_its_springs_under_compensates_in_proportion() -> None:
    # It reads 10 % more torque than the springs give, so they give G / 1.1: the wrist carries
    # 1 - 1 / 1.1 = 9.1 % of what it carries without compensation.
    exo = ExoModel(0.30, 0.22)
    q = GRAVITY_TEST_POSES_RAD[0]
    kw: dict[str, Any] = {"seed": 0, "plant": None, "mass_scale": {}}
    without = ex._held_wrist_force(exo, q, compensate=False, stiffness_scale=None, **kw)
    exact = ex._held_wrist_force(exo, q, compensate=True, stiffness_scale=None, **kw)
    over = ex._held_wrist_force(exo, q, compensate=True, stiffness_scale=np.full(4, 1.1), **kw)
    assert abs(exact) < 0.5
    assert over - exact == pytest.approx(without * (1 - 1 / 1.1), rel=0.15)


def test_gravity_seeded_model_error_spreads_the_force_it_leaves(gravity: dict[str, Any]) -> None:
    r = _strict_json(gravity)
    me = r["with_model_error"]
    assert me["seeds"] == ex.MODEL_ERROR_SEEDS and me["predicted"] is True
    values = np.asarray(me["per_seed_pose_n"])
    assert values.shape == (ex.MODEL_ERROR_SEEDS, len(GRAVITY_TEST_POSES_RAD))
    assert me["mean_n"] == pytest.approx(values.mean(), abs=0.01)
    # each seed's error leaves its own force; together far more spread than one fixed error,
    # and still far less force than without compensation
    assert len(set(me["per_seed_mean_n"])) == ex.MODEL_ERROR_SEEDS
    assert me["std_n"] > 5 * r["with"]["std_n"]
    assert float(np.abs(values).max()) < 0.3 * r["without"]["mean_n"]
    assert [e["seed"] for e in me["errors"]] == list(range(ex.MODEL_ERROR_SEEDS))


def test_gravity_model_error_seeds_are_0_to_64_and_0_leaves_the_part_out() -> None:
    with pytest.raises(ValueError, match="model-error-seeds 65"):
        ex.gravity(model_error_seeds=65)
    r = ex.gravity(model_error_seeds=0)
    assert "with_model_error" not in r and {"without", "with"} <= set(r)


@pytest.mark.slow
def test_tracking_reports_its_spread_over_the_model_error_seeds() -> None:
    r = _strict_json(ex.tracking("slow", model_error_seeds=2))
    me = r["with_model_error"]
    assert me["seeds"] == 2 and me["predicted"] is True and me["stable"] == [True, True]
    assert [e["seed"] for e in me["errors"]] == [0, 1]
    assert [j["joint"] for j in me["joints"]] == [1, 2, 3, 4]
    nominal = {j["joint"]: j for j in r["joints"]}
    changed = 0
    for j in me["joints"]:
        for key in ("tracking_error_mrad", "overshoot_pct", "static_error_mrad"):
            m = j[key]
            assert m["min"] <= m["median"] <= m["max"] and len(m["per_seed"]) == 2
            assert min(m["per_seed"]) == pytest.approx(m["min"], abs=1e-3)
        # a controller whose masses and springs are off leaves other errors than one that knows
        # the plant; still of the same order (nothing trips, nothing runs away)
        static = j["static_error_mrad"]["per_seed"]
        changed += any(abs(v - nominal[j["joint"]]["static_error_mrad"]) > 0.05 for v in static)
        assert j["tracking_error_mrad"]["max"] < 3 * nominal[j["joint"]]["tracking_error_mrad"]
    assert changed >= 2, me["joints"]
    # the nominal run is the one the table always had: the same as without the seeds
    assert r["joints"] == _tracking("slow", "none")["joints"]


def test_tracking_model_error_seeds_are_0_to_64_and_the_cli_default_is_the_functions() -> None:
    with pytest.raises(ValueError, match="model-error-seeds 65"):
        ex.tracking(model_error_seeds=65)
    parser = Parser(prog="limpact")
    _add_sim_arguments(parser)
    args = parser.parse_args(["tracking"])
    assert args.model_error_seeds == ex.TRACKING_MODEL_ERROR_SEEDS > 0


def test_gravity_wrist_force_with_compensation(gravity: dict[str, Any]) -> None:
    r = _strict_json(gravity)
    assert abs(r["with"]["mean_n"]) <= 2.0
    assert r["with"]["std_n"] <= 8.0
    # compensation removes most of the force in every pose, not only on average
    for without, with_ in zip(r["without"]["per_pose_n"], r["with"]["per_pose_n"], strict=True):
        assert abs(with_) < 0.2 * abs(without)


# -------------------------------------------------------------------------------- cycloid


@pytest.fixture(scope="module")
def cycloid() -> dict[str, Any]:
    return ex.cycloid(4, 1.3, 6.5)


def test_cycloid_tracking_error_is_within_the_papers_7_percent(cycloid: dict[str, Any]) -> None:
    r = _strict_json(cycloid)
    assert r["joint"] == 4
    assert r["max_tracking_error_pct"] <= 7.0
    # the percentage is the error over the amplitude
    assert r["max_tracking_error_pct"] == pytest.approx(
        100.0 * r["max_tracking_error_mrad"] / 1000.0 / 1.3
    )


def test_cycloid_really_reaches_6_5_rad_per_s(cycloid: dict[str, Any]) -> None:
    assert cycloid["period_s"] == pytest.approx(2 * 1.3 / 6.5, abs=1e-3)
    assert cycloid["peak_measured_velocity_rad_s"] == pytest.approx(6.5, rel=0.1)


def test_cycloid_peak_velocity_follows_the_request() -> None:
    # a slower request gives a slower measured peak: the figure above is not a constant
    slow = ex.cycloid(4, 1.3, 3.0)
    assert slow["peak_measured_velocity_rad_s"] == pytest.approx(3.0, rel=0.1)


# ---------------------------------------------------------------------------- provenance


@pytest.mark.slow
def test_every_result_says_whether_it_was_calibrated_on_or_predicted(
    bandwidth: dict[str, Any], gravity: dict[str, Any], cycloid: dict[str, Any]
) -> None:
    results = {
        "tracking": _tracking("slow", "none"),
        "torque-bandwidth": bandwidth,
        "gravity": gravity,
        "cycloid": cycloid,
    }
    for name, r in results.items():
        r = _strict_json(r)
        assert isinstance(r["predicted"], bool), name
        # calibrated on it exactly where docs/plant.md says a parameter was chosen on it
        assert r["predicted"] is (name not in ex.CALIBRATED_ON), name
        assert (r["calibrated_on"] is None) is r["predicted"], name
    assert not results["tracking"]["predicted"] and results["cycloid"]["predicted"]
