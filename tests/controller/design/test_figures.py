"""The figures of ``limpact sim tracking|gravity|cycloid --plot``: what each draws is the run's
data (checked on the figure's lines, not on pixels), the paper's values are drawn beside it,
the CLI writes a PNG and leaves the traces out of its JSON, and a bad plot name is refused
before the experiment runs."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pytest

from controller.design import experiments as ex
from controller.design import figures
from controller.design.identify import FrequencyResponse
from tests.test_cli import _run as _run_cli
from tests.test_cli import assert_refused

matplotlib.use("Agg")

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cycloid_run() -> dict[str, Any]:
    return ex.cycloid(4, 0.8, 4.0, keep_traces=True)


def _lines(ax: Any) -> list[np.ndarray]:
    return [np.asarray(line.get_ydata(), dtype=float) for line in ax.get_lines()]


def test_cycloid_traces_are_the_runs_and_agree_with_its_metrics(
    cycloid_run: dict[str, Any],
) -> None:
    tr = cycloid_run["traces"]
    n = tr["t_s"].size
    assert tr["ref_q_rad"].shape == tr["q_rad"].shape == (n, 4)
    assert tr["t_s"][0] == 0.0 and np.all(np.diff(tr["t_s"]) > 0)
    # the moving joint's reference spans the amplitude; the largest error is the metric's
    ref4 = tr["ref_q_rad"][:, 3]
    assert ref4.max() - ref4.min() == pytest.approx(0.8, abs=1e-9)
    err = np.abs(tr["ref_q_rad"][300:, 3] - tr["q_rad"][300:, 3])
    assert 1000.0 * err.max() == pytest.approx(cycloid_run["max_tracking_error_mrad"], rel=1e-9)
    assert "traces" not in ex.cycloid(4, 0.8, 4.0)


def test_cycloid_figure_draws_reference_measured_and_the_papers_band(
    cycloid_run: dict[str, Any],
) -> None:
    fig = figures.cycloid_figure(cycloid_run)
    top, bottom = fig.axes
    tr = cycloid_run["traces"]
    ref, measured = _lines(top)
    np.testing.assert_allclose(ref, np.rad2deg(tr["ref_q_rad"][:, 3]))
    np.testing.assert_allclose(measured, np.rad2deg(tr["q_rad"][:, 3]))
    band = 10.0 * 7.0 * 0.8  # 7 % of 0.8 rad, in mrad
    ys = _lines(bottom)
    assert [float(y[0]) for y in ys[:2]] == pytest.approx([band, -band])
    np.testing.assert_allclose(ys[2], 1000.0 * (tr["ref_q_rad"][:, 3] - tr["q_rad"][:, 3]))
    legend = bottom.get_legend()
    assert legend is not None and "7 %" in legend.get_texts()[0].get_text()


def _synthetic_tracking() -> dict[str, Any]:
    t = np.arange(0, 2.0, 0.001)
    ref = np.column_stack([np.sin(t * (k + 1)) for k in range(4)])
    q = ref - 0.01 * np.arange(1, 5)
    rows = [
        {"joint": j + 1, "tracking_error_mrad": 10.0 * (j + 1), "paper_tracking_error_mrad_exp": p}
        for j, p in enumerate([50, 20, None, 14])
    ]
    return {
        "profile": "slow",
        "load": "dummy",
        "joints": rows,
        "traces": {"t_s": t, "ref_q_rad": ref, "q_rad": q},
    }


def test_tracking_figure_has_every_joints_angle_and_error_with_the_papers_maximum() -> None:
    r = _synthetic_tracking()
    fig = figures.tracking_figure(r)
    angles, *errors = fig.axes
    assert len(errors) == 4
    drawn = _lines(angles)
    for j in range(4):  # reference then measured, per joint
        np.testing.assert_allclose(drawn[2 * j], np.rad2deg(r["traces"]["ref_q_rad"][:, j]))
        np.testing.assert_allclose(drawn[2 * j + 1], np.rad2deg(r["traces"]["q_rad"][:, j]))
    assert "dummy" in angles.get_title()
    for j, (ax, paper) in enumerate(zip(errors, [50, 20, None, 14], strict=True)):
        error, *band = _lines(ax)
        np.testing.assert_allclose(error, 1000.0 * 0.01 * (j + 1))
        # no experimental value: no band, only the error
        assert [float(y[0]) for y in band] == ([] if paper is None else [paper, -paper])
    assert "max 30.0 mrad" in " ".join(t.get_text() for t in errors[2].texts)


def test_gravity_figure_draws_every_pose_and_both_means() -> None:
    r = {
        "without": {"mean_n": 44.0, "std_n": 7.0, "per_pose_n": [40.0, 44.0, 48.0]},
        "with": {"mean_n": 1.0, "std_n": 0.5, "per_pose_n": [0.5, 1.0, 1.5]},
        "paper": {"without": {"mean_n": 45.0, "std_n": 6.0}, "with": {"mean_n": 1.0, "std_n": 8.0}},
        "controller_mass_error": {"upper_arm": 1.1, "forearm": 0.9},
    }
    fig = figures.gravity_figure(r)
    (ax,) = fig.axes
    offsets = [np.asarray(c.get_offsets(), dtype=float) for c in ax.collections]
    points = [o[:, 1].tolist() for o in offsets if o.size]
    assert [40.0, 44.0, 48.0] in points and [0.5, 1.0, 1.5] in points
    # the means (ours and the paper's) are error bars: their markers sit at the means
    containers: list[Any] = list(ax.containers)
    bars = [c.lines[0].get_ydata()[0] for c in containers]
    assert sorted(bars) == [1.0, 1.0, 44.0, 45.0]
    assert "upper arm x1.1" in " ".join(t.get_text() for t in ax.texts)
    assert [t.get_text() for t in ax.get_xticklabels()] == [
        "without compensation",
        "with compensation",
    ]


def test_gravity_figure_adds_the_seeded_model_error_per_seed_and_pose() -> None:
    r = {
        "without": {"mean_n": 44.0, "std_n": 7.0, "per_pose_n": [40.0, 44.0, 48.0]},
        "with": {"mean_n": 1.0, "std_n": 0.5, "per_pose_n": [0.5, 1.0, 1.5]},
        "with_model_error": {
            "seeds": 2,
            "mean_n": -0.5,
            "std_n": 3.0,
            "per_seed_pose_n": [[2.0, 3.0, 4.0], [-3.0, -4.0, -5.0]],
        },
        "paper": {"without": {"mean_n": 45.0, "std_n": 6.0}, "with": {"mean_n": 1.0, "std_n": 8.0}},
    }
    (ax,) = figures.gravity_figure(r).axes
    points = [np.asarray(c.get_offsets(), dtype=float)[:, 1].tolist() for c in ax.collections]
    assert [2.0, 3.0, 4.0] in points and [-3.0, -4.0, -5.0] in points
    bars = sorted(c.lines[0].get_ydata()[0] for c in ax.containers)
    assert bars == [-0.5, 1.0, 1.0, 1.0, 44.0, 45.0]  # ours and the paper's, three columns
    labels = [t.get_text() for t in ax.get_xticklabels()]
    assert labels[-1] == "with, seeded model\nerror (2 seeds)"


def test_bandwidth_figure_marks_the_papers_bandwidths_in_each_amplitudes_colour() -> None:
    f = np.logspace(0, 2.5, 200)
    frfs = {
        a: FrequencyResponse(f, 1.0 / (1.0 + 1j * f / fc), np.ones_like(f))
        for a, fc in ((1.0, 50.0), (5.0, 120.0))
    }
    fig = figures.bandwidth_figure(frfs, {1.0: (54.0, 37.0), 5.0: (138.0, 74.0)})
    gain, phase, coherence = fig.axes
    curves = [ln for ln in gain.get_lines() if len(ln.get_xdata()) > 1]
    assert len(curves) == 2 + 1  # one per amplitude and the -3 dB line
    marks = [(ln.get_xdata()[0], ln.get_ydata()[0], ln.get_color()) for ln in gain.get_lines()
             if ln.get_marker() == "v" and len(ln.get_xdata()) == 1]  # fmt: skip
    assert [(x, y) for x, y, _ in marks] == [(54.0, -3.0), (138.0, -3.0)]
    assert [c for *_, c in marks] == [curves[0].get_color(), curves[1].get_color()]
    pmarks = [(ln.get_xdata()[0], ln.get_ydata()[0]) for ln in phase.get_lines()
              if ln.get_marker() == "v"]  # fmt: skip
    assert pmarks == [(37.0, -90.0), (74.0, -90.0)]
    # the curves are the responses' (smoothed): a first-order lag crosses -3 dB near fc
    g = np.asarray(curves[0].get_ydata(), dtype=float)
    x = np.asarray(curves[0].get_xdata(), dtype=float)
    assert float(np.interp(3.0, -g, x)) == pytest.approx(50.0, rel=0.05)
    assert all(np.allclose(ln.get_ydata(), 1.0) for ln in coherence.get_lines())


def test_a_figure_without_traces_is_refused_in_words() -> None:
    with pytest.raises(ValueError, match=r"keep_traces=True"):
        figures.tracking_figure({"joints": []})


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "cycloid", "--joint", "4", "--amplitude", "0.5", "--max-velocity", "2"],
        ["sim", "gravity", "--model-error-seeds", "2"],
        ["sim", "tracking", "--profile", "fast", "--model-error-seeds", "1"],
    ],
    ids=["cycloid", "gravity", "tracking"],
)
def test_cli_plot_writes_a_png_and_keeps_traces_out_of_the_json(
    argv: list[str], capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    png = tmp_path / "figure.png"
    code, out, err = _run_cli([*argv, "--plot", str(png), "--json"], capsys)
    assert code == 0, err
    r = json.loads(out)
    assert r["plot"] == str(png) and "traces" not in r
    data = png.read_bytes()
    assert data[:8] == PNG and len(data) > 20_000  # a drawn figure, not an empty canvas
    assert all(math.isfinite(v) for v in _numbers(r))


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _numbers(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _numbers(v)]
    return [float(obj)] if isinstance(obj, int | float) and not isinstance(obj, bool) else []


@pytest.mark.parametrize("experiment", ["tracking", "torque-bandwidth", "gravity", "cycloid"])
@pytest.mark.parametrize(
    ("plot", "must_name"),
    [
        ("figure.pdf", ["figure.pdf", "FILE.png"]),
        ("/no/such/folder/f.png", ["/no/such/folder", "existing folder"]),
    ],
    ids=["not-png", "no-folder"],
)
def test_cli_bad_plot_name_is_refused_before_the_run(
    experiment: str,
    plot: str,
    must_name: list[str],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def never(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("the experiment ran before the plot name was checked")

    for name in ("tracking", "torque_bandwidth", "gravity", "cycloid"):
        monkeypatch.setattr(ex, name, never)
    assert_refused(*_run_cli(["sim", experiment, "--plot", plot], capsys), must_name)


def test_the_text_output_says_whether_the_figure_is_a_prediction(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, out, err = _run_cli(
        ["sim", "cycloid", "--joint", "4", "--amplitude", "0.5", "--max-velocity", "2"], capsys
    )
    assert code == 0, err
    assert out.splitlines()[-1] == "predicted: yes, nothing was calibrated on this experiment"
    code, out, err = _run_cli(["sim", "gravity", "--model-error-seeds", "2"], capsys)
    assert code == 0, err
    assert out.splitlines()[-1] == f"predicted: no, calibrated on it: {ex.CALIBRATED_ON['gravity']}"
    # the seeded model error's row is a prediction, and says so
    assert "with, seeded model error (2 seeds)" in out
    assert "(a prediction: nothing was chosen on it)" in out
