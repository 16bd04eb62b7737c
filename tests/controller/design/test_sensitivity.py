"""The sensitivity report (``limpact sim sensitivity``): the scalings really change the plant, the
nominal controller is kept, the report's keys and figure, and bad input refused before a run.

Runs are kept cheap (one or two parameters, mostly the locked-motor bandwidth and the cycloid).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pytest

from controller.control.model import ExoModel
from controller.design import experiments as ex
from controller.design import figures
from controller.design import sensitivity as sens
from controller.sim.hydraulics import HydraulicParams
from controller.sim.runner import PlantVariant, build_simulation
from controller.sim.simulator import JOINT_COULOMB_NM, JOINT_DAMPING_NM_S_PER_RAD, SimBackend
from tests.test_cli import _run as _run_cli
from tests.test_cli import assert_refused

matplotlib.use("Agg")


def _strict_json(text: str) -> Any:
    def refuse(name: str) -> Any:
        raise ValueError(f"{name} is not valid JSON")

    return json.loads(text, parse_constant=refuse)


# ------------------------------------------------------------------------ the plant


def test_every_parameter_changes_the_plant_and_scale_one_does_not() -> None:
    nominal = PlantVariant()
    for p in sens.PARAMETERS:
        up = sens.perturbed_plant(p.name, 1.5)
        assert up != nominal and up != PlantVariant(params=HydraulicParams()), p.name
        one = sens.perturbed_plant(p.name, 1.0)
        same_params = one.params in (None, HydraulicParams())
        same_link = one.joint_coulomb_nm in (None, tuple(JOINT_COULOMB_NM.tolist())) and (
            one.joint_damping_nm_s_per_rad in (None, tuple(JOINT_DAMPING_NM_S_PER_RAD.tolist()))
        )
        assert same_params and same_link and one.pressure_max_pa is None, p.name


def test_supply_pressure_keeps_the_orifice_and_raises_the_trip_above_the_device() -> None:
    p0 = HydraulicParams()
    kv0 = p0.valve_max_flow_m3_s / math.sqrt(p0.supply_pressure_pa)
    up = sens.perturbed_plant("supply_pressure", 1.2)
    assert up.params is not None
    assert up.params.supply_pressure_pa == pytest.approx(1.2 * p0.supply_pressure_pa)
    kv = up.params.valve_max_flow_m3_s / math.sqrt(up.params.supply_pressure_pa)
    assert kv == pytest.approx(kv0)
    assert up.pressure_max_pa == pytest.approx(1.1 * 1.2 * p0.supply_pressure_pa)
    assert sens.perturbed_plant("supply_pressure", 0.8).pressure_max_pa is None


def test_link_friction_reaches_the_backend_and_defaults_to_the_constants() -> None:
    doubled = sens.perturbed_plant("link_coulomb", 2.0)
    sim = build_simulation(**doubled.simulation_kwargs())
    assert sim.backend._coulomb == pytest.approx((2.0 * JOINT_COULOMB_NM).tolist())
    assert sim.backend._viscous == pytest.approx(JOINT_DAMPING_NM_S_PER_RAD.tolist())
    plain = SimBackend(ExoModel(0.30, 0.22))
    assert plain._coulomb == JOINT_COULOMB_NM.tolist()
    assert plain._viscous == JOINT_DAMPING_NM_S_PER_RAD.tolist()
    with pytest.raises(ValueError, match=r"joint_coulomb_nm \[1\.0, -1\.0, 0\.0, 0\.0\] is out"):
        SimBackend(ExoModel(0.30, 0.22), joint_coulomb_nm=np.array([1.0, -1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"joint_damping_nm_s_per_rad .* 4 finite values"):
        SimBackend(ExoModel(0.30, 0.22), joint_damping_nm_s_per_rad=np.ones(3))


def test_the_nominal_variant_runs_exactly_the_default_experiment() -> None:
    default = ex.cycloid()
    through_variant = ex.cycloid(plant=PlantVariant())
    assert through_variant["max_tracking_error_mrad"] == default["max_tracking_error_mrad"]


def test_doubled_link_coulomb_friction_raises_the_static_error() -> None:
    nominal = ex.tracking("slow", model_error_seeds=0)
    doubled = ex.tracking(
        "slow", plant=sens.perturbed_plant("link_coulomb", 2.0), model_error_seeds=0
    )
    assert nominal["stable"] and doubled["stable"]
    static0 = [j["static_error_mrad"] for j in nominal["joints"]]
    static2 = [j["static_error_mrad"] for j in doubled["joints"]]
    assert np.mean(static2) > 1.3 * np.mean(static0), (static0, static2)


# ------------------------------------------------------------------------ the report


@pytest.fixture(scope="module")
def valve_flow_report() -> dict[str, Any]:
    return sens.sensitivity(["valve_max_flow"], ["bw3db_10nm", "bw90_10nm"])


def test_more_valve_flow_raises_the_10_nm_bandwidth(valve_flow_report: dict[str, Any]) -> None:
    (row,) = valve_flow_report["parameters"]
    assert row["name"] == "valve_max_flow"
    assert row["low"]["change_pct"]["bw3db_10nm"] < -5.0
    assert row["high"]["change_pct"]["bw3db_10nm"] > 5.0
    nominal = {m["name"]: m["nominal"] for m in valve_flow_report["metrics"]}
    high = row["high"]["values"]["bw3db_10nm"]
    assert row["high"]["change_pct"]["bw3db_10nm"] == pytest.approx(
        100.0 * (high - nominal["bw3db_10nm"]) / nominal["bw3db_10nm"]
    )


def test_report_keys(valve_flow_report: dict[str, Any]) -> None:
    r = valve_flow_report
    assert set(r) == {"delta", "seed", "metrics", "parameters", "runs", "wall_time_s", "prbs"}
    assert r["delta"] == 0.2 and r["runs"] == 3 and r["wall_time_s"] > 0.0
    assert [m["name"] for m in r["metrics"]] == ["bw3db_10nm", "bw90_10nm"]
    assert set(r["metrics"][0]) == {"name", "unit", "description", "nominal"}
    assert r["metrics"][0]["unit"] == "Hz"
    (row,) = r["parameters"]
    assert set(row) == {"name", "description", "low", "high"}
    assert set(row["low"]) == {"scale", "values", "change_pct"}
    assert row["low"]["scale"] == pytest.approx(0.8) and row["high"]["scale"] == pytest.approx(1.2)


def test_delta_zero_changes_nothing() -> None:
    lines: list[str] = []
    r = sens.sensitivity(
        ["motor_friction", "link_coulomb"], ["cycloid_pct", "bw3db_1nm"], delta=0.0,
        progress=lines.append,
    )  # fmt: skip
    assert len(lines) == r["runs"] == 5
    for row in r["parameters"]:
        for side in ("low", "high"):
            assert row[side]["change_pct"] == {"cycloid_pct": 0.0, "bw3db_1nm": 0.0}


def test_names_are_checked_in_order_without_repeats() -> None:
    names = [p.name for p in sens.PARAMETERS]
    assert sens.check_names("parameter", None, names) == names
    assert sens.check_names("parameter", ["leakage", "motor_friction", "leakage"], names) == [
        "motor_friction",
        "leakage",
    ]
    with pytest.raises(ValueError, match=r"parameter 'frcition' is unknown; allowed: motor_"):
        sens.check_names("parameter", ["frcition"], names)


# ------------------------------------------------------------------------ the figure


def _synthetic_result() -> dict[str, Any]:
    changes = {  # parameter -> metric -> (low %, high %)
        "a": {"m1": (-5.0, 4.0), "m2": (1.0, -1.0)},
        "b": {"m1": (20.0, -30.0), "m2": (None, 2.0)},
        "c": {"m1": (0.0, 0.0), "m2": (-8.0, 9.0)},
    }
    return {
        "delta": 0.2,
        "metrics": [
            {"name": "m1", "unit": "mrad", "description": "one", "nominal": 10.0},
            {"name": "m2", "unit": "Hz", "description": "two", "nominal": 50.0},
        ],
        "parameters": [
            {
                "name": p,
                "description": p,
                "low": {"scale": 0.8, "change_pct": {m: v[0] for m, v in ms.items()}},
                "high": {"scale": 1.2, "change_pct": {m: v[1] for m, v in ms.items()}},
            }
            for p, ms in changes.items()
        ],
    }


def test_figure_draws_one_bar_per_parameter_sorted_by_effect() -> None:
    result = _synthetic_result()
    fig = figures.sensitivity_figure(result)
    axes = [ax for ax in fig.axes if ax.get_visible()]
    assert len(axes) == 2
    expected_order = {"m1": ["c", "a", "b"], "m2": ["a", "b", "c"]}  # bottom (smallest) up
    by_name = {r["name"]: r for r in result["parameters"]}
    for ax, metric in zip(axes, ("m1", "m2"), strict=True):
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels == expected_order[metric]
        low, high = ax.containers
        assert len(low) == len(high) == 3
        for side, bars in (("low", low), ("high", high)):
            for label, bar in zip(labels, bars, strict=True):
                want = by_name[label][side]["change_pct"][metric]
                assert bar.get_width() == pytest.approx(0.0 if want is None else want)
                assert bar.get_x() == 0.0
        assert {b.get_facecolor()[:3] for b in low} != {b.get_facecolor()[:3] for b in high}
    assert any(t.get_text().strip() == "n/a" for t in axes[1].texts)
    figures.save(fig, "/dev/null")


# ------------------------------------------------------------------------ command line


def test_cli_json_table_and_plot(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    png = tmp_path / "tornado.png"
    argv = ["sim", "sensitivity", "--param", "valve_bandwidth", "--metric", "bw3db_1nm"]
    code, out, err = _run_cli([*argv, "--json", "--plot", str(png)], capsys)
    assert code == 0, err
    r = _strict_json(out)
    assert [p["name"] for p in r["parameters"]] == ["valve_bandwidth"]
    assert set(r["parameters"][0]["high"]["change_pct"]) == {"bw3db_1nm"}
    assert r["plot"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "[3/3] valve_bandwidth x1.2" in err  # progress goes to stderr
    code, out, err = _run_cli(argv, capsys)  # the same run as a table
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("Sensitivity: each plant parameter x0.8 / x1.2")
    row = next(ln for ln in lines if ln.lstrip().startswith("valve_bandwidth"))
    low, high = (r["parameters"][0][s]["change_pct"]["bw3db_1nm"] for s in ("low", "high"))
    assert row.split()[-1] == f"{low:+.1f}/{high:+.1f}"


@pytest.mark.parametrize(
    ("argv", "must_name"),
    [
        (["--param", "friction"], ["parameter 'friction'", "motor_friction", "supply_pressure"]),
        (["--metric", "speed"], ["metric 'speed'", "track_q1", "cycloid_pct"]),
        (["--delta", "1"], ["delta 1", "0 <= delta < 1"]),
        (["--delta", "-0.2"], ["delta -0.2", "0 <= delta < 1"]),
        (["--delta", "nan"], ["delta", "0 <= delta < 1"]),
        (["--delta", "lots"], ["lots", "float"]),
        (["--plot", "tornado.pdf"], ["tornado.pdf", "FILE.png"]),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_cli_bad_input_is_refused_before_any_run(
    argv: list[str],
    must_name: list[str],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    def no_run(plant: PlantVariant, seed: int) -> dict[str, float | None]:
        raise AssertionError("an experiment ran before the input was checked")

    for name in list(sens.EXPERIMENTS):
        monkeypatch.setitem(sens.EXPERIMENTS, name, no_run)
    assert_refused(*_run_cli(["sim", "sensitivity", *argv], capsys), must_name)


def test_cli_help_names_every_parameter_and_metric(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run_cli(["sim", "sensitivity", "--help"], capsys)
    assert code == 0
    text = " ".join(out.split())
    for name in [p.name for p in sens.PARAMETERS] + [m.name for m in sens.METRICS]:
        assert name in text, name


def test_perturbed_plant_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match=r"parameter 'x' is unknown; allowed: motor_friction"):
        sens.perturbed_plant("x", 1.2)
    with pytest.raises(ValueError, match=r"scale 0 is out of range"):
        sens.perturbed_plant("leakage", 0.0)
    assert dataclasses.is_dataclass(sens.perturbed_plant("leakage", 1.2))
