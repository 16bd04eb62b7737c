"""Recording size and export time of a long trial (issue 5: 30 min <= 400 MB, export <= 60 s).

Sixty seconds of real telemetry are produced by the offline simulator (a patient's arm under
a torque PRBS program, the station's full sample every tick); the recorder is then fed that
data, tiled with increasing ticks and advancing UTC time, in 50-sample drains as the real ring
gives them, until the requested duration (default 30 min) is on disk. The file is then exported
as a BIDS bundle. Prints the size per minute, the total, the write rate and the export time.

Usage: python benchmarks/bench_recording.py [--minutes 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from controller.anthropometry import patient_arm
from controller.control.station import CHANNELS
from controller.protocols.protocol import Block, Protocol, compile_protocol
from controller.sim.runner import build_simulation
from server.exports.bids import ExportTrial, export_session
from server.trials.recording import TrialRecorder, read_recording

NAMES = tuple(n for n, _ in CHANNELS)


def real_telemetry(seconds: float = 60.0) -> np.ndarray:
    """(n, channels) station samples of a torque PRBS trial on a 75 kg patient's arm."""
    block = Block(
        "torque_prbs", joints=(1, 2, 4), amplitude=3.0, prbs_bits=12, periods=1, repetitions=15
    )
    prog = compile_protocol(Protocol("bench", (block,), start_pose_rad=(0.35, 0.35, 0.0, 1.2)))
    n = round(seconds * 1000)
    sim = build_simulation(
        load=patient_arm(75.0, 0.30, 0.22), q0_rad=np.array([0.35, 0.35, 0.0, 1.2])
    )
    log = sim.run_program(
        prog.ref_angle_rad[:n], prog.ref_velocity_rad_s[:n], prog.ref_torque_nm[:n], mode=prog.mode
    )
    return log.samples


class TiledSource:
    """Replays the real telemetry over and over as if a long trial were running."""

    channel_names = NAMES

    def __init__(self, block: np.ndarray, total: int, chunk: int = 50) -> None:
        self.block = block
        self.total = total
        self.chunk = chunk
        self.utc = NAMES.index("utc_s")
        self.t0 = time.time()

    def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        start = tick + 1
        stop = min(start + self.chunk, self.total)
        ticks = np.arange(start, stop, dtype=np.int64)
        rows = self.block[ticks % self.block.shape[0]].copy()
        rows[:, self.utc] = self.t0 + ticks / 1000.0
        return ticks, rows, 0


def run(minutes: float) -> dict[str, float]:
    warnings.filterwarnings("ignore")
    block = real_telemetry()
    total = round(minutes * 60_000)
    with tempfile.TemporaryDirectory() as td:
        path = Path(td) / "long.arrows"
        source = TiledSource(block, total)
        rec = TrialRecorder(source, path, "bench")
        t0 = time.perf_counter()
        while rec.stats.last_tick is None or source.total - 1 > rec._last_tick:
            rec.drain_once()
        stats = rec.stop()
        write_s = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
        r = read_recording(path)
        t1 = time.perf_counter()
        out = export_session(
            Path(td) / "bundle.zip",
            subject="bench",
            session="1",
            trials=[ExportTrial(1, "prbs", path, [(0.5, 60.0, "torque_prbs")])],
            session_metadata={"benchmark": True},
        )
        export_s = time.perf_counter() - t1
        return {
            "minutes": minutes,
            "samples": float(stats.samples),
            "read_back_samples": float(r.n_samples),
            "file_mb": size_mb,
            "mb_per_minute": size_mb / minutes,
            "projected_30_min_mb": size_mb / minutes * 30.0,
            "write_s": write_s,
            "samples_per_s_written": stats.samples / write_s,
            "export_s": export_s,
            "bundle_mb": out["bytes"] / 1e6,
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if not 0.1 <= args.minutes <= 120:
        sys.stderr.write(f"--minutes {args.minutes} is out of range; allowed 0.1-120\n")
        return 2
    r = run(args.minutes)
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(
        f"recording of {r['minutes']:g} min ({r['samples']:.0f} samples, "
        f"{r['read_back_samples']:.0f} read back)"
    )
    print(
        f"  file {r['file_mb']:.1f} MB = {r['mb_per_minute']:.2f} MB/min -> "
        f"{r['projected_30_min_mb']:.0f} MB per 30 min (target <= 400 MB: "
        f"{'met' if r['projected_30_min_mb'] <= 400 else 'MISSED'})"
    )
    print(
        f"  written at {r['samples_per_s_written'] / 1000:.0f} k samples/s ({r['write_s']:.1f} s)"
    )
    print(
        f"  BIDS bundle {r['bundle_mb']:.0f} MB exported in {r['export_s']:.1f} s "
        f"(target <= 60 s: {'met' if r['export_s'] <= 60 else 'MISSED'})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
