"""The server's heartbeat to the controller while the server does heavy work.

The controller trips ``HEARTBEAT_LOST`` when the server's heartbeat is older than 100 ms while
it is ARMED or RUNNING, so nothing the server does may starve the station monitor's thread.
This starts ``limpact serve`` (simulated controller), reads the heartbeat's age from the
shared memory every 2 ms from this process, and reports its maximum while idle, during a
dry-run of a ``--seconds`` protocol (run in the server's worker process), during a trial with
its recording, and during the export of that session (BIDS bundle).

    .venv/bin/python benchmarks/bench_heartbeat.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.link import LinkClient  # noqa: E402
from tests.server.live import LiveServer, prbs_protocol, wait_for  # noqa: E402

__all__ = ["main"]

WATCHDOG_S = 0.1


class AgeProbe(threading.Thread):
    """Samples the age of the server's heartbeat every 2 ms; keeps the maximum per phase."""

    def __init__(self, client: LinkClient) -> None:
        super().__init__(daemon=True)
        self.client = client
        self.phase = "idle"
        self.max_age_s: dict[str, float] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.002):
            age = self.client.server_heartbeat_age_s()
            if age != float("inf"):  # before the first beat
                self.max_age_s[self.phase] = max(self.max_age_s.get(self.phase, 0.0), age)

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)


def main(argv: list[str] | None = None) -> int:
    """Measure and print; exit 1 if any maximum reaches the watchdog's 100 ms."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="protocol length, s")
    args = p.parse_args(argv)
    if not 5 <= args.seconds <= 280:
        p.error("--seconds must be 5-280")
    work = Path(tempfile.mkdtemp(prefix="limpact-hb-"))
    srv = LiveServer(work)
    probe: AgeProbe | None = None
    try:
        srv.start()
        sid = srv.ready_session("HB-1")
        proto = srv.post("/protocols", json=prbs_protocol("heartbeat", args.seconds))
        client = LinkClient.attach(srv.station)
        probe = AgeProbe(client)
        probe.start()
        time.sleep(2.0)
        probe.phase = "dry-run"
        t0 = time.perf_counter()
        srv.post(f"/protocols/{proto['id']}/dry-run", json={"session_id": sid}, timeout=300)
        dry_s = time.perf_counter() - t0
        probe.phase = "trial"
        t = srv.post(f"/sessions/{sid}/trials", json={"protocol_id": proto["id"]})
        wait_for(
            lambda: srv.api().get(f"/trials/{t['id']}").json()["status"] != "running",
            args.seconds + 60,
            "the trial",
        )
        probe.phase = "export"
        t0 = time.perf_counter()
        r = srv.api().post(f"/sessions/{sid}/export", json={"csv": True}, timeout=300)
        export_s = time.perf_counter() - t0
        probe.phase = "after"
        time.sleep(0.5)
        probe.stop()
        client.detach()
    finally:
        if probe is not None:
            probe.stop()
        srv.stop()
        shutil.rmtree(work, ignore_errors=True)
    print(f"dry-run of {args.seconds:g} s took {dry_s:.2f} s; export ({len(r.content) / 1e6:.1f} "
          f"MB, with CSV) took {export_s:.2f} s")  # fmt: skip
    ok = True
    for phase in ("idle", "dry-run", "trial", "export"):
        age = probe.max_age_s.get(phase, float("nan")) if probe else float("nan")
        ok &= age < WATCHDOG_S
        print(
            f"max heartbeat age, {phase:8s}: {1e3 * age:6.1f} ms (watchdog {1e3 * WATCHDOG_S:g} ms)"
        )
    print("heartbeat stayed fresh" if ok else "HEARTBEAT STARVED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
