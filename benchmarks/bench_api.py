"""API under load: mixed authenticated reads at a fixed rate against a live ``limpact serve``.

Starts ``python -m server serve`` on loopback in a temporary data directory (SQLite), with the
real controller (``limpact controller --backend sim``) when it exists, else the test suite's
fake controller (it says which), creates an admin, seeds patients and sessions, then:

1. an idle window (``--idle-seconds``, default 20): the controller's missed-deadline rate
   without load;
2. the load window (``--seconds``, default 60): ``--rate`` requests/s (default 200), open loop
   (requests are sent on schedule whether or not earlier ones have answered), a mix of
   status, patient, session, event, fit, audit and me reads; latency p50/p99/max, errors;
   and the controller's missed-deadline rate during the load.

The missed-deadline figures come from the station's telemetry ring read directly through
``LinkClient`` (every sample of both windows), with the server's own rules (server/station.py).
The load generator keeps off the last CPU, where the controller pins itself (as the server
does); it speaks HTTP/1.1 by hand over 32 keep-alive connections so that it costs little CPU.
Traffic goes to 127.0.0.1 only; every loop is bounded in time.

    .venv/bin/python benchmarks/bench_api.py [--seconds 60] [--rate 200] [--idle-seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.link import LinkClient  # noqa: E402
from server.station import timing_of  # noqa: E402
from tests.server.live import FIT, PATIENT  # noqa: E402

__all__ = ["main"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _real_controller_exists() -> bool:
    r = subprocess.run(
        [sys.executable, "-m", "controller.cli", "controller", "--help"],
        cwd=ROOT,
        capture_output=True,
        timeout=60,
    )
    return r.returncode == 0


class RingReader(threading.Thread):
    """Reads every sample of the station's ring and files it under the current phase."""

    def __init__(self, station: str) -> None:
        super().__init__(daemon=True)
        self.client = LinkClient.attach(station, timeout_s=30.0)
        self.phase = "warmup"
        self.blocks: dict[str, list[np.ndarray]] = {}
        self.lost: dict[str, int] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        last = self.client.newest()
        tick = last[0] if last is not None else -1
        while not self._halt.wait(0.05):
            ticks, vals, lost = self.client.read_since(tick)
            if ticks.size:
                tick = int(ticks[-1])
                self.blocks.setdefault(self.phase, []).append(vals)
            self.lost[self.phase] = self.lost.get(self.phase, 0) + lost

    def timing(self, phase: str) -> Any:
        blocks = self.blocks.get(phase, [])
        vals = np.concatenate(blocks) if blocks else np.empty((0, self.client.n_channels))
        return timing_of(self.client.channel_names, vals, self.lost.get(phase, 0), phase)

    def bursts(self, phase: str) -> str:
        """How the missed ticks of ``phase`` cluster: runs of consecutive late ticks (a run is
        one stall of the controller), the longest, and the worst lateness."""
        blocks = self.blocks.get(phase, [])
        if not blocks:
            return "no samples"
        vals = np.concatenate(blocks)
        names = self.client.channel_names
        if "lateness_us" not in names:
            return "no lateness channel"
        late = vals[:, names.index("lateness_us")]
        missed = late > 1000.0
        if not missed.any():
            return "no stalls"
        edges = np.flatnonzero(np.diff(np.concatenate([[0], missed.astype(int), [0]])))
        runs = edges[1::2] - edges[0::2]
        return (
            f"{runs.size} stall(s), longest {int(runs.max())} ticks, worst lateness "
            f"{late.max() / 1000.0:.1f} ms"
        )

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2.0)


class _Conn:
    """One keep-alive HTTP/1.1 connection, spoken by hand: the load generator must cost far
    less CPU than the server it measures (httpx costs ~3 ms per request here)."""

    def __init__(self, host: str, port: int, auth: str) -> None:
        self.host, self.port = host, port
        self._prefix = f"Host: {host}:{port}\r\nAuthorization: {auth}\r\n\r\n".encode()
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> int:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(f"GET {path} HTTP/1.1\r\n".encode() + self._prefix)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n")[1:]:
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


Choices = list[tuple[int, Any]]


def read_mix(ids: dict[str, list[str]], *, audit: bool = True) -> Choices:
    """The weighted mix of API reads: (weight, path maker)."""
    pats, sess = ids["patients"], ids["sessions"]
    choices: Choices = [
        (3, lambda: "/api/v1/status"),
        (1, lambda: "/api/v1/status/safety"),
        (2, lambda: "/api/v1/patients?limit=20"),
        (1, lambda: "/api/v1/patients?q=bench-1"),
        (3, lambda: f"/api/v1/patients/{random.choice(pats)}"),
        (2, lambda: "/api/v1/sessions?limit=10"),
        (3, lambda: f"/api/v1/sessions/{random.choice(sess)}"),
        (2, lambda: f"/api/v1/sessions/{random.choice(sess)}/events"),
        (2, lambda: f"/api/v1/sessions/{random.choice(sess)}/fit"),
        (1, lambda: "/api/v1/auth/me"),
    ]
    if audit:
        choices.append((1, lambda: "/api/v1/audit?limit=20"))
    return choices


async def _load(
    port: int,
    auth: str,
    ids: dict[str, list[str]],
    rate: float,
    seconds: float,
    choices: Choices | None = None,
) -> tuple[list[float], int, dict[int, int]]:
    """Open-loop load: ``rate`` requests/s for ``seconds`` from ``choices`` (default the mix)."""
    choices = choices or read_mix(ids)
    weights = [w for w, _ in choices]
    latencies: list[float] = []
    codes: dict[int, int] = {}
    errors = 0
    pool: asyncio.Queue[_Conn] = asyncio.Queue()
    conns = [_Conn("127.0.0.1", port, auth) for _ in range(32)]
    for conn in conns:
        pool.put_nowait(conn)

    async def one(path: str, due: float) -> None:
        nonlocal errors
        conn = await pool.get()
        try:
            status = await asyncio.wait_for(conn.get(path), timeout=5.0)
            codes[status] = codes.get(status, 0) + 1
            if status != 200:
                errors += 1
        except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError):
            errors += 1
            conn.close()
        finally:
            pool.put_nowait(conn)
        # Latency from when the request was due (open loop: waiting for a connection counts).
        latencies.append(time.perf_counter() - due)

    tasks = []
    start = time.perf_counter()
    for i in range(int(rate * seconds)):
        due = start + i / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        path = random.choices(choices, weights)[0][1]()
        tasks.append(asyncio.create_task(one(path, due)))
    await asyncio.gather(*tasks)
    for conn in conns:
        conn.close()
    return latencies, errors, codes


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _fmt_rate(t: Any) -> str:
    if t.missed_rate is None:
        return "n/a (the controller publishes no timing channel)"
    return f"{t.missed} of {t.samples} ticks = {100 * t.missed_rate:.4f} %"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="load window, s (default 60)")
    p.add_argument("--idle-seconds", type=float, default=20.0, help="window without load, s")
    p.add_argument("--rate", type=float, default=200.0, help="requests per second (default 200)")
    p.add_argument("--controller", choices=["auto", "real", "fake"], default="auto")
    args = p.parse_args(argv)
    if not (0 < args.seconds <= 3600 and 0 < args.idle_seconds <= 3600 and 0 < args.rate <= 5000):
        p.error("--seconds and --idle-seconds must be in (0, 3600], --rate in (0, 5000]")

    use_real = args.controller == "real" or (
        args.controller == "auto" and _real_controller_exists()
    )
    station = f"bench{uuid.uuid4().hex[:8]}"
    work = Path(tempfile.mkdtemp(prefix="limpact-bench-"))
    data = work / "data"
    password = uuid.uuid4().hex
    (work / "pw").write_text(password + "\n")
    env = {k: v for k, v in os.environ.items() if k != "LIMPACT_DATABASE_URL"}
    subprocess.run(
        [
            sys.executable,
            "-m",
            "server",
            "user",
            "add",
            "bench",
            "--role",
            "admin",
            "--password-file",
            str(work / "pw"),
            "--data-dir",
            str(data),
        ],
        cwd=ROOT,
        env=env,
        check=True,
        capture_output=True,
        timeout=120,
    )
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    cmd = [
        sys.executable,
        "-m",
        "server",
        "serve",
        "--data-dir",
        str(data),
        "--port",
        str(port),
        "--station",
        station,
    ]
    if not use_real:
        cmd += [
            "--controller-command",
            "{python} -m tests.server.fake_controller --station {station} --backend {backend}",
        ]
    log = open(work / "server.log", "wb")  # noqa: SIM115 - closed in finally
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=log)
    reader: RingReader | None = None
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{base}/api/v1/health", timeout=1.0).status_code == 200:
                    break
            if server.poll() is not None:
                raise SystemExit(f"the server exited; see {work / 'server.log'}")
            time.sleep(0.2)
        token = httpx.post(
            f"{base}/api/v1/auth/token", data={"username": "bench", "password": password}
        ).json()
        headers = {"Authorization": f"Bearer {token['access_token']}"}
        ids: dict[str, list[str]] = {"patients": [], "sessions": []}
        with httpx.Client(base_url=base, headers=headers, timeout=10.0) as c:
            for i in range(50):
                r = c.post("/api/v1/patients", json={**PATIENT, "code": f"bench-{i:03d}"})
                ids["patients"].append(r.json()["id"])
            for pid in ids["patients"][:20]:
                sid = c.post("/api/v1/sessions", json={"patient_id": pid}).json()["id"]
                c.post(f"/api/v1/sessions/{sid}/fit", json=FIT)
                c.post(f"/api/v1/sessions/{sid}/events", json={"text": "bench note"})
                ids["sessions"].append(sid)
            alive = False
            end = time.monotonic() + 60
            while time.monotonic() < end and not alive:
                alive = c.get("/api/v1/status").json()["controller"]["alive"]
                time.sleep(0.2)
        kind = (
            "real controller (limpact controller --backend sim)"
            if use_real
            else "fake controller (tests/server/fake_controller.py; no `limpact controller`)"
        )
        print(f"controller: {kind}; alive: {alive}")
        if alive:
            reader = RingReader(station)
            reader.start()
        time.sleep(2.0)
        # The load generator stands for clients on other machines: keep it off the CPU the
        # controller pins itself to (the last one), as the server keeps itself.
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) >= 2:
            os.sched_setaffinity(0, set(cpus[:-1]))
        if reader:
            reader.phase = "idle"
        idle_cpu0 = _cpu_s(server.pid)
        time.sleep(args.idle_seconds)
        idle_cpu = (_cpu_s(server.pid) - idle_cpu0) / args.idle_seconds
        if reader:
            reader.phase = "load"
        t0, server_cpu0, client_cpu0 = time.perf_counter(), _cpu_s(server.pid), time.process_time()
        latencies, errors, codes = asyncio.run(
            _load(port, headers["Authorization"], ids, args.rate, args.seconds)
        )
        elapsed = time.perf_counter() - t0
        server_cpu = _cpu_s(server.pid) - server_cpu0
        client_cpu = time.process_time() - client_cpu0
        if reader:
            reader.phase = "after"
            reader.stop()
        lat_ms = np.asarray(latencies) * 1e3
        print(
            f"load: {len(latencies)} requests in {elapsed:.1f} s = "
            f"{len(latencies) / elapsed:.1f} req/s (target {args.rate:g}); status codes "
            f"{dict(sorted(codes.items()))}; errors {errors}"
        )
        print(
            f"latency ms: p50 {np.percentile(lat_ms, 50):.2f}  "
            f"p90 {np.percentile(lat_ms, 90):.2f}  p99 {np.percentile(lat_ms, 99):.2f}  "
            f"max {lat_ms.max():.2f}  (target p99 <= 25)"
        )
        n = max(1, len(latencies))
        print(
            f"server CPU idle {100 * idle_cpu:.1f} % of a core; CPU per request: server "
            f"{1e3 * server_cpu / n:.2f} ms, load generator "
            f"{1e3 * client_cpu / n:.2f} ms; load average {os.getloadavg()[0]:.1f} on "
            f"{os.cpu_count()} CPUs"
        )
        if reader:
            idle, load = reader.timing("idle"), reader.timing("load")
            for name, t in (("idle", idle), ("load", load)):
                p99 = "n/a" if t.late_p99_us is None else f"{t.late_p99_us:.0f} us"
                print(
                    f"controller missed deadlines, {name}: {_fmt_rate(t)}; lateness p99 {p99}; "
                    f"{reader.bursts(name)}"
                )
            if idle.missed_rate is not None and load.missed_rate is not None:
                ratio = (
                    (load.missed_rate / idle.missed_rate)
                    if idle.missed_rate
                    else float("inf")
                    if load.missed_rate
                    else 1.0
                )
                print(f"missed-deadline rate ratio load/idle: {ratio:.2f}")
        else:
            print("controller missed deadlines: not measured (no live controller)")
        return 0
    finally:
        if reader is not None:
            with contextlib.suppress(Exception):
                reader.client.detach()
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
