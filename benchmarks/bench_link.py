"""Benchmark of the shared-memory link (controller/rt/link/) between real processes.

A writer process (the controller's side) publishes ``--samples`` samples, at full speed
(``--rate-hz 0``, the default) or paced at ``--rate-hz``. Two reader processes attach as the
server would: one drains the ring with ``read_since`` at ``--drain-hz``, one polls ``newest()``.
Every sample's channels are a known function of its tick, so both readers can tell a torn read.

Printed: torn reads (newest and ring), lost samples, ``newest()`` read cost p50/p99, and, when
paced, the latency from publish to the reader seeing the sample (channel 0 carries the publish
time); publish cost p50/p99; black-box freeze cost.

Targets: 0 torn, 0 lost, newest latency p99 <= 1 ms. Examples::

    .venv/bin/python benchmarks/bench_link.py                      # 10^6 samples, full speed
    .venv/bin/python benchmarks/bench_link.py --rate-hz 1000 --samples 60000   # 60 s paced
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

from controller.rt.link import ControllerLink, LinkClient

__all__ = ["main"]

CTX = mp.get_context("fork")
_MAX_RECORDS = 2_000_000


def _expected(ticks: np.ndarray | int, offsets: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.asarray(ticks, dtype=float)[..., None] + offsets
    return out


def _percentiles_us(ns: np.ndarray) -> tuple[float, float, float]:
    if ns.size == 0:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(ns, [50, 99])
    return p50 / 1e3, p99 / 1e3, float(ns.max()) / 1e3


def _writer(args: argparse.Namespace, ready: Any, go: Any, done: Any, out: Any) -> None:
    n_ch = args.channels
    ctrl = ControllerLink.create(
        args.station,
        [f"ch{i}" for i in range(n_ch)],
        ring_capacity=args.ring_capacity,
        program_capacity_s=1.0,
    )
    base_ns = LinkClient.attach(args.station).info.start_monotonic_ns
    ready.set()
    go.wait(30)
    offsets = np.arange(n_ch, dtype=float)
    sample = np.empty(n_ch)
    cost = np.empty(args.samples, dtype=np.int64)
    paced = args.rate_hz > 0
    period_ns = int(1e9 / args.rate_hz) if paced else 0
    t_start = time.monotonic_ns()
    late = 0
    for tick in range(args.samples):
        if paced:
            deadline = t_start + tick * period_ns
            wait_ns = deadline - time.monotonic_ns()
            if wait_ns > 0:
                time.sleep(wait_ns * 1e-9)
            elif wait_ns < -period_ns:
                late += 1
        np.add(offsets, float(tick), out=sample)
        if paced:
            sample[0] = float(time.monotonic_ns() - base_ns)  # publish time, for the latency
        t0 = time.perf_counter_ns()
        ctrl.publish(tick, sample)
        cost[tick] = time.perf_counter_ns() - t0
        ctrl.beat(tick)
    elapsed_s = (time.monotonic_ns() - t_start) * 1e-9
    freeze = np.empty(20, dtype=np.int64)
    for i in range(freeze.size):
        t0 = time.perf_counter_ns()
        ctrl.freeze_blackbox(args.samples - 1)
        freeze[i] = time.perf_counter_ns() - t0
    out.put(
        {
            "role": "writer",
            "publish_us": _percentiles_us(cost),
            "freeze_us": _percentiles_us(freeze),
            "elapsed_s": elapsed_s,
            "late": late,
        }
    )
    done.wait(60)
    ctrl.close()


def _drainer(args: argparse.Namespace, ready: Any, out: Any) -> None:
    client = LinkClient.attach(args.station, timeout_s=10)
    n_ch = client.n_channels
    offsets = np.arange(n_ch, dtype=float)
    first_checked = 1 if args.rate_hz > 0 else 0  # channel 0 holds the publish time when paced
    ready.set()
    last = -1
    rows = lost = torn = bad = batches = 0
    biggest = 0
    read_ns: list[int] = []
    period = 1.0 / args.drain_hz
    next_t = time.monotonic()
    while last < args.samples - 1:
        next_t += period
        pause = next_t - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        t0 = time.perf_counter_ns()
        ticks, samples, n_lost = client.read_since(last)
        read_ns.append(time.perf_counter_ns() - t0)
        if ticks.size == 0:
            continue
        batches += 1
        rows += ticks.size
        lost += n_lost
        biggest = max(biggest, ticks.size)
        want = _expected(ticks, offsets)
        torn += int(np.any(samples[:, first_checked:] != want[:, first_checked:], axis=1).sum())
        if ticks[0] != last + 1 + n_lost or np.any(np.diff(ticks) != 1):
            bad += 1
        last = int(ticks[-1])
    out.put(
        {
            "role": "drainer",
            "rows": rows,
            "lost": lost,
            "torn": torn,
            "bad_accounting": bad,
            "batches": batches,
            "biggest_batch": biggest,
            "read_since_us": _percentiles_us(np.array(read_ns, dtype=np.int64)),
        }
    )


def _poller(args: argparse.Namespace, ready: Any, out: Any) -> None:
    client = LinkClient.attach(args.station, timeout_s=10)
    n_ch = client.n_channels
    offsets = np.arange(n_ch, dtype=float)
    base_ns = client.info.start_monotonic_ns
    paced = args.rate_hz > 0
    first_checked = 1 if paced else 0
    buf = np.empty(n_ch)
    cost = np.empty(_MAX_RECORDS, dtype=np.int64)
    latency = np.empty(_MAX_RECORDS, dtype=np.int64)
    n_cost = n_lat = reads = torn = 0
    last_tick = -1
    # When paced, sleep through most of the period after each new sample, then spin: the
    # latency is then the link's, not the poll interval's, without holding a core for a minute.
    nap_s = 0.5 / args.rate_hz if paced else 0.0
    ready.set()
    while last_tick < args.samples - 1:
        t0 = time.perf_counter_ns()
        got = client.newest(buf)
        dt = time.perf_counter_ns() - t0
        seen_ns = time.monotonic_ns()
        if n_cost < _MAX_RECORDS:
            cost[n_cost] = dt
            n_cost += 1
        if got is None:
            time.sleep(0.001)
            continue
        tick, values = got
        reads += 1
        if not np.array_equal(values[first_checked:], tick + offsets[first_checked:]):
            torn += 1
        if tick != last_tick:
            if paced and last_tick >= 0 and n_lat < _MAX_RECORDS:
                latency[n_lat] = seen_ns - (base_ns + int(values[0]))
                n_lat += 1
            last_tick = tick
            if paced:
                time.sleep(nap_s)
    out.put(
        {
            "role": "poller",
            "reads": reads,
            "torn": torn,
            "newest_us": _percentiles_us(cost[:n_cost]),
            "latency_us": _percentiles_us(latency[:n_lat]),
            "latency_n": n_lat,
        }
    )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; returns 0 when the targets are met."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--rate-hz", type=float, default=0.0, help="0: full speed")
    parser.add_argument("--drain-hz", type=float, default=None, help="default 10, 200 at full")
    parser.add_argument("--ring-capacity", type=int, default=16384)
    parser.add_argument("--station", default=f"bench-{os.getpid()}")
    args = parser.parse_args(argv)
    if args.samples < 2 or args.channels < 2:
        parser.error("--samples and --channels must be >= 2")
    if args.drain_hz is None:
        args.drain_hz = 10.0 if args.rate_hz > 0 else 200.0
    if args.drain_hz <= 0:
        parser.error("--drain-hz must be > 0")

    ready_w, ready_d, ready_p = CTX.Event(), CTX.Event(), CTX.Event()
    go, done = CTX.Event(), CTX.Event()
    out = CTX.Queue()
    writer = CTX.Process(target=_writer, args=(args, ready_w, go, done, out))
    writer.start()
    if not ready_w.wait(30):
        writer.kill()
        raise SystemExit("the writer did not start")
    readers = [
        CTX.Process(target=_drainer, args=(args, ready_d, out)),
        CTX.Process(target=_poller, args=(args, ready_p, out)),
    ]
    for r in readers:
        r.start()
    ready_d.wait(30)
    ready_p.wait(30)
    go.set()
    results: dict[str, dict[str, Any]] = {}
    try:
        while len(results) < 3:
            item = out.get(timeout=600 + args.samples / max(args.rate_hz, 1000.0))
            results[item["role"]] = item
    finally:
        done.set()
        for proc in (*readers, writer):
            proc.join(30)
            if proc.is_alive():
                proc.kill()
    w, d, p = results["writer"], results["drainer"], results["poller"]
    mode = f"paced at {args.rate_hz:g} Hz" if args.rate_hz > 0 else "full speed"
    print(
        f"link benchmark: {args.samples} samples x {args.channels} channels, {mode}, "
        f"ring {args.ring_capacity}, drain {args.drain_hz:g} Hz, {os.cpu_count()} CPUs"
    )
    print(
        f"  writer: {w['elapsed_s']:.2f} s ({args.samples / w['elapsed_s']:.0f} samples/s)"
        + (f", {w['late']} ticks > 1 period late" if args.rate_hz > 0 else "")
    )
    print(
        "  publish cost          p50 {:.2f} us  p99 {:.2f} us  max {:.1f} us".format(
            *w["publish_us"]
        )
    )
    print(
        "  newest() read cost    p50 {:.2f} us  p99 {:.2f} us  max {:.1f} us".format(
            *p["newest_us"]
        )
    )
    if args.rate_hz > 0:
        print(
            "  publish -> seen       p50 {:.1f} us  p99 {:.1f} us  max {:.1f} us".format(
                *p["latency_us"]
            )
            + f"  ({p['latency_n']} samples)"
        )
    print(
        "  read_since cost       p50 {:.1f} us  p99 {:.1f} us  max {:.1f} us".format(
            *d["read_since_us"]
        )
        + f"  ({d['batches']} batches, largest {d['biggest_batch']})"
    )
    print(
        "  freeze_blackbox cost  p50 {:.1f} us  p99 {:.1f} us  max {:.1f} us".format(
            *w["freeze_us"]
        )
    )
    print(f"  newest() reads {p['reads']}, torn {p['torn']}")
    print(
        f"  ring: returned {d['rows']}, lost {d['lost']}, torn {d['torn']}, "
        f"accounting errors {d['bad_accounting']}"
    )
    ok = p["torn"] == 0 and d["torn"] == 0 and d["lost"] == 0 and d["bad_accounting"] == 0
    if args.rate_hz > 0:
        ok = ok and p["latency_us"][1] <= 1000.0
    print(
        f"  targets (0 torn, 0 lost{', p99 <= 1 ms' if args.rate_hz > 0 else ''}): "
        + ("met" if ok else "NOT met")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
