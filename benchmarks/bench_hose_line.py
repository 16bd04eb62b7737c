"""The hose as a transmission line: which reading of the paper's "12 ms" Table III allows.

For each hose (inner diameter, factor on the laminar friction) the script builds the
transmission-line plant (``HydraulicParams(hose_model="line")``, its bulk modulus set so the
two hoses hold the lumped model's calibrated chamber compliance), identifies it and designs
the torque loop as the shipped design is made (ARX per amplitude on the locked motor, the
lowest-gain 5-20 N m model, the Smith predictor's dead time from the identified delay), then
runs the Table III experiment (``--bits`` PRBS, 5 averaged periods). It prints per hose the
wave's one-way and round-trip times, the identified delays, the designed phase margin and the
-3 dB / -90 deg bandwidths per amplitude, beside the lumped model (the default plant) and the
paper. docs/plant.md ("The hose as a transmission line") quotes its output. Example::

    .venv/bin/python benchmarks/bench_hose_line.py
    .venv/bin/python benchmarks/bench_hose_line.py --hose 6:1 --hose 10:40 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from controller.design.bench import _gain_at, identify_plant, run_locked
from controller.design.identify import bandwidths, periodic_frf
from controller.device import DT_S
from controller.protocols.signals import prbs
from controller.sim.hydraulics import HydraulicMotors, HydraulicParams

AMPLITUDES_NM = (1.0, 5.0, 10.0, 15.0, 20.0)
PAPER = {1.0: (54, 37), 5.0: (138, 74), 10.0: (124, 56), 15.0: (92, 56), 20.0: (84, 54)}
DEFAULT_HOSES = ("lumped", "6:1", "10:1", "12.7:1", "6:10", "10:40")


def run(hose: str, bits: int) -> dict[str, Any]:
    """Identify, design and measure Table III on one hose ("lumped" or "DIAMETER_MM:FACTOR")."""
    import control

    from controller.design.torque_design import build_design, design_margins

    if hose == "lumped":
        p = HydraulicParams()
        row: dict[str, Any] = {"hose": "lumped (the default plant)"}
    else:
        diameter_mm, factor = (float(v) for v in hose.split(":"))
        p = HydraulicParams(
            hose_model="line",
            hose_inner_diameter_m=diameter_mm / 1e3,
            hose_friction_factor=factor,
        )
        beta = HydraulicMotors.equivalent_bulk_modulus_pa(p)
        one_way_s = p.hose_length_m / math.sqrt(beta / p.oil_density_kg_m3)
        row = {
            "hose": f"{diameter_mm:g} mm, friction x{factor:g}",
            "bulk_modulus_gpa": beta / 1e9,
            "one_way_ms": one_way_s * 1e3,
            "round_trip_ms": 2e3 * one_way_s,
        }
    models = identify_plant(params=p)
    chosen = min((m for a, m in models.items() if a >= 5.0), key=lambda m: _gain_at(m, 30.0))
    design = build_design(
        control.ss(chosen.transfer_function(include_delay=False)),
        delay_ticks=chosen.nk - 1,
        source="benchmarks/bench_hose_line.py",
    )
    row["identified_nk"] = [m.nk for m in models.values()]
    row["smith_delay_ticks"] = chosen.nk - 1
    row["phase_margin_deg"] = design_margins(design)["phase_margin_deg"]
    row["bandwidths"] = {}
    for a in AMPLITUDES_NM:
        ref = prbs(bits, a, periods=6)
        tau = run_locked(ref, design, params=p)
        bw = bandwidths(periodic_frf(ref, tau[:, 0], 2**bits - 1, DT_S, skip_periods=1))
        row["bandwidths"][a] = (bw["bandwidth_3db_hz"], bw["bandwidth_90deg_hz"])
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bits", type=int, default=14, choices=range(10, 17))
    parser.add_argument(
        "--hose",
        action="append",
        help='"lumped" or DIAMETER_MM:FRICTION_FACTOR, e.g. 6:1 (repeatable; default: '
        + ", ".join(DEFAULT_HOSES)
        + ")",
    )
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    hoses = args.hose or list(DEFAULT_HOSES)
    for h in hoses:
        if h != "lumped":
            try:
                d, f = (float(v) for v in h.split(":"))
            except ValueError:
                parser.error(f"hose {h!r}: allowed is 'lumped' or DIAMETER_MM:FACTOR, e.g. 6:1")
            if not (3.0 <= d <= 25.0 and 0.1 <= f <= 1000.0):
                parser.error(f"hose {h!r}: diameter 3-25 mm and factor 0.1-1000 are allowed")
    rows = []
    for h in hoses:
        print(f"running {h} ...", file=sys.stderr, flush=True)
        rows.append(run(h, args.bits))
    if args.json:
        json.dump({"bits": args.bits, "paper": PAPER, "rows": rows}, sys.stdout, indent=1)
        print()
        return 0

    def bw(v: float | None) -> str:
        return "-" if v is None else f"{v:.0f}"

    head = " | ".join(f"{a:g} N m" for a in AMPLITUDES_NM)
    print(f"hose | one-way / round trip (ms) | nk | Smith ticks | PM (deg) | {head}")
    print("paper, Table III | | | | 114 | " + " | ".join(f"{d}/{n}" for d, n in PAPER.values()))
    for r in rows:
        times = f"{r['one_way_ms']:.1f} / {r['round_trip_ms']:.1f}" if "one_way_ms" in r else "-"
        cells = " | ".join(f"{bw(d)}/{bw(n)}" for d, n in r["bandwidths"].values())
        print(
            f"{r['hose']} | {times} | {r['identified_nk']} | {r['smith_delay_ticks']} | "
            f"{r['phase_margin_deg']:.0f} | {cells}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
