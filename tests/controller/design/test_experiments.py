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

import pytest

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
    return ex.tracking(profile, load)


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
