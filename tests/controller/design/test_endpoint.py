"""Tests of the endpoint accuracy test (Section V-E, ``controller.design.endpoint``) and of
``limpact sim endpoint``: the SVD line fit against lines and offsets known exactly, the true
device's kinematics against the nominal pinocchio model, the closed-loop test with no model
error (nothing but quantisation and the rail's own stiffness left) and with growing model error,
the JSON the issue promises, and the command line's refusals.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.control.model import ExoModel
from controller.design import endpoint as ep
from controller.device import ENCODER_RAD_PER_PULSE, ROM_MAX_RAD, ROM_MIN_RAD
from tests.test_cli import _run as _run_cli
from tests.test_cli import assert_refused

LINES = 2  # closed-loop lines per run in these tests (about 1.3 s each)


def _strict_json(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"{name} is not valid JSON")

    return json.loads(text, parse_constant=refuse)


# ------------------------------------------------------------------------------ line fit


def test_fit_recovers_a_known_line_exactly() -> None:
    d = np.array([2.0, -1.0, 0.5])
    d /= np.linalg.norm(d)
    c = np.array([0.1, -0.3, 0.25])
    t = np.linspace(-0.1, 0.12, 57)
    fit = ep.fit_line(c + np.outer(t, d))
    assert abs(abs(float(fit.direction @ d)) - 1.0) < 1e-12
    # the centroid lies on the line, at the mean of t
    np.testing.assert_allclose(fit.centre_m, c + t.mean() * d, atol=1e-12)
    assert float(fit.distances_m.max()) < 1e-12
    assert fit.deviation_m < 1e-12


def test_fit_gives_the_std_of_known_perpendicular_offsets() -> None:
    d = np.array([0.0, 0.6, 0.8])
    u = np.array([1.0, 0.0, 0.0])  # normal to d
    w = np.cross(d, u)  # normal to both
    t = np.linspace(-0.1, 0.1, 41)
    a = 1e-3 * (1.0 + 0.5 * np.sin(7.0 * t / 0.1) ** 2)  # offsets 1-1.5 mm
    # Each offset appears once on each side of the line at the same t (and the second half in
    # the other normal direction): the least-squares line is the original one.
    half = t.size // 2
    normal = np.where(np.arange(t.size)[:, None] < half, u, w)
    plus = np.outer(t, d) + a[:, None] * normal
    minus = np.outer(t, d) - a[:, None] * normal
    fit = ep.fit_line(np.vstack([plus, minus]))
    assert abs(abs(float(fit.direction @ d)) - 1.0) < 1e-9
    expected = np.concatenate([a, a])
    np.testing.assert_allclose(np.sort(fit.distances_m), np.sort(expected), atol=1e-12)
    assert fit.deviation_m == pytest.approx(float(np.std(expected)), abs=1e-12)
    assert fit.rms_m == pytest.approx(float(np.sqrt(np.mean(expected**2))), abs=1e-12)
    assert fit.deviation_m > 1e-4  # the offsets really vary: the measure is not trivially 0


@pytest.mark.parametrize(
    "points",
    [np.zeros((1, 3)), np.zeros((5, 2)), np.array([[0.0, 0.0, 0.0], [1.0, math.nan, 0.0]])],
    ids=["one point", "2-D points", "NaN"],
)
def test_fit_refuses_bad_points(points: np.ndarray) -> None:
    with pytest.raises(ValueError, match="allowed"):
        ep.fit_line(points)


# ------------------------------------------------------------------- device and placements


def test_nominal_true_kinematics_equal_the_pinocchio_model() -> None:
    kin = ep.TrueKinematics(0.30, 0.22, None)
    model = ExoModel(0.30, 0.22)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(ROM_MIN_RAD, ROM_MAX_RAD)
        p, jac = kin.wrist(q)
        np.testing.assert_allclose(p, model.wrist_position(q), atol=1e-12)
        np.testing.assert_allclose(jac, model.wrist_jacobian(q), atol=1e-12)


def test_a_longer_true_upper_arm_lowers_the_hanging_wrist_by_that_much() -> None:
    zero = ep.draw_device(np.random.default_rng(0), ep.TOLERANCES.scaled(0.0))
    err = ep.DeviceError(
        upper_arm_m=2e-3,
        forearm_m=0.0,
        axis_offset_m=zero.axis_offset_m,
        axis_tilt_rad=zero.axis_tilt_rad,
        angle_offset_rad=np.array([0.0, 0.0, 0.0, 0.01]),
        angle_scale=zero.angle_scale,
        compliance_m_per_n=0.0,
    )
    p, _ = ep.TrueKinematics(0.30, 0.22, err).wrist(np.zeros(4))
    # 2 mm longer upper arm; the elbow 10 mrad further flexed than measured: forward by
    # 0.22 sin(0.01), up by 0.22 (1 - cos(0.01))
    np.testing.assert_allclose(
        p, [0.22 * math.sin(0.01), 0.0, -0.302 - 0.22 * math.cos(0.01)], atol=1e-12
    )


def test_drawn_devices_stay_within_the_tolerances_and_follow_the_seed() -> None:
    tol = ep.TOLERANCES
    a = ep.draw_device(np.random.default_rng(5), tol)
    b = ep.draw_device(np.random.default_rng(5), tol)
    assert a.describe() == b.describe()
    assert abs(a.upper_arm_m) <= tol.length_m and abs(a.forearm_m) <= tol.length_m
    assert np.all(np.abs(a.axis_offset_m) <= tol.axis_position_m)
    assert np.all(np.abs(a.axis_tilt_rad) <= tol.axis_direction_rad)
    assert np.all(np.abs(a.angle_offset_rad) <= tol.angle_offset_rad)
    assert np.all(np.abs(a.angle_scale) <= tol.angle_scale)
    assert np.any(a.axis_offset_m != 0.0)


def test_rail_placements_are_reachable_inside_the_rom_and_reproducible() -> None:
    kin = ep.TrueKinematics(0.30, 0.22, None)
    rails = ep.rail_placements(6, np.random.default_rng(11), kin)
    again = ep.rail_placements(6, np.random.default_rng(11), kin)
    assert len(rails) == 6
    for r, r2 in zip(rails, again, strict=True):
        np.testing.assert_array_equal(r.centre_m, r2.centre_m)
        assert abs(float(np.linalg.norm(r.direction)) - 1.0) < 1e-12
        lo, hi = ep.RAIL_LENGTH_RANGE_M
        assert lo <= r.length_m <= hi
        # the start pose puts the wrist on the rail's start, with the clearance to the ROM
        p, _ = kin.wrist(r.q_start_rad)
        np.testing.assert_allclose(p, r.point(-0.5 * r.length_m), atol=1e-6)
        assert np.all(r.q_start_rad >= ROM_MIN_RAD + ep.ROM_CLEARANCE_RAD)
        assert np.all(r.q_start_rad <= ROM_MAX_RAD - ep.ROM_CLEARANCE_RAD)
    # placements differ: positions and orientations vary
    dirs = np.array([r.direction for r in rails])
    assert float(np.min(np.abs(dirs @ dirs.T) + 2 * np.eye(6))) < 0.9


# ------------------------------------------------------------------- the closed-loop test


@pytest.fixture(scope="module")
def nominal_ideal() -> dict[str, Any]:
    no_error = ep.TOLERANCES.scaled(0.0)
    return ep.endpoint(lines=LINES, seed=0, tolerances=no_error, ideal_sensors=True)


@pytest.fixture(scope="module")
def default_run() -> dict[str, Any]:
    return ep.endpoint(lines=LINES, seed=0)


def test_no_model_error_and_ideal_sensors_leave_only_quantisation(
    nominal_ideal: dict[str, Any],
) -> None:
    # One encoder pulse at the 0.52 m arm is 0.04 mm; the estimate sees it per joint.
    pulse_mm = 1000.0 * ENCODER_RAD_PER_PULSE * 0.52
    for line in nominal_ideal["lines"]:
        assert line["max_estimate_error_mm"] < 2 * pulse_mm
        # the rail's own finite stiffness lets the true endpoint off the axis by F / k
        assert line["true_path_deviation_mm"] < 0.03
        assert line["deviation_mm"] < 0.03
        assert line["travel_mm"] > 0.7 * line["stroke_mm"]  # the endpoint really moved
    assert nominal_ideal["device_error"]["upper_arm_error_mm"] == 0.0


def test_deviation_grows_with_the_model_error(
    nominal_ideal: dict[str, Any], default_run: dict[str, Any]
) -> None:
    big = ep.endpoint(lines=LINES, seed=0, tolerances=ep.TOLERANCES.scaled(4.0))
    means = [r["deviation_mm"]["mean"] for r in (nominal_ideal, default_run, big)]
    assert means[0] < means[1] < means[2], means
    assert means[2] > 2.0 * means[1]
    # the estimate drifts from the truth by more with more error
    err = [max(ln["max_estimate_error_mm"] for ln in r["lines"]) for r in (default_run, big)]
    assert err[1] > 2.0 * err[0]


def test_result_reports_the_papers_measure_and_band(default_run: dict[str, Any]) -> None:
    r = default_run
    assert r["predicted"] is True and r["closed_loop"] is True
    assert len(r["lines"]) == LINES
    dev = [ln["deviation_mm"] for ln in r["lines"]]
    assert all(isinstance(x, float) and x > 0.0 for x in dev)
    assert r["deviation_mm"]["mean"] == pytest.approx(float(np.mean(dev)))
    assert r["deviation_mm"]["min"] == min(dev) and r["deviation_mm"]["max"] == max(dev)
    assert r["paper"] == {
        "deviation_mm_min": 0.7,
        "deviation_mm_max": 4.3,
        "deviation_mm_mean": 2.4,
        "lines": 28,
    }
    lo, hi = 0.7, 4.3
    assert r["in_paper_band"] == (min(dev) >= lo and max(dev) <= hi)
    assert r["realtime_factor"] > 0.0 and r["runtime_s"] > 0.0


def test_endpoint_refuses_bad_arguments() -> None:
    with pytest.raises(ValueError, match=r"lines 1 is out of range; allowed 2 <= lines"):
        ep.endpoint(lines=1)
    with pytest.raises(ValueError, match=r"seed -1 is out of range; allowed 0 <= seed"):
        ep.endpoint(seed=-1)
    with pytest.raises(ValueError, match=r"error scale -1 is out of range"):
        ep.TOLERANCES.scaled(-1.0)


# ------------------------------------------------------------------------ command line


def test_cli_json_is_strict_and_has_the_promised_keys(
    capsys: pytest.CaptureFixture[str], default_run: dict[str, Any]
) -> None:
    code, out, err = _run_cli(["sim", "endpoint", "--lines", str(LINES), "--json"], capsys)
    assert code == 0, err
    r = _strict_json(out)
    assert r["predicted"] is True
    assert [ln["deviation_mm"] for ln in r["lines"]] == pytest.approx(
        [ln["deviation_mm"] for ln in default_run["lines"]]
    )  # the same seed gives the same result
    assert "paths" not in r


def test_cli_table_and_plot(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    png = tmp_path / "endpoint.png"
    code, out, err = _run_cli(
        ["sim", "endpoint", "--lines", "2", "--seed", "1", "--plot", str(png)], capsys
    )
    assert code == 0, err
    assert "deviation mm" in out and "paper 0.7-4.3 mm" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("argv", "must_name"),
    [
        (["--lines", "1"], ["lines 1", "2 <= lines <= 100"]),
        (["--lines", "101"], ["lines 101", "2 <= lines <= 100"]),
        (["--lines", "-4"], ["lines -4", "2 <= lines"]),
        (["--lines", "many"], ["many", "int"]),
        (["--seed", "-1"], ["seed -1", "0 <= seed"]),
        (["--seed", "1.5"], ["1.5", "int"]),
        (["--plot", "paths.pdf"], ["paths.pdf", "FILE.png"]),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_cli_bad_input_gives_one_line_and_exit_code_2(
    argv: list[str], must_name: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert_refused(*_run_cli(["sim", "endpoint", *argv], capsys), must_name)
