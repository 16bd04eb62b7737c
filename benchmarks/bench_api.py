"""API under load: mixed authenticated reads at a fixed rate against a live ``limpact serve``.

Starts ``python -m server serve`` on loopback in a temporary data directory (SQLite), with the
real controller (``limpact controller --backend sim``) when it exists, else the test suite's
fake controller (it says which), creates an admin, seeds patients and sessions, warms the
server up (``--warmup-seconds`` of the load, not counted: the first request of each kind
compiles its SQL), then runs ``--pairs`` pairs of blocks, idle and load, in the order
idle-load, load-idle, idle-load, ... (ABBA, so that a drift of the machine's own noise falls
on both alike), ``--seconds`` of load in all (default 60) and as much idle:

- load blocks: ``--rate`` requests/s (default 200), open loop (requests are sent on schedule
  whether or not earlier ones have answered), a mix of status, patient, session, event, fit,
  audit and me reads; latency p50/p90/p99/max from when each request was due, errors;
  with ``--writes-per-s`` W, W session notes/s beside them (each a commit, so the server's read
  cache is emptied W times a second), their own latencies; with ``--cpu-hog``, a busy loop
  shares the server's CPU throughout (as if the machine, or a stretch of the VM, were about
  half as fast);
- both: the controller's missed deadlines, from every sample of the station's telemetry ring
  (read directly through ``LinkClient`` and filed by tick), with the server's own rules
  (server/station/monitor.py); the ratio load/idle with a bootstrap 95 % interval over the pairs;
  what the guest kernel did to the controller's real-time thread (run delay, involuntary
  switches, interrupts on its CPU).

The load generator keeps off the last CPU, where the controller pins itself (as the server
does); it speaks HTTP/1.1 by hand over 32 keep-alive connections so that it costs little CPU.
Traffic goes to 127.0.0.1 only; every loop is bounded in time. Exit code 1 when a target is
missed (p99 <= 25 ms, 0 errors, the rate achieved, the ratio no worse beyond the noise).

    .venv/bin/python benchmarks/bench_api.py [--seconds 60] [--rate 200] [--pairs 20]
        [--writes-per-s 0] [--cpu-hog] [--latency-csv FILE]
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
from collections.abc import Coroutine
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.rt.link import LinkClient, station_holder_pid  # noqa: E402
from server.station.monitor import timing_of  # noqa: E402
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
    """Reads every sample of the station's ring and files it under the phase it belongs to.

    Setting :attr:`phase` marks the next tick the controller will publish as the first of the
    new phase, so samples are filed by tick, not by when the reader happened to copy them.
    """

    def __init__(self, station: str) -> None:
        super().__init__(daemon=True)
        self.client = LinkClient.attach(station, timeout_s=30.0)
        self._ticks: list[np.ndarray] = []
        self._vals: list[np.ndarray] = []
        self._lost: list[tuple[int, int]] = []  # (newest tick when noticed, samples lost)
        self._marks: list[tuple[int, str]] = []  # (first tick, phase), in order
        self._lock = threading.Lock()
        self._halt = threading.Event()
        newest = self.client.newest()
        self._after = newest[0] if newest is not None else -1  # read everything after this
        self.phase = "warmup"

    @property
    def phase(self) -> str:
        return self._marks[-1][1]

    @phase.setter
    def phase(self, name: str) -> None:
        newest = self.client.newest()
        first = newest[0] + 1 if newest is not None else 0
        with self._lock:
            self._marks.append((first, name))

    def run(self) -> None:
        tick = self._after
        while not self._halt.wait(0.05):
            ticks, vals, lost = self.client.read_since(tick)
            with self._lock:
                if ticks.size:
                    tick = int(ticks[-1])
                    self._ticks.append(ticks)
                    self._vals.append(vals)
                if lost:
                    self._lost.append((tick, lost))

    def segments(self) -> list[tuple[str, np.ndarray, int]]:
        """Each phase segment in order: (phase, its samples' values, samples lost in it)."""
        with self._lock:
            ticks = np.concatenate(self._ticks) if self._ticks else np.empty(0, np.int64)
            vals = (
                np.concatenate(self._vals) if self._vals else np.empty((0, self.client.n_channels))
            )
            marks, lost = list(self._marks), list(self._lost)
        out = []
        for i, (first, name) in enumerate(marks):
            end = marks[i + 1][0] if i + 1 < len(marks) else np.iinfo(np.int64).max
            sel = (ticks >= first) & (ticks < end)
            n_lost = sum(k for t, k in lost if first <= t < end)
            out.append((name, vals[sel], n_lost))
        return out

    def _of_phase(self, phase: str) -> list[tuple[np.ndarray, int]]:
        """The segments of ``phase``: named ``phase`` or ``phase-<block>``."""
        return [
            (v, k)
            for name, v, k in self.segments()
            if name == phase or name.startswith(phase + "-")
        ]

    def timing(self, phase: str) -> Any:
        """The server's timing figures over every sample of ``phase`` (all its segments)."""
        segs = self._of_phase(phase)
        vals = (
            np.concatenate([v for v, _ in segs]) if segs else np.empty((0, self.client.n_channels))
        )
        return timing_of(self.client.channel_names, vals, sum(k for _, k in segs), phase)

    def bursts(self, phase: str) -> str:
        """How the missed ticks of ``phase`` cluster: runs of consecutive late ticks (a run is
        one stall of the controller), the longest, and the worst lateness."""
        segs = [v for v, _ in self._of_phase(phase) if v.size]
        if not segs:
            return "no samples"
        names = self.client.channel_names
        if "lateness_us" not in names:
            return "no lateness channel"
        runs: list[np.ndarray] = []
        worst = 0.0
        for vals in segs:
            late = vals[:, names.index("lateness_us")]
            missed = (late > 1000.0).astype(int)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], missed, [0]])))
            runs.append(edges[1::2] - edges[0::2])
            worst = max(worst, float(late.max()))
        all_runs = np.concatenate(runs)
        if not all_runs.size:
            return "no stalls"
        return (
            f"{all_runs.size} stall(s), longest {int(all_runs.max())} ticks, worst lateness "
            f"{worst / 1000.0:.1f} ms"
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
        return await self.request(f"GET {path} HTTP/1.1\r\n".encode() + self._prefix)

    async def post_json(self, path: str, body: bytes) -> int:
        head = (
            f"POST {path} HTTP/1.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n"
        )
        return await self.request(head.encode() + self._prefix + body)

    async def request(self, raw: bytes) -> int:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(raw)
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


async def _sleep_until(due: float) -> None:
    """Sleep until ``due`` (``time.perf_counter`` seconds), if it is still ahead."""
    delay = due - time.perf_counter()
    if delay > 0:
        await asyncio.sleep(delay)


async def _load(
    port: int,
    auth: str,
    ids: dict[str, list[str]],
    rate: float,
    seconds: float,
    choices: Choices | None = None,
    trail: list[tuple[float, float, str]] | None = None,
    writes_per_s: float = 0.0,
    write_latencies: list[float] | None = None,
) -> tuple[list[float], int, dict[int, int]]:
    """Open-loop load: ``rate`` requests/s for ``seconds`` from ``choices`` (default the mix);
    beside them ``writes_per_s`` notes/s added to the sessions (each a commit, which empties the
    server's read cache), their latencies into ``write_latencies`` and their errors counted."""
    choices = choices or read_mix(ids)
    weights = [w for w, _ in choices]
    latencies: list[float] = []
    codes: dict[int, int] = {}
    errors = 0
    pool: asyncio.Queue[_Conn] = asyncio.Queue()
    conns = [_Conn("127.0.0.1", port, auth) for _ in range(32)]
    for conn in conns:
        pool.put_nowait(conn)

    async def send(conn: _Conn, request: Coroutine[Any, Any, int], expect: int) -> None:
        """Await one request on ``conn``, counting its status, and an error unless ``expect``."""
        nonlocal errors
        try:
            status = await asyncio.wait_for(request, timeout=5.0)
            codes[status] = codes.get(status, 0) + 1
            if status != expect:
                errors += 1
        except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError):
            errors += 1
            conn.close()

    async def one(path: str, due: float) -> None:
        conn = await pool.get()
        try:
            await send(conn, conn.get(path), 200)
        finally:
            pool.put_nowait(conn)
        # Latency from when the request was due (open loop: waiting for a connection counts).
        latencies.append(time.perf_counter() - due)
        if trail is not None:
            trail.append((due, latencies[-1], path))

    async def writes() -> None:
        conn = _Conn("127.0.0.1", port, auth)
        body = b'{"text": "bench write"}'
        begin = time.perf_counter()
        for i in range(int(writes_per_s * seconds)):
            due = begin + i / writes_per_s
            await _sleep_until(due)
            path = f"/api/v1/sessions/{random.choice(ids['sessions'])}/events"
            await send(conn, conn.post_json(path, body), 201)
            if write_latencies is not None:
                write_latencies.append(time.perf_counter() - due)
        conn.close()

    tasks = [asyncio.create_task(writes())] if writes_per_s > 0 else []
    start = time.perf_counter()
    for i in range(int(rate * seconds)):
        due = start + i / rate
        await _sleep_until(due)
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


def _rt_thread(pid: int) -> int | None:
    """The thread of ``pid`` that runs under SCHED_FIFO or SCHED_RR (the controller's loop)."""
    with contextlib.suppress(OSError):
        for task in sorted(Path(f"/proc/{pid}/task").iterdir()):
            with contextlib.suppress(OSError, IndexError, ValueError):
                fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[38]) in (1, 2):  # field 41 of stat: the scheduling policy
                    return int(task.name)
    return None


class GuestProbe:
    """What the guest kernel did to the controller: how long its real-time thread waited
    runnable for the CPU (``run_delay`` of schedstat), its involuntary context switches, and
    the interrupts and softirqs its CPU served. A stall the guest did not cause (the
    hypervisor descheduling the virtual CPU) shows in none of them."""

    def __init__(self, pid: int | None, tid: int | None, cpu: int) -> None:
        self.pid, self.tid, self.cpu = pid, tid, cpu

    def snapshot(self) -> dict[str, int]:
        out: dict[str, int] = {}
        if self.pid is not None and self.tid is not None:
            task = Path(f"/proc/{self.pid}/task/{self.tid}")
            with contextlib.suppress(OSError, ValueError, IndexError):
                out["run_delay_ns"] = int((task / "schedstat").read_text().split()[1])
                for line in (task / "status").read_text().splitlines():
                    if line.startswith("nonvoluntary_ctxt_switches:"):
                        out["preemptions"] = int(line.split()[1])
        out["interrupts"] = self._column("/proc/interrupts")
        out["softirqs"] = self._column("/proc/softirqs")
        return out

    def _column(self, path: str) -> int:
        """Sum of this CPU's column of /proc/interrupts or /proc/softirqs."""
        total = 0
        with contextlib.suppress(OSError):
            lines = Path(path).read_text().splitlines()
            n_cpus = len(lines[0].split())
            for line in lines[1:]:
                cells = line.split()[1 : 1 + n_cpus]
                if len(cells) > self.cpu and cells[self.cpu].isdigit():
                    total += int(cells[self.cpu])
        return total


def _fmt_rate(t: Any) -> str:
    if t.missed_rate is None:
        return "n/a (the controller publishes no timing channel)"
    return f"{t.missed} of {t.samples} ticks = {100 * t.missed_rate:.4f} %"


def _ratio(load_missed: float, load_ticks: float, idle_missed: float, idle_ticks: float) -> float:
    """Missed-deadline rate under load over the rate without it (inf when only load missed)."""
    load_rate = load_missed / load_ticks if load_ticks else 0.0
    idle_rate = idle_missed / idle_ticks if idle_ticks else 0.0
    if idle_rate:
        return load_rate / idle_rate
    return float("inf") if load_rate else 1.0


def ratio_interval(
    idle: np.ndarray, load: np.ndarray, *, draws: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """95 % bootstrap interval of the load/idle missed-deadline ratio over the block pairs.

    ``idle`` and ``load`` are (pairs, 2) arrays of (missed, ticks) per block; pairs are
    resampled with replacement, so the interval shows how much the ratio owes to which blocks
    the machine's own stalls happened to fall in.
    """
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, idle.shape[0], size=(draws, idle.shape[0]))
    im, it = idle[idx, 0].sum(axis=1), idle[idx, 1].sum(axis=1)
    lm, lt = load[idx, 0].sum(axis=1), load[idx, 1].sum(axis=1)
    ratios = np.array([_ratio(a, b, c, d) for a, b, c, d in zip(lm, lt, im, it, strict=True)])
    # No interpolation between draws: a draw with misses under load only is inf, and inf - inf
    # would make the bound NaN.
    lo, hi = np.percentile(ratios, [2.5, 97.5], method="inverted_cdf")
    return float(lo), float(hi)


def block_schedule(pairs: int) -> list[tuple[str, int]]:
    """Idle and load blocks interleaved in pairs, the order alternating (idle-load, load-idle,
    ...), so that a drift of the machine's background noise falls on both alike."""
    out: list[tuple[str, int]] = []
    for k in range(pairs):
        out += [("idle", k), ("load", k)] if k % 2 == 0 else [("load", k), ("idle", k)]
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; exit 1 when a target is missed."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="load time in all, s (default 60)")
    p.add_argument("--rate", type=float, default=200.0, help="requests per second (default 200)")
    p.add_argument(
        "--pairs", type=int, default=20, help="idle/load block pairs the time is split in (20)"
    )
    p.add_argument("--controller", choices=["auto", "real", "fake"], default="auto")
    p.add_argument(
        "--warmup-seconds",
        type=float,
        default=2.0,
        help="load before the blocks, not counted (default 2)",
    )
    p.add_argument(
        "--cpu-hog",
        action="store_true",
        help="run a busy loop on the server's CPUs throughout (a machine about half as fast)",
    )
    p.add_argument(
        "--writes-per-s",
        type=float,
        default=0.0,
        help="session notes added per second beside the reads (default 0: reads only)",
    )
    p.add_argument(
        "--latency-csv",
        type=Path,
        help="write every request (due time s, latency s, path) to this CSV file",
    )
    args = p.parse_args(argv)
    if not (0 < args.seconds <= 3600 and 0 < args.rate <= 5000 and 1 <= args.pairs <= 100):
        p.error("--seconds must be in (0, 3600], --rate in (0, 5000], --pairs in 1..100")
    if not 0 <= args.writes_per_s <= 100:
        p.error(f"--writes-per-s {args.writes_per_s:g} is out of range; allowed 0-100")
    if not 0 <= args.warmup_seconds <= 60:
        p.error(f"--warmup-seconds {args.warmup_seconds:g} is out of range; allowed 0-60")
    block_s = args.seconds / args.pairs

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
    hog: subprocess.Popen[bytes] | None = None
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
        cpus = sorted(os.sched_getaffinity(0))
        ctl_pid = station_holder_pid(station) if alive else None
        probe = GuestProbe(ctl_pid, _rt_thread(ctl_pid) if ctl_pid else None, cpus[-1])
        if alive:
            reader = RingReader(station)
            reader.start()
        time.sleep(2.0)
        # The load generator stands for clients on other machines: keep it off the CPU the
        # controller pins itself to (the last one), as the server keeps itself.
        if len(cpus) >= 2:
            os.sched_setaffinity(0, set(cpus[:-1]))
        if args.cpu_hog:
            # Inherits this process's CPUs: the server's. The kernel shares them fairly, so
            # the server runs about half as fast whenever it has work.
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            print(f"CPU hog: a busy loop on CPUs {sorted(os.sched_getaffinity(0))} throughout")
        schedule = block_schedule(args.pairs)
        print(
            f"{len(schedule)} blocks of {block_s:g} s, idle and load interleaved "
            f"({', '.join(k for k, _ in schedule[:4])}, ...), {args.rate:g} req/s in load blocks"
        )
        latencies: list[float] = []
        write_lat: list[float] = []
        errors = 0
        codes: dict[int, int] = {}
        cpu_s = {"idle": 0.0, "load": 0.0}
        guest: dict[str, dict[str, int]] = {"idle": {}, "load": {}}
        client_cpu = 0.0
        trail: list[tuple[float, float, str]] = []
        if args.warmup_seconds > 0:
            asyncio.run(_load(port, headers["Authorization"], ids, args.rate, args.warmup_seconds))
        t_start = time.perf_counter()
        for kind_, k in schedule:
            if reader:
                reader.phase = f"{kind_}-{k}"
            before, cpu0, ccpu0 = probe.snapshot(), _cpu_s(server.pid), time.process_time()
            if kind_ == "load":
                lat, err, got = asyncio.run(
                    _load(
                        port,
                        headers["Authorization"],
                        ids,
                        args.rate,
                        block_s,
                        trail=trail,
                        writes_per_s=args.writes_per_s,
                        write_latencies=write_lat,
                    )
                )
                latencies += lat
                errors += err
                for code, n in got.items():
                    codes[code] = codes.get(code, 0) + n
            else:
                time.sleep(block_s)
            cpu_s[kind_] += _cpu_s(server.pid) - cpu0
            if kind_ == "load":
                client_cpu += time.process_time() - ccpu0
            after = probe.snapshot()
            for key in after.keys() & before.keys():
                guest[kind_][key] = guest[kind_].get(key, 0) + after[key] - before[key]
        if reader:
            reader.phase = "after"
            time.sleep(0.2)
            reader.stop()
        if args.latency_csv is not None:
            with open(args.latency_csv, "w") as f:
                f.write("due_s,latency_s,path\n")  # due: from the start of the first block
                f.writelines(f"{d - t_start:.6f},{lat_s:.6f},{path}\n" for d, lat_s, path in trail)
            print(f"every request's latency: {args.latency_csv}")
        lat_ms = np.asarray(latencies) * 1e3
        n = max(1, len(latencies))
        print(
            f"load: {len(latencies)} requests in {args.seconds:g} s of load blocks = "
            f"{len(latencies) / args.seconds:.1f} req/s (target {args.rate:g}); status codes "
            f"{dict(sorted(codes.items()))}; errors {errors}"
        )
        p99 = float(np.percentile(lat_ms, 99)) if lat_ms.size else float("inf")
        print(
            f"latency ms: p50 {np.percentile(lat_ms, 50):.2f}  "
            f"p90 {np.percentile(lat_ms, 90):.2f}  p99 {p99:.2f}  "
            f"max {lat_ms.max():.2f}  (target p99 <= 25)"
        )
        if write_lat:
            w_ms = np.asarray(write_lat) * 1e3
            print(
                f"writes beside the reads: {len(w_ms)} session notes "
                f"({len(w_ms) / args.seconds:.1f}/s, each a commit); latency ms: p50 "
                f"{np.percentile(w_ms, 50):.2f}  p99 {np.percentile(w_ms, 99):.2f}  "
                f"max {w_ms.max():.2f} (no target)"
            )
        print(
            f"server CPU idle {100 * cpu_s['idle'] / args.seconds:.1f} % of a core; CPU per "
            f"request: server {1e3 * cpu_s['load'] / n:.2f} ms, load generator "
            f"{1e3 * client_cpu / n:.2f} ms; load average {os.getloadavg()[0]:.1f} on "
            f"{os.cpu_count()} CPUs"
        )
        ok = errors == 0 and p99 <= 25.0 and len(latencies) >= 0.99 * args.rate * args.seconds
        if reader:
            per_block: dict[str, list[tuple[int, int]]] = {"idle": [], "load": []}
            for name, vals, lost in reader.segments():
                kind_ = name.split("-")[0]
                if kind_ in per_block:
                    t = timing_of(reader.client.channel_names, vals, lost, name)
                    per_block[kind_].append((t.missed or 0, t.samples))
            idle_t, load_t = reader.timing("idle"), reader.timing("load")
            for name, t in (("idle", idle_t), ("load", load_t)):
                p99_late = "n/a" if t.late_p99_us is None else f"{t.late_p99_us:.0f} us"
                blocks = " ".join(str(m) for m, _ in per_block[name])
                print(
                    f"controller missed deadlines, {name}: {_fmt_rate(t)}; lateness p99 "
                    f"{p99_late}; {reader.bursts(name)}; per block: {blocks}"
                )
            for name in ("idle", "load"):
                g = guest[name]
                print(
                    f"guest kernel on the controller's CPU {probe.cpu}, {name}: its real-time "
                    f"thread waited {g.get('run_delay_ns', 0) / 1e6:.3f} ms runnable, "
                    f"{g.get('preemptions', 0)} involuntary switches; "
                    f"{g.get('interrupts', 0) / args.seconds:.0f} interrupts/s, "
                    f"{g.get('softirqs', 0) / args.seconds:.0f} softirqs/s"
                )
            if idle_t.missed_rate is not None and load_t.missed_rate is not None:
                idle_a = np.asarray(per_block["idle"], dtype=float)
                load_a = np.asarray(per_block["load"], dtype=float)
                ratio = _ratio(load_a[:, 0].sum(), load_a[:, 1].sum(),
                               idle_a[:, 0].sum(), idle_a[:, 1].sum())  # fmt: skip
                lo, hi = ratio_interval(idle_a, load_a)
                if idle_a[:, 0].sum() == 0 and load_a[:, 0].sum() == 0:
                    verdict = "met (no deadline missed in either; the ratio is taken as 1)"
                elif ratio <= 1.0:
                    verdict = "met (no worse under load)"
                elif lo <= 1.0:
                    verdict = "higher under load in this run, but within the noise (1 is inside)"
                else:
                    verdict = "NOT MET (worse under load beyond the noise)"
                    ok = False
                print(
                    f"missed-deadline rate ratio load/idle: {ratio:.2f} (95 % interval over the "
                    f"{args.pairs} pairs {lo:.2f}-{hi:.2f}); target no worse: {verdict}"
                )
        else:
            print("controller missed deadlines: not measured (no live controller)")
        print("targets met" if ok else "TARGET MISSED")
        return 0 if ok else 1
    finally:
        if hog is not None:
            hog.kill()
            hog.wait(timeout=10)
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
