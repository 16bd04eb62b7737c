"""Benchmark of the 1 kHz controller process (controller/rt/runtime.py) under load.

Starts ``limpact controller --station bench-<pid>`` (the simulated backend) as its own process,
powers it on (IDLE: the whole control stack runs, gravity compensation), and for ``--seconds``
keeps
    * a reader process draining the telemetry ring at ``--drain-hz`` (10 Hz), as the server's
      recorder does, and
    * ``--hogs`` CPU hog processes (default one) spinning on the CPUs the controller is not
      pinned to ("the other core busy").

The figures come from the telemetry itself: every sample carries its tick's lateness against
the deadline (``lateness_us``) and the compute time of the tick before (``compute_us``); the
reader collects every one and counts lost samples. The controller's own exit report (its
totals since start) is printed beside them. Printed: ticks, missed deadlines (lateness > 1 ms,
count and %), lateness p50/p99/max, compute p50/p99/max, the realtime grants, the load average
and the VM's steal time over the run, and PASS/FAIL against the targets::

    missed <= 0.1 % of ticks, lateness p99 <= 250 us, compute p50 <= 150 us, 0 samples lost

Examples::

    .venv/bin/python benchmarks/bench_runtime.py                     # 60 s, one hog
    .venv/bin/python benchmarks/bench_runtime.py --seconds 10 --pacing sleep --hogs 0
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.commands import CommandKind
from controller.rt.link import LinkClient, segment_path

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]
CTX = mp.get_context("spawn")
PACINGS = ("sleep", "sleep-spin", "timerfd", "timerfd-spin")
TARGET_MISSED_FRACTION = 0.001
TARGET_LATENESS_P99_US = 250.0
TARGET_COMPUTE_P50_US = 150.0


def _hog(cpu: int) -> None:
    """Spin forever on one CPU (terminated by the parent)."""
    with contextlib.suppress(OSError):
        os.sched_setaffinity(0, {cpu})
    x = 0
    while True:
        x += 1


def _reader(station: str, seconds: float, drain_hz: float, out: Any) -> None:
    """Drain the ring at drain_hz for ``seconds``; put ticks, lateness and compute in ``out``."""
    client = LinkClient.attach(station, timeout_s=30)
    names = client.channel_names
    i_late = names.index("lateness_us")
    i_comp = names.index("compute_us")
    i_state = names.index("safety_state")
    newest = client.newest()
    last = newest[0] if newest is not None else -1
    ticks: list[np.ndarray] = []
    late: list[np.ndarray] = []
    comp: list[np.ndarray] = []
    states: list[np.ndarray] = []
    lost = 0
    period = 1.0 / drain_hz
    t_end = time.monotonic() + seconds
    next_t = time.monotonic()
    while time.monotonic() < t_end:
        next_t += period
        pause = next_t - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        t, s, n_lost = client.read_since(last)
        lost += n_lost
        if t.size:
            ticks.append(t)
            late.append(s[:, i_late].copy())
            comp.append(s[:, i_comp].copy())
            states.append(s[:, i_state].copy())
            last = int(t[-1])
    client.detach()
    cat = np.concatenate
    out.put(
        {
            "ticks": cat(ticks) if ticks else np.empty(0, dtype=np.int64),
            "lateness_us": cat(late) if late else np.empty(0),
            "compute_us": cat(comp) if comp else np.empty(0),
            "states": cat(states) if states else np.empty(0),
            "lost": lost,
        }
    )


def _pct(x: np.ndarray) -> tuple[float, float, float]:
    if x.size == 0:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(x, [50, 99])
    return float(p50), float(p99), float(x.max())


def _steal_jiffies() -> int:
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
        return int(fields[8])
    except (OSError, IndexError, ValueError):
        return -1


def _fmt3(p: tuple[float, float, float]) -> str:
    return f"{p[0]:.1f} / {p[1]:.1f} / {p[2]:.1f}"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; returns 0 when every target is met."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--pacing", choices=PACINGS, default=None)
    parser.add_argument("--spin-us", type=float, default=None, help="default: the controller's")
    parser.add_argument("--hogs", type=int, default=1, help="CPU hog processes (default 1)")
    parser.add_argument("--cpu", type=int, default=None, help="the controller's CPU (default last)")
    parser.add_argument("--drain-hz", type=float, default=10.0)
    parser.add_argument("--no-realtime", action="store_true")
    parser.add_argument("--station", default=f"bench-{os.getpid()}")
    args = parser.parse_args(argv)
    if not 1.0 <= args.seconds <= 3600.0:
        parser.error(f"--seconds {args.seconds:g} is out of range; allowed 1-3600 s")
    if not 0 <= args.hogs <= 16:
        parser.error(f"--hogs {args.hogs} is out of range; allowed 0-16")
    if not 0.5 <= args.drain_hz <= 100.0:
        parser.error(f"--drain-hz {args.drain_hz:g} is out of range; allowed 0.5-100 Hz")

    cmd = [sys.executable, "-m", "controller.cli", "controller", "--station", args.station]
    cmd += ["--json"]
    if args.pacing:
        cmd += ["--pacing", args.pacing]
    if args.spin_us is not None:
        cmd += ["--spin-us", str(args.spin_us)]
    cpus = sorted(os.sched_getaffinity(0))
    ctl_cpu = cpus[-1] if args.cpu is None else args.cpu
    if ctl_cpu not in cpus:
        parser.error(f"--cpu {ctl_cpu} is not allowed; allowed: {cpus}")
    cmd += ["--cpu", str(ctl_cpu)]
    if args.no_realtime:
        cmd.append("--no-realtime")
    ctl = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hogs: list[Any] = []
    reader = None
    try:
        client = LinkClient.attach(args.station, timeout_s=60)
        deadline = time.monotonic() + 60
        while not client.controller_alive():
            if ctl.poll() is not None or time.monotonic() > deadline:
                print(ctl.communicate()[1], file=sys.stderr)
                return 2
            time.sleep(0.01)
        ack = client.send_command(CommandKind.POWER_ON)
        if not ack.accepted:
            print(f"power on refused: {ack.reason}", file=sys.stderr)
            return 2
        others = [c for c in cpus if c != ctl_cpu] or cpus  # "the other core busy"
        for i in range(args.hogs):
            p = CTX.Process(target=_hog, args=(others[i % len(others)],), daemon=True)
            p.start()
            hogs.append(p)
        results: Any = CTX.Queue()
        reader = CTX.Process(
            target=_reader, args=(args.station, args.seconds, args.drain_hz, results)
        )
        load0 = os.getloadavg()
        steal0 = _steal_jiffies()
        reader.start()
        r = results.get(timeout=args.seconds + 60)
        reader.join()
        load1 = os.getloadavg()
        steal1 = _steal_jiffies()
    finally:
        for p in hogs:
            p.terminate()
        for p in hogs:
            p.join()
        if ctl.poll() is None:
            ctl.send_signal(signal.SIGTERM)
        out, err = ctl.communicate(timeout=30)
        if segment_path(args.station).exists():
            segment_path(args.station).unlink()
    report = json.loads(out.strip().splitlines()[-1])
    ticks = r["ticks"]
    late, comp = r["lateness_us"], r["compute_us"]
    n = int(ticks.size)
    missed = int((late > 1000.0).sum())
    missed_frac = missed / n if n else 1.0
    lat_p, comp_p = _pct(late), _pct(comp)
    consecutive = bool(n == 0 or np.all(np.diff(ticks) == 1))
    spin = "" if args.spin_us is None else f", spin {args.spin_us:g} us"
    print(
        f"controller process at 1 kHz for {args.seconds:g} s on CPU {ctl_cpu}, pacing "
        f"{report['pacing']}{spin}"
    )
    print(
        f"load: {args.hogs} CPU hog(s) on CPU {others[: args.hogs] if args.hogs else '-'}; "
        f"reader draining at {args.drain_hz:g} Hz; load average {load0[0]:.2f} -> {load1[0]:.2f} "
        f"(1 min); VM steal {max(0, steal1 - steal0) * 10} ms over the run"
    )
    print(f"realtime grants: {report['realtime']}")
    print(f"samples read: {n} (lost {r['lost']}, consecutive ticks {consecutive})")
    print(f"missed (lateness > 1 ms): {missed} = {100 * missed_frac:.3f} % of ticks")
    print(f"lateness p50 / p99 / max: {_fmt3(lat_p)} us")
    print(f"compute  p50 / p99 / max: {_fmt3(comp_p)} us")
    rep_lat = report["lateness_us"]
    print(
        f"controller's own report (whole run): {report['ticks']} ticks, missed "
        f"{report['missed']}, lateness max {rep_lat['max']:.1f} us, compute max "
        f"{report['compute_us']['max']:.1f} us; state {report['state']}"
    )
    checks = [
        (f"missed <= {100 * TARGET_MISSED_FRACTION:g} %", missed_frac <= TARGET_MISSED_FRACTION),
        (f"lateness p99 <= {TARGET_LATENESS_P99_US:g} us", lat_p[1] <= TARGET_LATENESS_P99_US),
        (f"compute p50 <= {TARGET_COMPUTE_P50_US:g} us", comp_p[0] <= TARGET_COMPUTE_P50_US),
        ("0 samples lost by the reader", r["lost"] == 0 and consecutive),
    ]
    for name, ok in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    if err.strip():
        print(f"controller stderr: {err.strip()}", file=sys.stderr)
    return 0 if all(ok for _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
