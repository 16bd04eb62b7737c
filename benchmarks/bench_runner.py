"""Benchmark of the offline runner and of the per-tick cost of the controller.

Printed:

(a) the offline runner with the full stack and plant (station with its safety layer, the
    controller, the simulated hydraulics and rigid body) playing ``--seconds`` of the slow
    tracking reference in POSITION mode, as a real-time factor (simulated time / wall time;
    target >= 20x);
(b) per-tick cost percentiles (p50 / p99 / max) measured with ``time.perf_counter_ns`` over
    ``--ticks`` ticks after a warm-up: ``Controller.tick`` alone, the whole step of a bare
    controller on the simulated plant (``read + tick + write``) and the runner's full step
    (``Simulation.step``: read + station + write); target: tick p50 <= 150 us;
(c) the same as ratios to a trivial numpy baseline (``np.add`` on (4,) arrays, timed the
    same way in the same run), so that a noisy or slow machine shows as such.

The garbage collector is run and frozen before each timed loop, as the real-time process does
after start-up. Examples::

    .venv/bin/python benchmarks/bench_runner.py
    .venv/bin/python benchmarks/bench_runner.py --seconds 20 --ticks 30000 --json
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from controller.backend import ActuatorCommand, SensorFrame
from controller.checks import check_int_range, check_range
from controller.control.model import ExoModel
from controller.control.tick import Controller, Mode
from controller.design.experiments import TRACKING_START_RAD, tracking_reference
from controller.device import DT_S, N_JOINTS
from controller.sim.design import sim_design
from controller.sim.runner import build_simulation
from controller.sim.simulator import SimBackend

__all__ = ["main"]

TARGET_REALTIME_FACTOR = 20.0
TARGET_TICK_P50_US = 150.0
WARMUP_TICKS = 2000


def _reference(n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """The slow tracking reference cut to ``n_ticks`` or held at its end beyond it."""
    ref_q, ref_qd, _phases = tracking_reference("slow")
    if n_ticks <= ref_q.shape[0]:
        return ref_q[:n_ticks].copy(), ref_qd[:n_ticks].copy()
    extra = n_ticks - ref_q.shape[0]
    q = np.vstack([ref_q, np.repeat(ref_q[-1:], extra, axis=0)])
    qd = np.vstack([ref_qd, np.zeros((extra, N_JOINTS))])
    return q, qd


def _stats_us(ns: np.ndarray, baseline_p50_ns: float, baseline_p99_ns: float) -> dict[str, float]:
    p50, p99 = np.percentile(ns, [50, 99])
    return {
        "p50_us": float(p50) / 1e3,
        "p99_us": float(p99) / 1e3,
        "max_us": float(ns.max()) / 1e3,
        "p50_ratio": float(p50) / baseline_p50_ns,
        "p99_ratio": float(p99) / baseline_p99_ns,
    }


def _quiet_gc() -> None:
    gc.collect()
    gc.freeze()


def measure_runner(seconds: float, seed: int) -> dict[str, Any]:
    """(a) Play the tracking reference through the offline runner; time it."""
    n = round(seconds / DT_S)
    ref_q, ref_qd = _reference(n)
    sim = build_simulation(q0_rad=TRACKING_START_RAD, seed=seed)
    _quiet_gc()
    t0 = time.perf_counter()
    log = sim.run_program(ref_q, ref_qd)
    wall_s = time.perf_counter() - t0
    simulated_s = log.ticks.size * DT_S
    return {
        "simulated_s": simulated_s,
        "wall_s": wall_s,
        "realtime_factor": simulated_s / wall_s,
        "wall_per_tick_us": 1e6 * wall_s / max(log.ticks.size, 1),
        "tripped": bool(sim.station.tripped),
        "target_realtime_factor": TARGET_REALTIME_FACTOR,
    }


def _time_calls(fn: Callable[[], None], n: int) -> np.ndarray:
    """Cost of ``fn`` per call (ns), each call timed on its own."""
    out = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def measure_baseline(n: int) -> dict[str, np.ndarray]:
    """(c) A trivial numpy call and the timer itself, timed like the tick."""
    a = np.arange(N_JOINTS, dtype=float)
    b = np.ones(N_JOINTS)
    c = np.empty(N_JOINTS)

    def trivial() -> None:
        np.add(a, b, out=c)

    def nothing() -> None:
        return None

    _quiet_gc()
    _time_calls(trivial, WARMUP_TICKS)
    return {"numpy": _time_calls(trivial, n), "timer": _time_calls(nothing, n)}


def measure_ticks(n: int, seed: int) -> dict[str, np.ndarray]:
    """(b) Per-tick costs of a bare controller on the plant, and of the runner's full step."""
    total = WARMUP_TICKS + n
    ref_q, ref_qd = _reference(total)
    backend = SimBackend(ExoModel(0.30, 0.22), q0_rad=TRACKING_START_RAD, seed=seed)
    controller = Controller(ExoModel(0.30, 0.22), sim_design())
    frame = SensorFrame()
    command = ActuatorCommand(power_enable=True)
    backend.read(frame)
    controller.tick(frame, command)
    controller.set_mode(Mode.POSITION)
    tick_ns = np.empty(n, dtype=np.int64)
    step_ns = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    ref_q_ctl, ref_qd_ctl = controller.ref_q_rad, controller.ref_qd_rad_s
    _quiet_gc()
    for i in range(total):
        ref_q_ctl[:] = ref_q[i]
        ref_qd_ctl[:] = ref_qd[i]
        t0 = clock()
        backend.read(frame)
        t1 = clock()
        controller.tick(frame, command)
        t2 = clock()
        backend.write(command)
        t3 = clock()
        if i >= WARMUP_TICKS:
            tick_ns[i - WARMUP_TICKS] = t2 - t1
            step_ns[i - WARMUP_TICKS] = t3 - t0

    sim = build_simulation(q0_rad=TRACKING_START_RAD, seed=seed)
    _quiet_gc()
    _time_calls(sim.step, WARMUP_TICKS)
    station_ns = _time_calls(sim.step, n)
    return {"tick": tick_ns, "step": step_ns, "station_step": station_ns}


def run(seconds: float, ticks: int, seed: int) -> dict[str, Any]:
    """All three measurements; a JSON-ready dict."""
    runner = measure_runner(seconds, seed)
    base = measure_baseline(ticks)
    costs = measure_ticks(ticks, seed)
    b50, b99 = (float(v) for v in np.percentile(base["numpy"], [50, 99]))
    per_tick = {name: _stats_us(ns, b50, b99) for name, ns in costs.items()}
    per_tick["numpy_baseline"] = _stats_us(base["numpy"], b50, b99)
    per_tick["timer_overhead"] = _stats_us(base["timer"], b50, b99)
    runner["wall_per_tick_ratio"] = runner["wall_per_tick_us"] * 1e3 / b50
    return {
        "runner": runner,
        "per_tick": per_tick,
        "ticks": ticks,
        "warmup_ticks": WARMUP_TICKS,
        "targets": {
            "realtime_factor_min": TARGET_REALTIME_FACTOR,
            "tick_p50_us_max": TARGET_TICK_P50_US,
            "realtime_factor_met": runner["realtime_factor"] >= TARGET_REALTIME_FACTOR,
            "tick_p50_met": per_tick["tick"]["p50_us"] <= TARGET_TICK_P50_US,
        },
    }


def _report(r: dict[str, Any]) -> str:
    a = r["runner"]
    t = r["targets"]
    ok = {True: "met", False: "MISSED"}
    lines = [
        "(a) offline runner, full stack + plant, POSITION, slow tracking reference",
        f"    simulated {a['simulated_s']:.1f} s in {a['wall_s']:.2f} s wall: real-time factor "
        f"{a['realtime_factor']:.1f}x (target >= {t['realtime_factor_min']:g}x: "
        f"{ok[t['realtime_factor_met']]}); {a['wall_per_tick_us']:.1f} us per tick = "
        f"{a['wall_per_tick_ratio']:.0f}x the numpy baseline"
        + ("; the safety layer TRIPPED" if a["tripped"] else ""),
        f"(b, c) per-tick cost over {r['ticks']} ticks after {r['warmup_ticks']} warm-up "
        "(ratios to the numpy baseline of this run)",
        f"    {'':34s}{'p50 us':>9s}{'p99 us':>9s}{'max us':>10s}{'p50 x':>9s}{'p99 x':>9s}",
    ]
    names = {
        "tick": "Controller.tick",
        "step": "read + tick + write (bare)",
        "station_step": "Simulation.step (station, safety)",
        "numpy_baseline": "numpy baseline (np.add, (4,))",
        "timer_overhead": "timer overhead",
    }
    for key, label in names.items():
        s = r["per_tick"][key]
        lines.append(
            f"    {label:34s}{s['p50_us']:9.2f}{s['p99_us']:9.2f}{s['max_us']:10.1f}"
            f"{s['p50_ratio']:9.1f}{s['p99_ratio']:9.1f}"
        )
    lines.append(
        f"    target Controller.tick p50 <= {t['tick_p50_us_max']:g} us: {ok[t['tick_p50_met']]}"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; print a report (or JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds", type=float, default=15.0, help="simulated seconds for (a) (default 15)"
    )
    parser.add_argument(
        "--ticks", type=int, default=20_000, help="timed ticks for (b) and (c) (default 20000)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = parser.parse_args(argv)
    try:
        seconds = check_range("seconds", args.seconds, 1.0, 600.0, "s")
        ticks = check_int_range("ticks", args.ticks, 10_000, 1_000_000)
    except ValueError as exc:
        sys.stderr.write(f"bench_runner: error: {exc}\n")
        return 2
    warnings.filterwarnings("ignore", module="control")
    result = run(seconds, ticks, args.seed)
    print(json.dumps(result, indent=2) if args.json else _report(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
