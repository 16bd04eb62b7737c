"""Sensitivity of the simulator's predictions to its plant parameters (``limpact sim sensitivity``).

Each plant parameter of :data:`PARAMETERS` is scaled by ``1 - delta`` and ``1 + delta``
(default +/-20 %) and a small set of :data:`METRICS` is measured again; the report gives the
nominal value of every metric and, per parameter, the values at both scales and their change
relative to the nominal in %.

What is perturbed and what is kept
----------------------------------
Only the PLANT changes; the CONTROLLER stays the nominal one: the shipped torque-loop design
(:func:`controller.sim.design.sim_design`, identified on the nominal hydraulics, is not
re-identified), the controller's spring stiffness (it converts the measured deflection with
the nominal stiffness, also in the locked-motor bandwidth test), its gravity model and its
gains. That is the question the report answers: how much a prediction depends on a plant
parameter that the lab does not know exactly. The nominal row is run through the same path
(the shipped design), so it equals the plain ``limpact sim`` figures up to the shorter PRBS.

Notes on single parameters:

* ``supply_pressure`` scales the supply pressure with the valve's orifice kept (its flow at
  full stroke scales with the square root of the pressure, as an orifice's does). Above the
  device's 9 MPa pressure trip the safety layer's limit is raised to 110 % of the supply, so
  the run measures the plant and not the trip.
* ``hose_delay`` is a whole number of 1 ms ticks in the plant: +/-20 % of 1 ms rounds back to
  one tick and changes nothing (the report shows 0; a real fraction of a tick is not simulated).
* ``link_coulomb`` and ``link_damping`` act on the link side, after the torque sensor; the
  locked-motor bandwidth and the locked gravity test cannot see them.

The metrics (all from short runs: the whole report takes a few minutes):

* ``track_q1`` .. ``track_q4``: the slow tracking test's maximum tracking error per joint, mrad;
  ``static_mean``: its mean static error over the joints, mrad (Table V);
* ``bw3db_1nm``, ``bw90_1nm``, ``bw3db_10nm``, ``bw90_10nm``: the locked motor's -3 dB and
  -90 deg bandwidths at 1 and 10 N m, Hz, from a 13-bit PRBS averaged over 2 periods
  (Table III uses 14 bits and 5). Shorter is not enough: the 1 N m gain stays within a few dB
  of 0 dB up to tens of Hz, and with an 11-bit PRBS its noise dips below -3 dB at a few Hz
  for some plants, so the -3 dB reading jumps from about 55 Hz to 2 Hz;
* ``gravity_without``: the mean wrist force without gravity compensation, N (Section V-D);
* ``cycloid_pct``: the abstract's 1.3 rad, 6.5 rad/s cycloid on q4, maximum error in % of the
  amplitude.

A run the safety layer stops (or a bandwidth that is not found) gives None for its metrics.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.checks import check_positive, check_range
from controller.design import experiments as ex
from controller.device import DT_S
from controller.sim.hydraulics import HydraulicParams
from controller.sim.runner import PlantVariant
from controller.sim.simulator import JOINT_COULOMB_NM, JOINT_DAMPING_NM_S_PER_RAD

__all__ = [
    "DEFAULT_DELTA",
    "EXPERIMENTS",
    "METRICS",
    "PARAMETERS",
    "Metric",
    "Parameter",
    "check_names",
    "perturbed_plant",
    "sensitivity",
]

DEFAULT_DELTA = 0.2
#: The safety layer's pressure trip limit of the device (Pa; SafetyLimits' default).
_DEVICE_PRESSURE_MAX_PA = 9.0e6
# The bandwidth test's PRBS: short, to keep the report fast.
_PRBS_BITS = 13
_PRBS_REPETITIONS = 2


@dataclass(frozen=True)
class Parameter:
    """A plant parameter: its name, what it is, and how a scale factor is applied."""

    name: str
    description: str
    apply: Callable[[float], PlantVariant]


def _hydraulic(
    **fields: Callable[[HydraulicParams, float], Any],
) -> Callable[[float], PlantVariant]:
    """A scaling of the given HydraulicParams fields (each ``f(nominal_params, scale)``)."""

    def apply(scale: float) -> PlantVariant:
        p = HydraulicParams()
        return PlantVariant(
            params=dataclasses.replace(p, **{k: f(p, scale) for k, f in fields.items()})
        )

    return apply


def _supply(scale: float) -> PlantVariant:
    p = HydraulicParams()
    ps = p.supply_pressure_pa * scale
    params = dataclasses.replace(
        p, supply_pressure_pa=ps, valve_max_flow_m3_s=p.valve_max_flow_m3_s * math.sqrt(scale)
    )
    limit = max(_DEVICE_PRESSURE_MAX_PA, 1.1 * ps)
    return PlantVariant(
        params=params, pressure_max_pa=None if limit == _DEVICE_PRESSURE_MAX_PA else limit
    )


def _link(coulomb: float, damping: float) -> PlantVariant:
    return PlantVariant(
        joint_coulomb_nm=tuple(float(v) for v in JOINT_COULOMB_NM * coulomb),
        joint_damping_nm_s_per_rad=tuple(float(v) for v in JOINT_DAMPING_NM_S_PER_RAD * damping),
    )


#: The plant parameters, in the report's order.
PARAMETERS: tuple[Parameter, ...] = (
    Parameter(
        "motor_friction",
        "vane motor breakaway and Coulomb friction (1.0 / 0.8 N m)",
        _hydraulic(
            breakaway_friction_nm=lambda p, s: p.breakaway_friction_nm * s,
            coulomb_friction_nm=lambda p, s: p.coulomb_friction_nm * s,
        ),
    ),
    Parameter(
        "link_coulomb",
        "link-side Coulomb friction per joint (2.5 / 2.0 / 1.5 / 0.8 N m)",
        lambda s: _link(s, 1.0),
    ),
    Parameter(
        "link_damping",
        "link-side viscous damping per joint (1.0 / 1.6 / 1.0 / 0.6 N m s/rad)",
        lambda s: _link(1.0, s),
    ),
    Parameter(
        "valve_max_flow",
        "servo valve flow at full stroke (5.5e-4 m^3/s)",
        _hydraulic(valve_max_flow_m3_s=lambda p, s: p.valve_max_flow_m3_s * s),
    ),
    Parameter(
        "valve_bandwidth",
        "servo valve spool bandwidth (300 Hz)",
        _hydraulic(valve_bandwidth_hz=lambda p, s: p.valve_bandwidth_hz * s),
    ),
    Parameter(
        "valve_rate_limit",
        "servo valve spool rate limit (800 full strokes/s)",
        _hydraulic(valve_max_spool_rate_per_s=lambda p, s: p.valve_max_spool_rate_per_s * s),
    ),
    Parameter(
        "hose_delay",
        "hose transport delay (1 ms; whole ticks only)",
        _hydraulic(hose_delay_s=lambda p, s: p.hose_delay_s * s),
    ),
    Parameter(
        "hose_bandwidth",
        "hose line lag bandwidth (250 Hz)",
        _hydraulic(hose_bandwidth_hz=lambda p, s: p.hose_bandwidth_hz * s),
    ),
    Parameter(
        "chamber_compliance",
        "oil compliance of hose and chambers (1.5e-13 m^3/Pa)",
        _hydraulic(chamber_compliance_m3_per_pa=lambda p, s: p.chamber_compliance_m3_per_pa * s),
    ),
    Parameter(
        "leakage",
        "cross-port leakage (2e-13 m^3/s/Pa)",
        _hydraulic(leakage_m3_s_per_pa=lambda p, s: p.leakage_m3_s_per_pa * s),
    ),
    Parameter(
        "spring_stiffness",
        "torsion spring stiffness (170-178 N m/rad; the controller keeps the nominal)",
        _hydraulic(
            spring_stiffness_nm_per_rad=lambda p, s: tuple(
                k * s for k in p.spring_stiffness_nm_per_rad
            )
        ),
    ),
    Parameter(
        "supply_pressure",
        "supply pressure (8 MPa; the valve orifice kept)",
        _supply,
    ),
)


@dataclass(frozen=True)
class Metric:
    """A predicted figure: its name, unit, what it is, and the experiment that measures it."""

    name: str
    unit: str
    description: str
    experiment: str


#: The metrics, in the report's order; ``experiment`` is one of :data:`EXPERIMENTS`.
METRICS: tuple[Metric, ...] = (
    *(
        Metric(f"track_q{j}", "mrad", f"slow tracking, max error of q{j}", "tracking")
        for j in range(1, 5)
    ),
    Metric("static_mean", "mrad", "slow tracking, mean static error", "tracking"),
    Metric("bw3db_1nm", "Hz", "locked motor, -3 dB bandwidth at 1 N m", "bandwidth"),
    Metric("bw90_1nm", "Hz", "locked motor, -90 deg bandwidth at 1 N m", "bandwidth"),
    Metric("bw3db_10nm", "Hz", "locked motor, -3 dB bandwidth at 10 N m", "bandwidth"),
    Metric("bw90_10nm", "Hz", "locked motor, -90 deg bandwidth at 10 N m", "bandwidth"),
    Metric("gravity_without", "N", "wrist force without compensation, mean", "gravity"),
    Metric("cycloid_pct", "%", "1.3 rad cycloid at 6.5 rad/s on q4, max error", "cycloid"),
)

_PARAMETERS = {p.name: p for p in PARAMETERS}
_METRICS = {m.name: m for m in METRICS}


def check_names(kind: str, names: list[str] | None, allowed: list[str]) -> list[str]:
    """``names`` (all of ``allowed`` if None or empty) in ``allowed``'s order, without repeats;
    a name not in ``allowed`` is refused with a ValueError naming it and the allowed ones."""
    if not names:
        return list(allowed)
    for n in names:
        if n not in allowed:
            raise ValueError(f"{kind} {n!r} is unknown; allowed: {', '.join(allowed)}")
    return [a for a in allowed if a in names]


def perturbed_plant(parameter: str, scale: float) -> PlantVariant:
    """The plant with ``parameter`` scaled by ``scale`` (> 0), everything else nominal."""
    name = check_names("parameter", [parameter], list(_PARAMETERS))[0]
    check_positive("scale", scale)
    return _PARAMETERS[name].apply(float(scale))


def _finite(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _measure_tracking(plant: PlantVariant, seed: int) -> dict[str, float | None]:
    r = ex.tracking("slow", plant=plant, seed=seed, model_error_seeds=0)
    if not r["stable"]:
        return {}
    out: dict[str, float | None] = {
        f"track_q{row['joint']}": row["tracking_error_mrad"] for row in r["joints"]
    }
    out["static_mean"] = float(np.mean([row["static_error_mrad"] for row in r["joints"]]))
    return out


def _measure_bandwidth(plant: PlantVariant, seed: int) -> dict[str, float | None]:
    r, _ = ex.torque_bandwidth(
        (1.0, 10.0), nbits=_PRBS_BITS, repetitions=_PRBS_REPETITIONS, seed=seed, plant=plant
    )
    out: dict[str, float | None] = {}
    for row in r["amplitudes"]:
        tag = f"{row['amplitude_nm']:g}nm"
        out[f"bw3db_{tag}"] = _finite(row["bandwidth_3db_hz"])
        out[f"bw90_{tag}"] = _finite(row["bandwidth_90deg_hz"])
    return out


def _measure_gravity(plant: PlantVariant, seed: int) -> dict[str, float | None]:
    gravity = ex.gravity(plant=plant, seed=seed, model_error_seeds=0)
    return {"gravity_without": gravity["without"]["mean_n"]}


def _measure_cycloid(plant: PlantVariant, seed: int) -> dict[str, float | None]:
    try:
        r = ex.cycloid(plant=plant, seed=seed)
    except ex.ExperimentTrippedError:
        return {}
    return {"cycloid_pct": r["max_tracking_error_pct"]}


#: Experiment name -> function measuring its metrics on a plant.
EXPERIMENTS: dict[str, Callable[[PlantVariant, int], dict[str, float | None]]] = {
    "tracking": _measure_tracking,
    "bandwidth": _measure_bandwidth,
    "gravity": _measure_gravity,
    "cycloid": _measure_cycloid,
}


def _measure(plant: PlantVariant, metrics: list[str], seed: int) -> dict[str, float | None]:
    needed = [e for e in EXPERIMENTS if any(_METRICS[m].experiment == e for m in metrics)]
    values: dict[str, float | None] = {}
    for e in needed:
        values.update(EXPERIMENTS[e](plant, seed))
    return {m: values.get(m) for m in metrics}


def _change_pct(value: float | None, nominal: float | None) -> float | None:
    if value is None or nominal is None or nominal == 0.0:
        return None
    return 100.0 * (value - nominal) / abs(nominal)


def sensitivity(
    params: list[str] | None = None,
    metrics: list[str] | None = None,
    *,
    delta: float = DEFAULT_DELTA,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Scale each of ``params`` (None: all of :data:`PARAMETERS`) by ``1 -/+ delta`` and
    measure ``metrics`` (None: all of :data:`METRICS`); every name and ``delta`` (0 <= delta
    < 1) are checked before any run.

    Returns a JSON-ready dict: ``delta``, ``seed``, ``metrics`` (name, unit, description,
    nominal value), ``parameters`` (per parameter: name, description, ``low`` and ``high``,
    each with ``scale``, ``values`` and ``change_pct`` per metric, None where a run tripped or a
    nominal is 0), ``runs`` and ``wall_time_s``. ``progress`` gets one line per run.
    """
    names = check_names("parameter", params, list(_PARAMETERS))
    mets = check_names("metric", metrics, list(_METRICS))
    check_range("delta", delta, 0.0, 1.0, hi_open=True)
    say = progress or (lambda _line: None)
    t0 = time.perf_counter()
    total = 1 + 2 * len(names)
    say(f"[1/{total}] nominal plant")
    nominal = _measure(PlantVariant(), mets, seed)
    rows = []
    run = 1
    for name in names:
        row: dict[str, Any] = {"name": name, "description": _PARAMETERS[name].description}
        for side, scale in (("low", 1.0 - delta), ("high", 1.0 + delta)):
            run += 1
            say(f"[{run}/{total}] {name} x{scale:g} ({time.perf_counter() - t0:.0f} s so far)")
            values = _measure(_PARAMETERS[name].apply(scale), mets, seed)
            row[side] = {
                "scale": scale,
                "values": values,
                "change_pct": {m: _change_pct(values[m], nominal[m]) for m in mets},
            }
        rows.append(row)
    return {
        "delta": float(delta),
        "seed": seed,
        "metrics": [
            {
                "name": m,
                "unit": _METRICS[m].unit,
                "description": _METRICS[m].description,
                "nominal": nominal[m],
            }
            for m in mets
        ],
        "parameters": rows,
        "runs": total,
        "wall_time_s": time.perf_counter() - t0,
        "prbs": {"bits": _PRBS_BITS, "repetitions": _PRBS_REPETITIONS, "dt_s": DT_S},
    }
