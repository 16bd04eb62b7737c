"""The API-load benchmark (bench_api.py) run several times back to back, with the medians.

One run of bench_api.py says how the server did in the two minutes it ran. On a shared virtual
machine whose speed moves by a factor of two within minutes (docs/server.md), one run says as
much about the machine as about the server; the median of several runs, each a fresh server and
controller, says more. This script runs ``bench_api.py`` ``--runs`` times, passes on every other
option, prints each run's figures in a line as they come, and then the medians.

Exit code 0 when the median run meets the latency target (p99 <= 25 ms), no run had an error or
fell short of the rate, and no run found the controller worse under load beyond the noise.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
P99_TARGET_MS = 25.0

_LOAD = re.compile(
    r"^load: (\d+) requests in .* = ([\d.]+) req/s \(target ([\d.]+)\).*errors (\d+)"
)
_LAT = re.compile(r"^latency ms: p50 ([\d.]+)\s+p90 ([\d.]+)\s+p99 ([\d.]+)\s+max ([\d.]+)")
_CPU = re.compile(r"CPU per request: server ([\d.]+) ms")
_RATIO = re.compile(r"^missed-deadline rate ratio load/idle: (\S+) .*target no worse: (.*)$")


@dataclass
class Run:
    """The figures of one run of bench_api.py, read from what it printed."""

    requests: int
    rate: float
    rate_target: float
    errors: int
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    server_cpu_ms: float
    ratio: float | None  # missed-deadline rate load/idle; None without a live controller
    ratio_verdict: str

    @property
    def rate_met(self) -> bool:
        return self.rate >= 0.99 * self.rate_target


def parse_run(text: str) -> Run:
    """The figures in bench_api.py's output ``text``; ValueError naming the missing line."""
    found: dict[str, re.Match[str]] = {}
    for line in text.splitlines():
        for name, pattern in (("load", _LOAD), ("latency", _LAT), ("ratio", _RATIO)):
            m = pattern.search(line)
            if m and name not in found:
                found[name] = m
        m = _CPU.search(line)
        if m and "cpu" not in found:
            found["cpu"] = m
    for name in ("load", "latency", "cpu"):
        if name not in found:
            raise ValueError(f"the run printed no {name} line; its output ended: {text[-300:]!r}")
    load, lat, cpu = found["load"], found["latency"], found["cpu"]
    ratio_m = found.get("ratio")
    ratio = None if ratio_m is None else float(ratio_m.group(1))
    return Run(
        requests=int(load.group(1)),
        rate=float(load.group(2)),
        rate_target=float(load.group(3)),
        errors=int(load.group(4)),
        p50_ms=float(lat.group(1)),
        p90_ms=float(lat.group(2)),
        p99_ms=float(lat.group(3)),
        max_ms=float(lat.group(4)),
        server_cpu_ms=float(cpu.group(1)),
        ratio=ratio,
        ratio_verdict="not measured" if ratio_m is None else ratio_m.group(2).strip(),
    )


def summary(runs: list[Run]) -> tuple[list[str], bool]:
    """The lines of the medians and whether the targets are met (see the module doc)."""
    p99 = statistics.median(r.p99_ms for r in runs)
    met = sum(r.p99_ms <= P99_TARGET_MS for r in runs)
    ratios = [r.ratio for r in runs if r.ratio is not None]
    worse = [i + 1 for i, r in enumerate(runs) if r.ratio_verdict.startswith("NOT MET")]
    short = [i + 1 for i, r in enumerate(runs) if r.errors or not r.rate_met]
    ok = p99 <= P99_TARGET_MS and not worse and not short
    lines = [
        f"median of {len(runs)} runs: p50 {statistics.median(r.p50_ms for r in runs):.2f} ms, "
        f"p90 {statistics.median(r.p90_ms for r in runs):.2f} ms, p99 {p99:.2f} ms "
        f"(target <= {P99_TARGET_MS:g}; met in {met} of {len(runs)} runs), "
        f"server CPU per request {statistics.median(r.server_cpu_ms for r in runs):.2f} ms",
        "errors: "
        + ("none" if not short else f"runs {short} had errors or fell short of the rate"),
        "missed-deadline ratio load/idle: "
        + (f"median {statistics.median(ratios):.2f}" if ratios else "not measured")
        + (f"; worse under load beyond the noise in runs {worse}" if worse else ""),
        "targets met (median run)" if ok else "TARGET MISSED (median run)",
    ]
    return lines, ok


def main(argv: list[str] | None = None) -> int:
    """Run bench_api.py ``--runs`` times and print each run and the medians."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Any other option is passed on to bench_api.py (see its --help).",
    )
    p.add_argument("--runs", type=int, default=5, help="runs of bench_api.py (default 5)")
    args, rest = p.parse_known_args(argv)
    if not 1 <= args.runs <= 50:
        p.error(f"--runs {args.runs} is out of range; allowed 1-50")
    runs: list[Run] = []
    for i in range(args.runs):
        started = time.strftime("%H:%M:%S")
        done = subprocess.run(
            [sys.executable, str(HERE / "bench_api.py"), *rest],
            capture_output=True,
            text=True,
            check=False,
        )
        try:
            run = parse_run(done.stdout)
        except ValueError as exc:
            print(f"run {i + 1} (exit {done.returncode}): {exc}\n{done.stderr[-1000:]}")
            return 2
        runs.append(run)
        ratio = "n/a" if run.ratio is None else f"{run.ratio:.2f}"
        print(
            f"run {i + 1} at {started}: p50 {run.p50_ms:.2f}  p90 {run.p90_ms:.2f}  "
            f"p99 {run.p99_ms:.2f}  max {run.max_ms:.1f} ms; {run.rate:.1f} req/s, "
            f"{run.errors} errors; server CPU {run.server_cpu_ms:.2f} ms/request; "
            f"missed-deadline ratio {ratio} ({run.ratio_verdict})",
            flush=True,
        )
    lines, ok = summary(runs)
    print("\n".join(lines))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
