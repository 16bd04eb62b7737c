"""The four motors on one pump unit: what the shared supply does to the torque bandwidth.

Runs the same torque PRBS (``--bits``, default 14, five averaged periods after one settling
period) on all four locked motors of the bench, once with each motor alone on the pump (the
bench of Fig. 11, as Table III is measured) and once with the four on the device's one supply,
and prints per amplitude the -3 dB and -90 deg bandwidths of joint 1 and the supply pressure's
median, 1st percentile and minimum. docs/plant.md ("The shared supply") quotes its output.
Example::

    .venv/bin/python benchmarks/bench_shared_supply.py
    .venv/bin/python benchmarks/bench_shared_supply.py --bits 12 --json
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from controller.design.bench import run_locked
from controller.design.identify import bandwidths, periodic_frf
from controller.device import DT_S
from controller.protocols.signals import prbs
from controller.sim.design import sim_design


def measure(amplitude_nm: float, bits: int, shared: bool) -> dict[str, float | None]:
    """One run: bandwidths of joint 1 and the supply pressure's statistics (MPa)."""
    ref = prbs(bits, amplitude_nm, periods=6)
    supply = np.empty(ref.size)
    tau = run_locked(ref, sim_design(), shared_supply=shared, supply_log_pa=supply)
    bw = bandwidths(periodic_frf(ref, tau[:, 0], 2**bits - 1, DT_S, skip_periods=1))
    return {
        "bandwidth_3db_hz": bw["bandwidth_3db_hz"],
        "bandwidth_90deg_hz": bw["bandwidth_90deg_hz"],
        "supply_median_mpa": float(np.median(supply)) / 1e6,
        "supply_p1_mpa": float(np.percentile(supply, 1)) / 1e6,
        "supply_min_mpa": float(supply.min()) / 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bits", type=int, default=14, choices=range(10, 17))
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[1.0, 5.0, 10.0, 15.0, 20.0])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rows = []
    for a in args.amplitudes:
        if not 0.0 < a <= 36.0:
            parser.error(f"amplitude {a:g} N m: allowed is above 0 up to 36 N m")
        rows.append(
            {
                "amplitude_nm": a,
                "alone": measure(a, args.bits, False),
                "shared": measure(a, args.bits, True),
            }
        )
    if args.json:
        json.dump({"bits": args.bits, "rows": rows}, sys.stdout, indent=1)
        print()
        return 0

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    print(f"same {args.bits}-bit torque PRBS on four locked motors; joint 1; alone / one supply")
    print("amplitude Nm  -3 dB Hz        -90 deg Hz      supply MPa (median, p1, min)")
    for r in rows:
        al, sh = r["alone"], r["shared"]
        db3 = f"{f(al['bandwidth_3db_hz']):>6} / {f(sh['bandwidth_3db_hz']):<6}"
        deg90 = f"{f(al['bandwidth_90deg_hz']):>6} / {f(sh['bandwidth_90deg_hz']):<6}"
        ps = ", ".join(
            f"{sh[k]:.2f}" for k in ("supply_median_mpa", "supply_p1_mpa", "supply_min_mpa")
        )
        print(f"{r['amplitude_nm']:12.1f}  {db3}  {deg90}  {ps}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
