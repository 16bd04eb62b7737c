"""Benchmark of what the controller process costs: resident memory and start-up time.

Three cases, each a real process started as the console starts it:

``sim``
    ``limpact controller`` with the simulated backend, real-time grants as in production
    (SCHED_FIFO, pinned, ``mlockall``).
``daq``
    the same with the DAQ backend, on the recorded-I/O stand-in of ``nidaqmx``
    (``tests/controller/hw/fake_nidaqmx.py``, paced at 1 kHz by a sleeping sample-clock wait)
    and ``examples/daq-station.toml``: everything the hardware process imports but the NI
    driver itself.
``serve``
    ``python -m server serve`` with its simulated controller: the time from liveness
    (``GET /api/v1/health`` 200) to readiness (``GET /api/v1/health/ready`` 200), and the
    resident memory of the server and of its controller.

For ``sim`` and ``daq``: start-up is measured from the spawn to the first published tick (tick
0, the segment shows a sample) and to the loop's first heartbeat; the resident memory
(``VmRSS``) is sampled every 0.1 s for ``--seconds`` after the first beat and its maximum is
reported, with the biggest mappings and the heavy modules the process loaded. Printed with
PASS/FAIL against the targets (issue 14)::

    RSS <= 300 MB (sim), <= 150 MB (daq); spawn -> first tick <= 2 s; health -> ready <= 2 s

Examples::

    .venv/bin/python benchmarks/bench_footprint.py
    .venv/bin/python benchmarks/bench_footprint.py --case daq --seconds 5 --json
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.rt.link import LinkClient, segment_path  # noqa: E402
from tests.server.live import free_port  # noqa: E402

TARGET_RSS_MB = {"sim": 300.0, "daq": 150.0}
TARGET_START_S = 2.0
TARGET_READY_S = 2.0
#: Modules a 1 kHz process should not need; reported when loaded.
HEAVY = (
    "control",
    "scipy",
    "matplotlib",
    "numba",
    "llvmlite",
    "pinocchio",
    "pandas",
    "pyarrow",
    "fastapi",
    "sqlalchemy",
    "pydantic",
    "nidaqmx",
)

# The child: runs the controller command in-process so that it can report its modules on exit.
# For the DAQ backend it installs the stand-in as ``nidaqmx`` first, paced at 1 kHz.
_CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
backend, station, seconds = sys.argv[2], sys.argv[3], sys.argv[4]
argv = ["controller", "--station", station, "--seconds", seconds]
if backend == "daq":
    import collections
    from tests.controller.hw.fake_nidaqmx import FakeNidaqmx

    fake = FakeNidaqmx()
    fake.log = collections.deque(maxlen=1000)  # the stand-in records every call
    period = 1e-3
    state = {"next": None}

    def wait(handle, timeout, is_late_ref):  # the card's 1 kHz sample clock
        now = time.monotonic()
        nxt = state["next"] or now
        late = now > nxt + period
        if not late and nxt > now:
            time.sleep(nxt - now)
        state["next"] = (nxt if not late else now) + period
        is_late_ref._obj.value = int(late)
        return 0

    fake._lib.lib_importer.windll.DAQmxWaitForNextSampleClock = wait
    sys.modules["nidaqmx"] = fake
    argv += ["--backend", "daq", "--config", sys.argv[5]]
from controller.cli import main
rc = main(argv)
heavy = sys.argv[6].split(",")
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(heavy))
print(json.dumps({"rc": rc, "heavy_modules": loaded}), flush=True)
"""


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _biggest_mappings(pid: int, n: int = 6) -> list[tuple[str, float]]:
    sizes: collections.Counter[str] = collections.Counter()
    name = "[anon]"
    try:
        text = Path(f"/proc/{pid}/smaps").read_text()
    except OSError:
        return []
    for line in text.splitlines():
        parts = line.split()
        if parts and "-" in parts[0] and not parts[0].endswith(":"):
            path = parts[5] if len(parts) > 5 else "[anon]"
            name = (
                path.split("/site-packages/")[-1].split("/")[0]
                if "site-packages" in path
                else (path.rsplit("/", 1)[-1])
            )
        elif parts and parts[0] == "Rss:":
            sizes[name] += int(parts[1])
    return [(k, round(v / 1024, 1)) for k, v in sizes.most_common(n)]


def run_controller(backend: str, seconds: float) -> dict[str, Any]:
    """Start one controller process; measure start-up and resident memory."""
    station = f"bf-{backend}-{os.getpid()}"
    run_s = seconds + 30.0  # stopped by SIGTERM once measured
    cmd = [
        sys.executable,
        "-c",
        _CHILD,
        str(ROOT),
        backend,
        station,
        f"{run_s:g}",
        str(ROOT / "examples" / "daq-station.toml"),
        ",".join(HEAVY),
    ]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out: dict[str, Any] = {"case": backend}
    client: LinkClient | None = None
    try:
        deadline = t0 + 60.0
        while client is None and time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"the controller exited: {proc.communicate()[1][-2000:]}")
            with contextlib.suppress(Exception):
                if segment_path(station).exists():
                    client = LinkClient.attach(station)
            time.sleep(0.002)
        if client is None:
            raise RuntimeError("no segment within 60 s")
        out["spawn_to_segment_s"] = round(time.monotonic() - t0, 3)
        while client.newest() is None and time.monotonic() < deadline:
            time.sleep(0.001)
        out["spawn_to_first_tick_s"] = round(time.monotonic() - t0, 3)
        while not client.controller_alive(0.05) and time.monotonic() < deadline:
            time.sleep(0.001)
        out["spawn_to_first_beat_s"] = round(time.monotonic() - t0, 3)
        rss = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            kb = _rss_kb(proc.pid)
            if kb is not None:
                rss.append(kb)
            time.sleep(0.1)
        out["rss_max_mb"] = round(max(rss) / 1024, 1)
        out["rss_median_mb"] = round(sorted(rss)[len(rss) // 2] / 1024, 1)
        out["biggest_mappings_mb"] = _biggest_mappings(proc.pid)
    finally:
        if client is not None:
            client.detach()
        proc.terminate()
        try:
            stdout, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, _ = proc.communicate()
    last = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if last:
        out.update(json.loads(last[-1]))
    out["pass"] = bool(
        out.get("rss_max_mb", 1e9) <= TARGET_RSS_MB[backend]
        and out.get("spawn_to_first_tick_s", 1e9) <= TARGET_START_S
    )
    return out


def _status(url: str) -> int | None:
    import httpx

    try:
        return httpx.get(url, timeout=1.0).status_code
    except httpx.HTTPError:
        return None


def run_serve(seconds: float) -> dict[str, Any]:
    """Start ``limpact serve``; measure liveness -> readiness and the processes' memory."""
    port = free_port()
    station = f"bf-serve-{os.getpid()}"
    base = f"http://127.0.0.1:{port}/api/v1"
    out: dict[str, Any] = {"case": "serve"}
    with tempfile.TemporaryDirectory(prefix="bench-footprint-") as data:
        cmd = [
            sys.executable,
            "-m",
            "server",
            "serve",
            "--data-dir",
            data,
            "--port",
            str(port),
            "--station",
            station,
        ]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            deadline = t0 + 120.0
            t_health = t_ready = None
            while time.monotonic() < deadline and t_ready is None:
                if proc.poll() is not None:
                    raise RuntimeError(f"serve exited: {proc.communicate()[1][-2000:]}")
                if t_health is None and _status(f"{base}/health") == 200:
                    t_health = time.monotonic()
                if t_health is not None and _status(f"{base}/health/ready") == 200:
                    t_ready = time.monotonic()
                time.sleep(0.02)
            if t_health is None or t_ready is None:
                raise RuntimeError("not ready within 120 s")
            out["spawn_to_health_s"] = round(t_health - t0, 3)
            out["health_to_ready_s"] = round(t_ready - t_health, 3)
            time.sleep(seconds)
            out["server_rss_mb"] = round((_rss_kb(proc.pid) or 0) / 1024, 1)
            with contextlib.suppress(Exception):
                client = LinkClient.attach(station)
                pid = client.info.controller_pid
                client.detach()
                out["controller_rss_mb"] = round((_rss_kb(pid) or 0) / 1024, 1)
        finally:
            proc.terminate()
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
    out["pass"] = out.get("health_to_ready_s", 1e9) <= TARGET_READY_S
    return out


def _print(r: dict[str, Any]) -> None:
    verdict = "PASS" if r["pass"] else "FAIL"
    if r["case"] == "serve":
        print(
            f"serve: spawn -> health {r['spawn_to_health_s']:.2f} s, health -> ready "
            f"{r['health_to_ready_s']:.2f} s (target <= {TARGET_READY_S:g} s); server RSS "
            f"{r.get('server_rss_mb', 0):.0f} MB, its controller "
            f"{r.get('controller_rss_mb', 0):.0f} MB  {verdict}"
        )
        return
    print(
        f"{r['case']}: spawn -> segment {r['spawn_to_segment_s']:.2f} s, first tick "
        f"{r['spawn_to_first_tick_s']:.2f} s (target <= {TARGET_START_S:g} s), first beat "
        f"{r['spawn_to_first_beat_s']:.2f} s; RSS max {r['rss_max_mb']:.0f} MB, median "
        f"{r['rss_median_mb']:.0f} MB (target <= {TARGET_RSS_MB[r['case']]:g} MB)  {verdict}"
    )
    print(
        "   biggest mappings (MB): " + ", ".join(f"{k} {v:g}" for k, v in r["biggest_mappings_mb"])
    )
    print(f"   heavy modules loaded: {', '.join(r.get('heavy_modules', [])) or 'none'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--case", action="append", choices=["sim", "daq", "serve"])
    parser.add_argument("--seconds", type=float, default=5.0, help="seconds of RSS sampling")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    results = []
    for case in args.case or ["sim", "daq", "serve"]:
        r = run_serve(args.seconds) if case == "serve" else run_controller(case, args.seconds)
        results.append(r)
        if not args.json:
            _print(r)
    if args.json:
        print(json.dumps(results, indent=1))
    return 0 if all(r["pass"] for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
