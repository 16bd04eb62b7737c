"""How soon each ``limpact sim`` experiment starts its run (issue 17: within 1 s).

For each experiment a fresh interpreter runs the command line as a user would
(``controller.cli.main(["sim", ...])``); the time from just before the process is spawned to
the first tick of the experiment's simulation (``Simulation.step``, or the locked-motor bench
``run_locked`` for torque-bandwidth) is printed, the median of ``--repeats`` runs. The child
exits at that first tick: what is measured is the start-up (interpreter, imports, the design
read as data, building the model and the plant), not the run. Also printed, as a yardstick of
the machine's speed in the same run: the start-up of a bare interpreter that imports numpy.

    .venv/bin/python benchmarks/bench_sim_start.py [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

EXPERIMENTS = {
    "tracking": ["sim", "tracking"],
    "torque-bandwidth": ["sim", "torque-bandwidth", "--amplitude", "1"],
    "gravity": ["sim", "gravity"],
    "cycloid": ["sim", "cycloid"],
    "endpoint": ["sim", "endpoint", "--lines", "2"],
    "sensitivity": ["sim", "sensitivity", "--param", "link_coulomb", "--metric", "cycloid_pct"],
}
TARGET_S = 1.0

# The child: wrap the first tick so that it prints the wall clock and leaves at once.
# The bench module (python-control, scipy) is imported only for the experiment that uses it,
# as the experiment itself does: importing it for the others would measure it too.
_CHILD = """
import os, sys, time
import controller.sim.runner as runner

def first(*a, **k):
    print(repr(time.time()), flush=True)
    os._exit(0)

runner.Simulation.step = first
if sys.argv[2] == "torque-bandwidth":
    import controller.design.bench as bench
    bench.run_locked = first
from controller.cli import main
main(sys.argv[1:])
os._exit(3)  # the experiment ended without a tick: not a measurement
"""

_BARE = "import numpy, time; print(repr(time.time()), flush=True)"


def _start_s(code: str, argv: list[str]) -> float:
    t0 = time.time()
    out = subprocess.run(
        [sys.executable, "-c", code, *argv], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise SystemExit(f"bench_sim_start: {argv} ended with {out.returncode}: {out.stderr}")
    return float(out.stdout.strip().splitlines()[-1]) - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not 1 <= args.repeats <= 50:
        ap.error(f"repeats {args.repeats} is out of range; allowed 1 <= repeats <= 50")
    bare = statistics.median(_start_s(_BARE, []) for _ in range(args.repeats))
    rows = {}
    for name, argv in EXPERIMENTS.items():
        rows[name] = statistics.median(_start_s(_CHILD, argv) for _ in range(args.repeats))
    if args.json:
        print(json.dumps({"bare_numpy_s": bare, "start_s": rows, "target_s": TARGET_S}))
        return 0
    print(f"time from spawn to the first tick, median of {args.repeats} (target <= {TARGET_S} s)")
    print(f"    {'python + numpy (yardstick)':28s} {bare:6.2f} s")
    for name, s in rows.items():
        verdict = "met" if s <= TARGET_S else "MISSED"
        print(f"    limpact sim {name:16s} {s:6.2f} s  {s / bare:5.1f}x the yardstick  {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
