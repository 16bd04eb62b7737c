"""kill -9 of the server at random moments during trials, N times (default 20).

Each round starts ``limpact serve`` on the same data directory (the new server adopts the
controller the killed one left behind and closes the trial it left running), resets the
HEARTBEAT_LOST fault the kill caused, starts an elbow ramp-and-hold trial of ``--trial-seconds``
(default 6 s; a position protocol, which moves the arm back to its start pose each time, as an
operator would: with the power cut by each trip a free arm would sag out of the patient's
range over the rounds) and SIGKILLs the server at a random moment between the trial's start
and 1.3 x its length (so some trials finish before the kill and some are cut anywhere in
them). After the last round a final server checks every trial:

* finished trials (completed, or ended by a trip while the server lived: the VM here steals
  the controller's CPU for ~20 ms now and then while the restarted server loads, which trips
  OVERRUN_STREAK): recording complete, its SHA-256 equal to the stored one, lost samples 0;
* unfinished (interrupted) trials: the recording is readable, lost samples counted and
  at most 1 s (1000 samples).

    .venv/bin/python benchmarks/bench_server_kill.py [--kills 20] [--trial-seconds 6]
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.trials.recording import read_recording, sha256_file  # noqa: E402
from tests.server.live import LiveServer, stretch_protocol  # noqa: E402

__all__ = ["main"]


def _steal_jiffies() -> dict[str, int]:
    """Steal time per CPU so far (/proc/stat): time the hypervisor ran something else."""
    out = {}
    with open("/proc/stat", encoding="ascii") as f:
        for line in f:
            if line.startswith("cpu") and line[3:4].isdigit():
                fields = line.split()
                out[fields[0]] = int(fields[8])
    return out


def _start(srv: LiveServer, sid: str, protocol_id: str) -> dict[str, Any]:
    """Reset what the kill latched (HEARTBEAT_LOST) and start the trial, as an operator would;
    a fault that latches in between (the VM stealing the controller's CPU while the new
    server starts: OVERRUN_STREAK) is reset and the start tried again, up to three times."""
    for attempt in range(3):
        srv.reset_fault_if_latched()
        r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
        if r.status_code == 201:
            return dict(r.json())
        if ("reset it first" not in r.text and "fault latched" not in r.text) or attempt == 2:
            raise AssertionError(f"start refused: {r.status_code} {r.text[:300]}")
        print(f"  start refused ({r.json()['detail'][:80]}); reset and retry", flush=True)
    raise AssertionError("unreachable")


def main(argv: list[str] | None = None) -> int:
    """Run the rounds and print the figures; exit 1 if a target is missed."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20, help="rounds (default 20)")
    p.add_argument("--trial-seconds", type=float, default=6.0, help="trial length, s")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    args = p.parse_args(argv)
    if not (1 <= args.kills <= 200 and 2.0 <= args.trial_seconds <= 120.0):
        p.error("--kills must be 1-200 and --trial-seconds 2-120")
    rng = random.Random(args.seed)
    steal0 = _steal_jiffies()
    work = Path(tempfile.mkdtemp(prefix="limpact-kill-"))
    srv = LiveServer(work)
    trials: list[tuple[str, str]] = []  # (session id, trial id)
    try:
        srv.start()
        sid = srv.ready_session("KILL-BENCH")
        proto = srv.post("/protocols", json=stretch_protocol("kill bench", args.trial_seconds))
        duration = float(proto["duration_s"])
        for k in range(args.kills):
            if k:
                srv.start()  # waits for its start-up work to settle, as an operator would
            delay = rng.uniform(0.0, 1.3 * duration)
            t = _start(srv, sid, proto["id"])
            trials.append((sid, t["id"]))
            time.sleep(delay)
            srv.kill()
            print(f"round {k + 1:2d}: killed {delay:5.2f} s after the start", flush=True)
            time.sleep(0.3)
        srv.start()
        rows: list[dict[str, Any]] = [srv.api().get(f"/trials/{tid}").json() for _, tid in trials]
    finally:
        srv.stop()
    ok = True
    finished_ok = True
    # finished: every end the live server saw (a trip ends a trial too); cut: a kill ended it
    finished = [r for r in rows if r["status"] in ("completed", "aborted", "tripped", "failed")]
    cut = [r for r in rows if r["status"] == "interrupted"]
    other = [r for r in rows if r not in finished and r not in cut]
    ok &= not other
    for r in finished:
        path = srv.data / "recordings" / r["session_id"] / f"{r['id']}.arrows"
        good = (
            r["recording_complete"]
            and r["lost_samples"] == 0
            and sha256_file(path) == r["recording_sha256"]
        )
        ok &= bool(good)
        finished_ok &= bool(good)
        if not good:
            print(f"finished trial {r['run']} NOT complete/checksummed: {r}")
    lost: list[int] = []
    for r in cut:
        path = srv.data / "recordings" / r["session_id"] / f"{r['id']}.arrows"
        try:
            rec = read_recording(path)
            readable = rec.n_samples == r["samples_recorded"]
        except Exception as exc:
            readable = False
            print(f"interrupted trial {r['run']}: unreadable: {exc}")
        n_lost = r["lost_samples"]
        ok &= readable and n_lost is not None and n_lost <= 1000
        if n_lost is not None:
            lost.append(int(n_lost))
        else:
            print(f"interrupted trial {r['run']}: lost samples unknown ({r['reason']})")
    for r in finished + other:
        if r["status"] != "completed":
            trip = r.get("trip") or {}
            print(
                f"trial {r['run']}: {r['status']}: {r['reason']} (faults {r['faults']}; at "
                f"{trip.get('time_s', float('nan')):.2f} s of {r['duration_s']:.2f} s)"
            )
    print(
        f"{len(rows)} trials: {len(finished)} finished "
        f"({sum(r['status'] == 'completed' for r in finished)} completed; complete, checksummed: "
        f"{'all' if finished_ok else 'NOT all'}), {len(cut)} interrupted, {len(other)} other "
        f"{[r['status'] for r in other]}"
    )
    if lost:
        srt = sorted(lost)
        print(
            f"interrupted trials, lost samples: median {srt[len(srt) // 2]}, max {srt[-1]} "
            "(target <= 1000 = 1 s)"
        )
    steal = {k: v - steal0.get(k, 0) for k, v in _steal_jiffies().items()}
    tck = os.sysconf("SC_CLK_TCK")
    print(
        "steal time during the run (the hypervisor running something else): "
        + ", ".join(f"{k} {1e3 * v / tck:.0f} ms" for k, v in sorted(steal.items()))
    )
    print("targets met" if ok else "TARGET MISSED")
    shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
