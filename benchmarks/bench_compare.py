"""Before and after: the same benchmarks on two revisions, alternated in one run, as ratios.

A restructuring must not make the product slower. This runs, on ``--base`` (default: the
commit before issue 14's rooms, ``a20ad6e``) and on the working tree, in the order base, head,
head, base, base, ... (ABBA, so that a drift of the machine's noise falls on both alike):

* ``bench_runner.py --json``: the per-tick cost of ``Controller.tick`` and of a whole
  ``Simulation.step`` (p50 and p99, us);
* ``limpact doctor --json`` (``--doctor-seconds``, default 10 s): the real-time loop's lateness
  p99 and compute p50 (us) and its missed deadlines;
* ``bench_api.py`` (``--api-seconds`` of load, default 10 s, 2 pairs): the API's latency p50 and
  p99 (ms) and the server's CPU per request (ms).

Each revision runs from its own tree (a detached ``git worktree`` for the base) with the same
interpreter and installed packages (``PYTHONPATH`` points at the tree). Printed: the median of
each figure per revision and the ratio head/base, with the target "no worse": a ratio at most
``--tolerance`` (default 1.15, the run-to-run noise of this shared VM for these figures); for
the doctor's count of missed deadlines, no more than the base's plus three Poisson standard
deviations (they come in bursts when the VM stalls).

    .venv/bin/python benchmarks/bench_compare.py [--base REV] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BASE = "a20ad6e"

_DOCTOR = (
    "import json, sys\n"
    "from controller.cli import main\n"
    "raise SystemExit(main(['doctor', '--seconds', sys.argv[1], '--json']))\n"
)


def _run(tree: Path, args: list[str], timeout_s: float) -> str:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run(
        [sys.executable, *args], cwd=tree, env=env, capture_output=True, text=True,
        timeout=timeout_s,
    )  # fmt: skip
    if out.returncode not in (0, 1):  # 1: a benchmark's own target missed; figures still there
        raise RuntimeError(f"{args[0]} in {tree} exited {out.returncode}: {out.stderr[-1500:]}")
    return out.stdout


def _json_tail(text: str) -> Any:
    start = text.index("{")
    return json.loads(text[start:])


def measure(tree: Path, doctor_s: float, api_s: float) -> dict[str, float]:
    """One round of every benchmark on ``tree``."""
    fig: dict[str, float] = {}
    r = _json_tail(_run(tree, ["benchmarks/bench_runner.py", "--json"], 900))
    fig["tick p50 us"] = r["per_tick"]["tick"]["p50_us"]
    fig["tick p99 us"] = r["per_tick"]["tick"]["p99_us"]
    fig["station step p50 us"] = r["per_tick"]["station_step"]["p50_us"]
    d = _json_tail(_run(tree, ["-c", _DOCTOR, f"{doctor_s:g}"], 300))
    fig["doctor lateness p99 us"] = d["lateness_us"]["p99"]
    fig["doctor compute p50 us"] = d["compute_us"]["p50"]
    fig["doctor missed"] = float(d["missed"])
    a = _run(
        tree,
        ["benchmarks/bench_api.py", "--seconds", f"{api_s:g}", "--pairs", "2",
         "--warmup-seconds", "3"],
        900,
    )  # fmt: skip
    m = re.search(r"latency ms: p50 ([\d.]+)\s+p90 [\d.]+\s+p99 ([\d.]+)", a)
    c = re.search(r"CPU per request: server ([\d.]+) ms", a)
    if m is None or c is None:
        raise RuntimeError(f"bench_api printed no figures:\n{a[-1500:]}")
    fig["api p50 ms"], fig["api p99 ms"] = float(m.group(1)), float(m.group(2))
    fig["api server CPU per request ms"] = float(c.group(1))
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--base", default=DEFAULT_BASE, help=f"revision (default {DEFAULT_BASE})")
    parser.add_argument("--rounds", type=int, default=2, help="rounds per revision (default 2)")
    parser.add_argument("--doctor-seconds", type=float, default=10.0)
    parser.add_argument("--api-seconds", type=float, default=10.0)
    parser.add_argument("--tolerance", type=float, default=1.15)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not 1 <= args.rounds <= 20:
        sys.stderr.write(f"bench_compare: error: --rounds {args.rounds}; allowed 1..20\n")
        return 2
    runs: dict[str, list[dict[str, float]]] = {"base": [], "head": []}
    with tempfile.TemporaryDirectory(prefix="bench-compare-") as tmp:
        base_tree = Path(tmp) / "base"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(base_tree), args.base],
            cwd=ROOT, check=True, capture_output=True,
        )  # fmt: skip
        try:
            order = ["base", "head", "head", "base"] * ((args.rounds + 1) // 2)
            for i, which in enumerate(order[: 2 * args.rounds]):
                tree = base_tree if which == "base" else ROOT
                print(f"round {i + 1}/{2 * args.rounds}: {which}", file=sys.stderr, flush=True)
                runs[which].append(measure(tree, args.doctor_seconds, args.api_seconds))
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(base_tree)], cwd=ROOT,
                capture_output=True,
            )  # fmt: skip
    rows = []
    ok = True
    for key in runs["head"][0]:
        b = statistics.median(r[key] for r in runs["base"])
        h = statistics.median(r[key] for r in runs["head"])
        if key == "doctor missed":
            # A count of rare events that come in bursts (the VM's stalls): no worse means no
            # more than the base's count plus three of its Poisson standard deviations, or the
            # doctor's own 0.1 % of the ticks, whichever is larger.
            allowed = max(b + 3.0 * math.sqrt(b), 0.001 * args.doctor_seconds * 1000)
            met = h <= allowed
            ratio = None
        else:
            ratio = h / b if b > 0 else None
            met = ratio is None or ratio <= args.tolerance
        ok &= met
        rows.append({"figure": key, "base": b, "head": h, "ratio": ratio, "met": met})
    if args.json:
        print(json.dumps({"base": args.base, "rounds": args.rounds, "rows": rows}, indent=1))
    else:
        print(f"median of {args.rounds} rounds each; base {args.base}, head = the working tree")
        print(f"{'figure':34s}{'base':>10s}{'head':>10s}{'head/base':>11s}")
        for r in rows:
            rtxt = "-" if r["ratio"] is None else f"{r['ratio']:.2f}"
            print(f"{r['figure']:34s}{r['base']:10.2f}{r['head']:10.2f}{rtxt:>11s}"
                  f"  {'ok' if r['met'] else 'WORSE'}")  # fmt: skip
        print(f"target: head/base <= {args.tolerance:g} (no worse beyond the noise): "
              f"{'met' if ok else 'NOT MET'}")  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
