"""The server's heartbeat to the controller while the server does heavy work.

The controller trips ``HEARTBEAT_LOST`` when the server's heartbeat is older than 100 ms while
it is ARMED or RUNNING, so nothing the server does may starve the station monitor's thread.
This starts ``limpact serve`` (simulated controller), reads the heartbeat's age from the
shared memory every 2 ms from this process, and reports its maximum while idle, during a
dry-run of a ``--seconds`` protocol (run in the server's worker process), during a trial with
its recording, during the export of that session (BIDS bundle), and during a second trial with
every hostile client of tests/server/hostile.py at work (bodies of 11 MB and 100 000 keys,
logged in and not, nested 950 levels, NaN, an endless chunked body, slow senders, 300 open
connections). It also times the 413 of a 10 MB body, sent whole (httpx) and by its headers.

    .venv/bin/python benchmarks/bench_heartbeat.py [--seconds 60] [--no-hostile]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.rt.link import LinkClient  # noqa: E402
from tests.server.hostile import HostileClients, controller_cpu, raw_request  # noqa: E402
from tests.server.live import LiveServer, prbs_protocol, wait_for  # noqa: E402

__all__ = ["main"]

WATCHDOG_S = 0.1
HOSTILE_LIMIT_S = 0.05  # what the hostile clients may do to the heartbeat's age (issue 13)


class AgeProbe(threading.Thread):
    """Samples the age of the server's heartbeat every 2 ms; keeps the samples per phase."""

    def __init__(self, client: LinkClient) -> None:
        super().__init__(daemon=True)
        self.client = client
        self.phase = "idle"
        self.max_age_s: dict[str, float] = {}
        self.ages_s: dict[str, list[float]] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.002):
            age = self.client.server_heartbeat_age_s()
            if age != float("inf"):  # before the first beat
                self.max_age_s[self.phase] = max(self.max_age_s.get(self.phase, 0.0), age)
                self.ages_s.setdefault(self.phase, []).append(age)

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)


def _token(srv: LiveServer) -> str:
    return str(srv.api().headers["Authorization"]).split(" ", 1)[1]


def _start_trial(srv: LiveServer, sid: str, protocol_id: str) -> dict[str, str]:
    srv.reset_fault_if_latched()  # the first trial tripped (it is reported)
    r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
    if r.status_code == 409 and "return_to_range" in r.json()["detail"]:
        srv.return_to_range()  # the shoulder sank out of range after the first trial
        r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol_id})
    if r.status_code != 201:
        raise AssertionError(f"the hostile trial did not start: {r.status_code} {r.text[:300]}")
    return dict(r.json())


def _time_413(srv: LiveServer) -> tuple[float, float]:
    """Median seconds to the 413 of a 10 MB body: sent whole by httpx, and by its headers."""
    body = b"[" + b"0," * 5_000_000 + b"0]"
    whole, headers = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        r = srv.api().post("/patients", content=body, headers={"Content-Type": "application/json"})
        whole.append(time.perf_counter() - t0)
        if r.status_code != 413:
            raise AssertionError(f"10 MB body: {r.status_code}")
        status, elapsed_s, _ = raw_request(srv.port, "/api/v1/patients", body, token=_token(srv))
        if status != 413:
            raise AssertionError(f"10 MB body by its headers: {status}")
        headers.append(elapsed_s)
    return statistics.median(whole), statistics.median(headers)


def main(argv: list[str] | None = None) -> int:
    """Measure and print; exit 1 if any maximum reaches the watchdog's 100 ms."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="protocol length, s")
    p.add_argument("--no-hostile", action="store_true", help="leave out the hostile clients")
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
            lambda: (
                srv.api().get(f"/trials/{t['id']}").json()["status"] not in ("starting", "running")
            ),
            args.seconds + 60,
            "the trial",
        )
        done = srv.api().get(f"/trials/{t['id']}").json()
        first_trial = f"{done['status']} ({done['reason']}; faults {done['faults']})"
        probe.phase = "export"
        t0 = time.perf_counter()
        r = srv.api().post(f"/sessions/{sid}/export", json={"csv": True}, timeout=300)
        export_s = time.perf_counter() - t0
        hostile: HostileClients | None = None
        if not args.no_hostile:
            probe.phase = "hostile"
            t = _start_trial(srv, sid, proto["id"])
            hostile = HostileClients(srv.port, _token(srv), cpus=controller_cpu()).start()
            wait_for(
                lambda: (
                    srv.api().get(f"/trials/{t['id']}").json()["status"]
                    not in ("starting", "running")
                ),
                args.seconds + 60,
                "the hostile trial",
            )
            hostile.stop()
            done = srv.api().get(f"/trials/{t['id']}").json()
            hostile_trial = (
                f"{done['status']} ({done.get('reason')}; faults {srv.status()['faults']})"
            )
            probe.phase = "after"
            too_large = _time_413(srv)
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
    print(f"first trial: {first_trial}")
    # A trip of the controller's own (OVERRUN_STREAK: the VM took its core) is reported; only
    # HEARTBEAT_LOST is the server's failure.
    ok = "HEARTBEAT_LOST" not in first_trial
    phases = ("idle", "dry-run", "trial", "export") + (() if args.no_hostile else ("hostile",))
    for phase in phases:
        age = probe.max_age_s.get(phase, float("nan")) if probe else float("nan")
        ages = sorted(probe.ages_s.get(phase, [float("nan")])) if probe else [age]
        median, p99 = statistics.median(ages), ages[min(len(ages) - 1, int(0.99 * len(ages)))]
        ok &= age < (HOSTILE_LIMIT_S if phase == "hostile" else WATCHDOG_S)
        print(
            f"max heartbeat age, {phase:8s}: {1e3 * age:6.1f} ms (median {1e3 * median:4.1f}, "
            f"p99 {1e3 * p99:4.1f} ms; "
            f"watchdog {1e3 * WATCHDOG_S:g} ms)"
        )
    if hostile is not None:
        five_xx = hostile.server_errors()
        ok &= "HEARTBEAT_LOST" not in hostile_trial and not five_xx
        print(f"trial under the hostile clients: {hostile_trial}; 5xx answers: {five_xx or 'none'}")
        print("hostile answers: " + ", ".join(
            f"{case} {status}: {n}" for (case, status), n in sorted(hostile.statuses.items())
        ))  # fmt: skip
        print(f"413 of a 10 MB body: {1e3 * too_large[0]:.1f} ms sent whole (httpx), "
              f"{1e3 * too_large[1]:.1f} ms by its headers alone (median of 5)")  # fmt: skip
    print("heartbeat stayed fresh" if ok else "HEARTBEAT STARVED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
