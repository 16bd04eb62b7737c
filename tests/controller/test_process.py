"""Tests of the torque-loop design as data and of how a controller process gets its design.

The design file round-trips exactly, a bad file is refused naming what is wrong, the shipped
design of the simulated motors is what identification gives today, and a station's TOML names
the design of its own motors.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from controller.control.torque_loop import DESIGN_FORMAT, SmithPredictorDesign, TorqueLoop
from controller.design.bench import default_design
from controller.hw.config import load_daq_config
from controller.process import torque_loop_design
from controller.rt.runtime import RuntimeOptions
from controller.sim.design import SIM_DESIGN_PATH, sim_design

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "daq-station.toml"


def _same(a: SmithPredictorDesign, b: SmithPredictorDesign, rtol: float = 0.0) -> None:
    assert a.delay_ticks == b.delay_ticks and a.valve_limit_v == b.valve_limit_v
    for part in ("controller", "plant_estimate", "filter"):
        sa, sb = getattr(a, part), getattr(b, part)
        for m in ("A", "B", "C", "D"):
            np.testing.assert_allclose(getattr(sa, m), getattr(sb, m), rtol=rtol, atol=0.0)


def test_the_shipped_design_is_what_identification_gives_today() -> None:
    """If the simulated plant or the identification changes, the shipped file must be rewritten
    (``python -m controller.design.bench --write controller/sim/torque_loop_design.json``)."""
    _same(sim_design(), default_design(), rtol=1e-9)
    assert "simulated motors" in sim_design().source


def test_a_design_file_round_trips_exactly(tmp_path: Path) -> None:
    path = sim_design().save(tmp_path / "d.json")
    again = SmithPredictorDesign.load(path)
    _same(again, sim_design())
    # and the loop built from it answers the same, tick for tick
    a, b = TorqueLoop(sim_design()), TorqueLoop(again)
    rng = np.random.default_rng(1)
    for _ in range(200):
        r, tau = rng.normal(size=4), rng.normal(size=4)
        np.testing.assert_array_equal(a.update(r, tau), b.update(r, tau))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(format="other/9"), "has format 'other/9'"),
        (lambda d: d.pop("filter"), "has no 'filter' system"),
        (lambda d: d["controller"].update(A=[[1.0, 2.0]]), "controller has shapes A"),
        (lambda d: d["plant_estimate"].update(dt=0.002), "has dt 0.002 s; allowed: 0.001 s"),
        (lambda d: d["filter"]["C"][0].__setitem__(0, float("nan")), "not finite"),
        (lambda d: d.update(delay_ticks=1.5), "delay_ticks 1.5"),
        (lambda d: d.update(delay_ticks=101), "delay_ticks"),
        (lambda d: d["plant_estimate"].update(D=[[0.5]]), "strictly proper"),
    ],
)
def test_a_bad_design_file_is_refused_naming_the_problem(
    tmp_path: Path, edit: object, message: str
) -> None:
    data = sim_design().as_dict()
    edit(data)  # type: ignore[operator]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SmithPredictorDesign.load(path)


def test_a_missing_or_broken_design_file_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"nope\.json' cannot be read"):
        SmithPredictorDesign.load(tmp_path / "nope.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"x\.json' is not JSON"):
        SmithPredictorDesign.load(tmp_path / "x.json")
    assert json.loads(SIM_DESIGN_PATH.read_text())["format"] == DESIGN_FORMAT


def test_the_sim_backend_gets_the_simulated_motors_design() -> None:
    design, where = torque_loop_design(RuntimeOptions(station="proc-sim"))
    assert design is sim_design()
    assert "simulated motors" in where


def test_a_station_file_names_its_own_design_relative_to_itself(tmp_path: Path) -> None:
    own = sim_design().as_dict()
    own["source"] = "identified on station 2's motors, 2026-12-18"
    (tmp_path / "designs").mkdir()
    (tmp_path / "designs" / "st2.json").write_text(json.dumps(own))
    toml = tmp_path / "st2.toml"
    toml.write_text(EXAMPLE.read_text() + '\n[torque_loop]\ndesign = "designs/st2.json"\n')
    assert load_daq_config(toml).torque_loop_design == tmp_path / "designs" / "st2.json"
    options = RuntimeOptions(station="proc-daq", backend="daq", daq_config=toml)
    design, where = torque_loop_design(options)
    assert design.source == own["source"]
    assert str(tmp_path / "designs" / "st2.json") in where


def test_a_station_file_without_a_design_says_it_runs_on_the_simulated_one() -> None:
    assert load_daq_config(EXAMPLE).torque_loop_design is None
    options = RuntimeOptions(station="proc-daq", backend="daq", daq_config=EXAMPLE)
    design, where = torque_loop_design(options)
    assert design is sim_design()
    assert "names no [torque_loop] design" in where


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ('[torque_loop]\ndesign = ""\n', "torque_loop.design '' is not allowed"),
        ("[torque_loop]\ndesign = 3\n", "torque_loop.design 3 is not allowed"),
        ('[torque_loop]\nfile = "a.json"\n', "unknown key torque_loop.file"),
    ],
)
def test_a_bad_torque_loop_section_is_refused(tmp_path: Path, section: str, message: str) -> None:
    toml = tmp_path / "bad.toml"
    toml.write_text(EXAMPLE.read_text() + "\n" + section)
    with pytest.raises(ValueError, match=message):
        load_daq_config(toml)


def test_limpact_controller_refuses_a_missing_design_in_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    toml = tmp_path / "st3.toml"
    toml.write_text(EXAMPLE.read_text() + '\n[torque_loop]\ndesign = "missing.json"\n')
    limpact = Path(sys.executable).with_name("limpact")
    cmd = [str(limpact), "controller", "--backend", "daq", "--config", str(toml)]
    out = subprocess.run(
        [*cmd, "--station", "proc-missing", "--seconds", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert lines == [
        f"limpact: error: torque-loop design '{tmp_path / 'missing.json'}' cannot be read: "
        "No such file or directory"
    ]


@pytest.mark.parametrize(("setting", "pressure_pa"), [("high", 8.0e6), ("low", 3.5e6)])
def test_the_simulated_pump_runs_at_the_chosen_setting(setting: str, pressure_pa: float) -> None:
    from controller.backend import SensorFrame
    from controller.process import backend_factory

    backend = backend_factory(RuntimeOptions(station="s", sim_supply=setting))()
    frame = SensorFrame()
    backend.read(frame)
    assert frame.supply_pressure_pa == pressure_pa


def test_the_default_simulated_pump_is_at_the_high_setting() -> None:
    assert RuntimeOptions(station="s").sim_supply == "high"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sim_supply": "medium"}, "sim_supply 'medium' is unknown; allowed: high, low"),
        (
            {"sim_supply": "low", "backend": "daq", "daq_config": "x.toml"},
            "sim_supply 'low' is not allowed with backend 'daq'",
        ),
    ],
)
def test_a_bad_simulated_supply_setting_is_refused(kwargs: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RuntimeOptions(station="s", **kwargs)  # type: ignore[arg-type]
