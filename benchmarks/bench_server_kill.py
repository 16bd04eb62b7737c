"""kill -9 of the server at random moments during trials, N times (default 20).

Each round starts ``limpact serve`` on the same data directory (the new server adopts the
controller the killed one left behind and closes the trial it left running), resets the
HEARTBEAT_LOST fault the kill caused, starts a torque PRBS trial of ``--trial-seconds``
(default 6 s) and SIGKILLs the server at a random moment between the trial's start and 1.3 x
its length (so some trials finish before the kill and some are cut anywhere in them). After
the last round a final server checks every trial:

* finished (completed) trials: recording complete, its SHA-256 equal to the stored one,
  lost samples 0;
* unfinished (interrupted) trials: the recording is readable, lost samples counted and
  at most 1 s (1000 samples).

    .venv/bin/python benchmarks/bench_server_kill.py [--kills 20] [--trial-seconds 6]
"""

from __future__ import annotations

import argparse
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.recording import read_recording, sha256_file  # noqa: E402
from tests.server.live import LiveServer, prbs_protocol  # noqa: E402

__all__ = ["main"]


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
    work = Path(tempfile.mkdtemp(prefix="limpact-kill-"))
    srv = LiveServer(work)
    trials: list[tuple[str, str]] = []  # (session id, trial id)
    try:
        srv.start()
        sid = srv.ready_session("KILL-BENCH")
        proto = srv.post("/protocols", json=prbs_protocol("kill bench", args.trial_seconds))
        duration = float(proto["duration_s"])
        for k in range(args.kills):
            if k:
                srv.start()
            srv.reset_fault_if_latched()
            delay = rng.uniform(0.0, 1.3 * duration)
            t = srv.post(f"/sessions/{sid}/trials", json={"protocol_id": proto["id"]})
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
    finished = [r for r in rows if r["status"] == "completed"]
    cut = [r for r in rows if r["status"] == "interrupted"]
    other = [r for r in rows if r["status"] not in ("completed", "interrupted")]
    ok &= not other  # a trip or failure while the server was alive is not what this measures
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
    for r in other:
        print(f"trial {r['run']}: {r['status']}: {r['reason']} (faults {r['faults']})")
    print(
        f"{len(rows)} trials: {len(finished)} finished (complete, checksummed: "
        f"{'all' if finished_ok else 'NOT all'}), {len(cut)} interrupted, {len(other)} other "
        f"{[r['status'] for r in other]}"
    )
    if lost:
        srt = sorted(lost)
        print(
            f"interrupted trials, lost samples: median {srt[len(srt) // 2]}, max {srt[-1]} "
            "(target <= 1000 = 1 s)"
        )
    print("targets met" if ok else "TARGET MISSED")
    shutil.rmtree(work, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
