"""The Table III calibration (controller.design.calibrate) and its stored result.

The fit itself takes minutes (``python -m controller.design.calibrate --write ...``); these
tests check its pieces and that the stored result is what its own objective gives.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from controller.design import calibrate as cal
from controller.design import experiments as ex
from controller.sim.hydraulics import HydraulicParams

STORED = Path(__file__).resolve().parents[3] / "controller" / "sim" / "calibration_table_iii.json"


def test_the_factors_scale_exactly_the_fitted_fields_from_their_prior() -> None:
    p0 = HydraulicParams()
    p = cal.params_for({"motor_friction": 2.0, "valve_max_flow": 0.5})
    assert p.breakaway_friction_nm == 2.0 * cal.PRIOR["breakaway_friction_nm"]
    assert p.coulomb_friction_nm == 2.0 * cal.PRIOR["coulomb_friction_nm"]
    assert p.valve_max_flow_m3_s == 0.5 * cal.PRIOR["valve_max_flow_m3_s"]
    assert p.chamber_compliance_m3_per_pa == cal.PRIOR["chamber_compliance_m3_per_pa"]  # x1
    assert p.viscous_friction_nm_s_per_rad == p0.viscous_friction_nm_s_per_rad  # not fitted
    fitted_fields = {f for _n, _w, fields in cal.FITTED for f in fields}
    assert set(cal.PRIOR) == fitted_fields


def test_the_shipped_defaults_are_the_stored_fit() -> None:
    """The plant every other experiment predicts with is the one calibrated on Table III."""
    doc = json.loads(STORED.read_text())
    p0 = HydraulicParams()
    for field, value in doc["values"].items():
        assert getattr(p0, field) == pytest.approx(value, rel=1e-3), field
    assert doc["prior"] == cal.PRIOR


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_a_bad_factor_is_refused_by_name(bad: float) -> None:
    with pytest.raises(ValueError, match=r"factor valve_max_flow .*allowed is a number above 0"):
        cal.params_for({"valve_max_flow": bad})


def test_the_objective_is_the_mean_squared_log_ratio_and_a_missing_one_counts_x10() -> None:
    paper = [ex.PAPER_TABLE_III[a] for a in (1.0, 5.0, 10.0, 15.0, 20.0)]
    assert cal.objective([(float(d), float(n)) for d, n in paper]) == 0.0
    doubled = [(2.0 * d, float(n)) for d, n in paper]
    assert cal.objective(doubled) == pytest.approx(math.log(2.0) ** 2 / 2)
    missing = [(None, float(n)) for d, n in paper]
    assert cal.objective(missing) == pytest.approx(math.log(10.0) ** 2 / 2)


def test_the_stored_fit_is_what_its_objective_gives_and_beats_the_prior() -> None:
    doc = json.loads(STORED.read_text())
    assert doc["format"] == cal.CALIBRATION_FORMAT
    assert set(doc["factors"]) == {name for name, _w, _f in cal.FITTED}
    assert all(0.25 <= f <= 4.0 for f in doc["factors"].values())
    assert doc["objective"] <= doc["objective_prior"]
    # re-run the stored fit's plant under the design identified on it: the same bandwidths
    # and objective (the simulation and the identification are seeded)
    bws = cal.bandwidths_for(doc["factors"])
    assert cal.objective(bws) == pytest.approx(doc["objective"], rel=1e-3)
    for got, stored in zip(bws, doc["bandwidths_hz"], strict=True):
        assert got == pytest.approx(tuple(stored), rel=1e-3)
