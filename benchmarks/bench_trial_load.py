"""A trial recorded while the API is under load: lost samples, latency, missed deadlines.

Starts ``limpact serve`` as in production (the real-time controller, sim backend, SQLite) in a
temporary data directory, seeds 50 patients and 20 sessions, makes a session ready for trials
and a torque PRBS protocol of ``--seconds`` (default 60), then runs that trial twice:

1. **quiet**: nothing else asks the server anything (but the trial's own progress poll, 4/s);
2. **load**: the same trial while ``--rate`` requests/s (default 200) of mixed API reads hit the
   server, open loop (benchmarks/bench_api.py's generator and mix, plus the trial's progress).

It prints, for both runs: the trial's status, samples played and recorded, lost samples (the
server's count; target 0), the request latency p50/p99/max (target p99 <= 25 ms) and the
controller's missed-deadline rate over the trial (every sample of the ring read through
``LinkClient``), and the ratio load/quiet (target: no worse, i.e. <= 1 within the noise of
one run).

    .venv/bin/python benchmarks/bench_trial_load.py [--seconds 60] [--rate 200]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_api import RingReader, _load, read_mix  # noqa: E402

from tests.server.live import FIT, PATIENT, LiveServer, prbs_protocol  # noqa: E402

__all__ = ["main"]


def _run_trial(
    srv: LiveServer,
    sid: str,
    protocol_id: str,
    reader: RingReader,
    phase: str,
    load: Any | None,
) -> tuple[dict[str, Any], list[float], int, dict[int, int]]:
    """Start the trial, follow it (and run ``load`` meanwhile); return its record and the
    load's latencies, errors and codes."""
    srv.reset_fault_if_latched()
    trial = srv.post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
    reader.phase = phase
    done = threading.Event()

    def follow() -> None:
        with httpx.Client(base_url=srv.base, headers=srv.api().headers, timeout=10) as c:
            while not done.is_set():
                p = c.get(f"/trials/{trial['id']}/progress").json()
                if p["status"] != "running":
                    done.set()
                    return
                time.sleep(0.25)

    follower = threading.Thread(target=follow, daemon=True)
    follower.start()
    latencies: list[float] = []
    errors, codes = 0, {}
    if load is not None:
        latencies, errors, codes = load()
    follower.join(timeout=float(trial["duration_s"]) + 60.0)
    reader.phase = "between"
    t = srv.api().get(f"/trials/{trial['id']}").json()
    return dict(t), latencies, errors, codes


def main(argv: list[str] | None = None) -> int:
    """Run both trials and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="trial length, s (default 60)")
    p.add_argument("--rate", type=float, default=200.0, help="requests per second (default 200)")
    args = p.parse_args(argv)
    if not (5 <= args.seconds <= 280 and 0 < args.rate <= 5000):
        p.error("--seconds must be 5-280 and --rate in (0, 5000]")
    work = Path(tempfile.mkdtemp(prefix="limpact-trial-load-"))
    srv = LiveServer(work, realtime=True)
    reader: RingReader | None = None
    try:
        srv.start()
        ids: dict[str, list[str]] = {"patients": [], "sessions": []}
        for i in range(50):
            ids["patients"].append(
                srv.post("/patients", json={**PATIENT, "code": f"b-{i:03d}"})["id"]
            )
        for pid in ids["patients"][:20]:
            sid = srv.post("/sessions", json={"patient_id": pid})["id"]
            srv.post(f"/sessions/{sid}/fit", json=FIT)
            ids["sessions"].append(sid)
        sid = srv.ready_session("TRIAL-LOAD")
        proto = srv.post("/protocols", json=prbs_protocol("load bench", args.seconds))
        reader = RingReader(srv.station)
        reader.start()
        time.sleep(1.0)
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:  # the load generator keeps off the controller's CPU, as the server
            os.sched_setaffinity(0, set(cpus[:-1]))
        auth = str(srv.api().headers["Authorization"])
        mix = read_mix(ids, audit=False)
        quiet, *_ = _run_trial(srv, sid, proto["id"], reader, "quiet", None)
        seconds = float(proto["duration_s"])

        def load() -> tuple[list[float], int, dict[int, int]]:
            return asyncio.run(_load(srv.port, auth, ids, args.rate, seconds, mix))

        loaded, lat, errors, codes = _run_trial(srv, sid, proto["id"], reader, "load", load)
        reader.stop()
        tq, tl = reader.timing("quiet"), reader.timing("load")
        bursts = {name: reader.bursts(name) for name in ("quiet", "load")}
    finally:
        if reader is not None:
            reader.client.detach()
        srv.stop()
        shutil.rmtree(work, ignore_errors=True)
    for name, t in (("quiet", quiet), ("load", loaded)):
        print(
            f"trial ({name}): {t['status']}; {t['samples_played']}/{t['n_samples']} samples "
            f"played, {t['samples_recorded']} recorded, lost {t['lost_samples']} (target 0)"
        )
    lat_ms = np.asarray(lat) * 1e3
    print(
        f"load: {len(lat)} requests at {args.rate:g}/s, errors {errors}, codes "
        f"{dict(sorted(codes.items()))}"
    )
    if lat_ms.size:
        print(
            f"latency ms: p50 {np.percentile(lat_ms, 50):.2f}  p99 {np.percentile(lat_ms, 99):.2f}"
            f"  max {lat_ms.max():.2f}  (target p99 <= 25)"
        )
    for name, t in (("quiet", tq), ("load", tl)):
        rate = "n/a" if t.missed_rate is None else f"{100 * t.missed_rate:.4f} %"
        print(f"controller missed deadlines during the {name} trial: {t.missed} of {t.samples} "
              f"ticks = {rate}; {bursts[name]}")  # fmt: skip
    if tq.missed_rate is not None and tl.missed_rate is not None:
        if tq.missed_rate:
            ratio = tl.missed_rate / tq.missed_rate
        else:
            ratio = float("inf") if tl.missed_rate else 1.0
        print(f"missed-deadline ratio load/quiet: {ratio:.2f} (target <= 1)")
    ok = (
        quiet["lost_samples"] == 0
        and loaded["lost_samples"] == 0
        and loaded["status"] == ("completed")
    )
    ok = ok and lat_ms.size > 0 and float(np.percentile(lat_ms, 99)) <= 25.0
    print("lost-sample and latency targets met" if ok else "TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
