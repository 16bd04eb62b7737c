"""Fit the plant's unpublished hydraulic parameters on Table III alone (scipy.optimize).

Three global parameters of the simulated motors are not in the paper: the vane motor's
friction (breakaway and Coulomb together), the valve's flow at full stroke, and the oil's
compliance in hoses and chambers. This module fits them, as factors on the hand-chosen prior
values (:data:`PRIOR`), to the ten bandwidths of Table III (-3 dB and -90 deg at 1, 5, 10, 15
and 20 N m). The objective is the mean squared natural-log ratio of simulated to published
bandwidth; a bandwidth that is not found counts as a factor of 10 off. Each evaluation does
what the lab does with a motor: it identifies the candidate plant and designs the torque loop
on it (:func:`controller.design.bench.default_design`), then runs the torque-bandwidth
experiment (:func:`controller.design.experiments.torque_bandwidth`) under that design, with a
13-bit PRBS averaged over 2 periods (the sensitivity report's,
:mod:`controller.design.sensitivity`). The search is Nelder-Mead over the factors'
logarithms, each bounded to x0.25 .. x4.

``python -m controller.design.calibrate --write controller/sim/calibration_table_iii.json``
runs the fit (about 60-100 evaluations, several minutes) and stores the result as data: the
factors, the fitted values, the objective at the fit and at the prior, and the bandwidths at
both. The shipped defaults of :class:`~controller.sim.hydraulics.HydraulicParams` are the
fitted values (a test holds them to the stored file), so the other experiments (Table V, the
gravity, cycloid and endpoint tests) are predictions of the calibrated plant.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from controller.design import experiments as ex
from controller.sim.hydraulics import HydraulicParams
from controller.sim.runner import PlantVariant

__all__ = [
    "CALIBRATION_FORMAT",
    "FITTED",
    "bandwidths_for",
    "fit_table_iii",
    "objective",
    "params_for",
]

CALIBRATION_FORMAT = "limpact-table-iii-calibration/2"
#: The hand-chosen values the fit starts from and scales (chosen while looking at Table III,
#: before the fit; the shipped HydraulicParams defaults are the fit's values).
PRIOR: dict[str, float] = {
    "breakaway_friction_nm": 1.0,
    "coulomb_friction_nm": 0.8,
    "valve_max_flow_m3_s": 5.5e-4,
    "chamber_compliance_m3_per_pa": 1.5e-13,
}
#: The fitted parameters: name, what it is, and the HydraulicParams fields it scales.
FITTED: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    (
        "motor_friction",
        "vane motor breakaway and Coulomb friction",
        ("breakaway_friction_nm", "coulomb_friction_nm"),
    ),
    ("valve_max_flow", "valve flow at full stroke", ("valve_max_flow_m3_s",)),
    (
        "chamber_compliance",
        "oil compliance of hoses and chambers",
        ("chamber_compliance_m3_per_pa",),
    ),
)
_AMPLITUDES_NM = (1.0, 5.0, 10.0, 15.0, 20.0)
_MISSING_LOG_ERROR = math.log(10.0)
_BOUND = math.log(4.0)


def params_for(factors: dict[str, float]) -> HydraulicParams:
    """The hydraulics with each fitted parameter its :data:`PRIOR` value times its factor (the
    other fields the shipped defaults)."""
    changes: dict[str, Any] = {}
    for name, _what, fields in FITTED:
        f = float(factors.get(name, 1.0))
        if not (math.isfinite(f) and f > 0.0):
            raise ValueError(f"factor {name} {factors.get(name)!r}: allowed is a number above 0")
        for field in fields:
            changes[field] = PRIOR[field] * f
    return dataclasses.replace(HydraulicParams(), **changes)


def bandwidths_for(factors: dict[str, float]) -> list[tuple[float | None, float | None]]:
    """The (-3 dB, -90 deg) bandwidths in Hz at each Table III amplitude for these factors,
    each plant under the torque-loop design identified on it."""
    from controller.design.bench import default_design

    params = params_for(factors)
    plant = PlantVariant(params=params, design=default_design(params))
    result, _frfs = ex.torque_bandwidth(_AMPLITUDES_NM, nbits=13, repetitions=2, plant=plant)
    return [(a["bandwidth_3db_hz"], a["bandwidth_90deg_hz"]) for a in result["amplitudes"]]


def objective(bandwidths: list[tuple[float | None, float | None]]) -> float:
    """Mean squared log ratio of the bandwidths to Table III's (a missing one: x10 off)."""
    errors = []
    for amp, pair in zip(_AMPLITUDES_NM, bandwidths, strict=True):
        for sim, paper in zip(pair, ex.PAPER_TABLE_III[amp], strict=True):
            errors.append(_MISSING_LOG_ERROR if not sim else math.log(sim / paper))
    return float(np.mean(np.square(errors)))


def fit_table_iii(
    *, max_evaluations: int = 100, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the fit; return the result document (see the module docstring)."""
    from scipy.optimize import minimize

    names = [name for name, _what, _fields in FITTED]
    seen: dict[tuple[float, ...], tuple[float, list[tuple[float | None, float | None]]]] = {}
    started = time.perf_counter()

    def evaluate(x: np.ndarray) -> float:
        x = np.clip(x, -_BOUND, _BOUND)
        key = tuple(round(float(v), 9) for v in x)
        if key not in seen:
            factors = dict(zip(names, np.exp(x).tolist(), strict=True))
            bws = bandwidths_for(factors)
            seen[key] = (objective(bws), bws)
            if progress is not None:
                shown = ", ".join(f"{n} x{f:.3f}" for n, f in factors.items())
                progress(
                    f"[{len(seen)}] {shown}: objective {seen[key][0]:.4f} "
                    f"({time.perf_counter() - started:.0f} s so far)"
                )
        return seen[key][0]

    x0 = np.zeros(len(names))
    prior = evaluate(x0)
    prior_bws = seen[tuple(0.0 for _ in names)][1]
    res = minimize(
        evaluate,
        x0,
        method="Nelder-Mead",
        options={
            "maxfev": max_evaluations,
            "xatol": 0.01,
            "fatol": 1e-4,
            # steps of x1.35 from the prior values (the default simplex starts too small
            # around zero logs to leave them)
            "initial_simplex": np.vstack([x0, x0 + 0.3 * np.eye(len(names))]),
        },
    )
    best_x = np.clip(res.x, -_BOUND, _BOUND)
    best_key = tuple(round(float(v), 9) for v in best_x)
    best = evaluate(best_x)
    factors = dict(zip(names, np.exp(best_x).tolist(), strict=True))
    fitted = params_for(factors)
    return {
        "format": CALIBRATION_FORMAT,
        "fitted_on": "Table III: -3 dB and -90 deg bandwidths at 1, 5, 10, 15, 20 N m",
        "prbs": {"bits": 13, "periods_averaged": 2},
        "method": "scipy.optimize.minimize Nelder-Mead on log factors, bounded x0.25..x4; "
        "each candidate plant under the torque-loop design identified on it",
        "prior": dict(PRIOR),
        "evaluations": len(seen),
        "converged": bool(res.success),
        "factors": factors,
        "values": {
            field: getattr(fitted, field) for _name, _what, fields in FITTED for field in fields
        },
        "objective": best,
        "objective_prior": prior,
        "rms_log_error": math.sqrt(best),
        "rms_log_error_prior": math.sqrt(prior),
        "amplitudes_nm": list(_AMPLITUDES_NM),
        "bandwidths_hz": seen[best_key][1],
        "bandwidths_prior_hz": prior_bws,
        "paper_hz": [list(ex.PAPER_TABLE_III[a]) for a in _AMPLITUDES_NM],
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m controller.design.calibrate --write FILE [--max-evaluations N]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m controller.design.calibrate")
    parser.add_argument("--write", required=True, metavar="FILE.json")
    parser.add_argument("--max-evaluations", type=int, default=100)
    args = parser.parse_args(argv)
    out = Path(args.write)
    if out.suffix != ".json" or not out.parent.is_dir():
        parser.error(f"--write {args.write}: allowed is a .json file in an existing folder")
    if not 5 <= args.max_evaluations <= 1000:
        parser.error(f"--max-evaluations {args.max_evaluations}: allowed is 5 to 1000")
    doc = fit_table_iii(
        max_evaluations=args.max_evaluations,
        progress=lambda line: print(f"calibrate: {line}", file=sys.stderr, flush=True),
    )
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(
        f"wrote {out}: factors "
        + ", ".join(f"{k} x{v:.3f}" for k, v in doc["factors"].items())
        + f"; rms log error {doc['rms_log_error']:.3f} (prior {doc['rms_log_error_prior']:.3f})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
