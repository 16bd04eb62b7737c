"""What storing recordings in the database costs (issue 16: recordings every station can reach).

Sixty seconds of real telemetry (the offline simulator's torque PRBS trial, as in
``bench_recording.py``) are recorded by the server's :class:`TrialRecorder` in the drains and
batches of a real trial, with a :class:`ChunkUploader` copying every batch into the database.
Prints, for SQLite (a fresh file) and PostgreSQL (``LIMPACT_TEST_POSTGRES_URL``, or a throwaway
cluster when the PostgreSQL binaries are installed):

* bytes stored in the database per second of recording (chunk payloads, and the table's size
  on disk where the database tells it);
* the write of one chunk (one recorder batch of 0.5 s, one transaction): p50 / p99 / max;
* the recorder thread's extra cost per batch for handing the chunk over (p50 / p99, us): the
  only part on the recording's path. The controller is another process: nothing here runs in it.

Usage: python benchmarks/bench_recording_store.py [--seconds 60] [--json] [--no-postgres]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib
import json
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import text

from server.db.engine import Database
from server.db.migrate import upgrade
from server.db.models import ClinicalSession, Patient, Protocol, Trial, User
from server.trials.chunks import ChunkUploader, _Chunk
from server.trials.recording import TrialRecorder

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_recording import TiledSource, real_telemetry


def _trial(db: Database) -> str:
    with db.writer() as s:
        u = User(username="bench", role="clinician", password_hash="-")
        p = Patient(
            code="BENCH", birth_year=1970, sex="f", body_mass_kg=70.0, height_m=1.7,
            affected_side="left",
        )  # fmt: skip
        s.add_all([u, p])
        s.flush()
        cs = ClinicalSession(patient_id=p.id, operator_id=u.id, station="bench")
        pr = Protocol(name="bench", version=1, kind="torque", body={}, duration_s=60.0)
        s.add_all([cs, pr])
        s.flush()
        t = Trial(
            session_id=cs.id, protocol_id=pr.id, run=1, status="completed", started_by=u.id,
            mode="torque", limits={}, n_samples=0, recording_path="bench.arrows",
        )  # fmt: skip
        s.add(t)
        s.commit()
        return t.id


class _TimedSink:
    """The uploader, with the recorder-side hand-over timed."""

    def __init__(self, up: ChunkUploader) -> None:
        self.up = up
        self.handover_s: list[float] = []

    def chunk(self, end: int, first_row: int, rows: int) -> None:
        t0 = time.perf_counter()
        self.up.chunk(end, first_row, rows)
        self.handover_s.append(time.perf_counter() - t0)

    def close(self, *, sha256: str, rows: int, size: int) -> None:
        self.up.close(sha256=sha256, rows=rows, size=size)

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.up.wait(timeout_s)

    def discard(self) -> None:
        self.up.discard()


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def measure(url: str, block: np.ndarray, seconds: float, work: Path) -> dict[str, Any]:
    db = Database.open(url)
    try:
        upgrade(db.engine)
        tid = _trial(db)
        path = work / f"{db.dialect}.arrows"
        total = round(seconds * 1000)
        # 1. a trial's recording as it is made: drains of 50 samples, batches of 500, uploaded
        up = ChunkUploader(db, tid, path, outcome_wait_s=0.0)
        sink = _TimedSink(up)
        source = TiledSource(block, total)
        rec = TrialRecorder(source, path, tid, sink=sink, sink_wait_s=60.0)
        while rec.stats.last_tick is None or source.total - 1 > rec._last_tick:
            rec.drain_once()
        stats = rec.stop(timeout_s=60.0)
        assert stats.complete and stats.stored, stats
        size = path.stat().st_size
        table_bytes = None
        if db.dialect == "postgresql":
            with db.reader() as s:
                table_bytes = int(
                    s.execute(
                        text("SELECT pg_total_relation_size('recording_chunks')")
                    ).scalar_one()
                )
        # 2. the same chunks again, one per transaction, as a trial at real time writes them
        #    (a batch every 0.5 s: the uploader finds one chunk waiting each time)
        with db.writer() as s:
            layout = [
                _Chunk(int(seq), int(first), int(n), int(off), int(off) + int(length))
                for seq, first, n, off, length in s.execute(
                    text(
                        "SELECT seq, first_row, rows, byte_offset, length(payload) FROM "
                        "recording_chunks WHERE trial_id = :t ORDER BY seq"
                    ),
                    {"t": tid},
                )
            ]
            s.execute(text("DELETE FROM recording_chunks"))
            s.commit()
        one = ChunkUploader(db, tid, path, outcome_wait_s=0.0)
        write_s: list[float] = []
        for c in layout:
            t0 = time.perf_counter()
            one._store([c])
            write_s.append(time.perf_counter() - t0)
        data = path.read_bytes()
        assert hashlib.sha256(data).hexdigest() == stats.sha256
        return {
            "dialect": db.dialect,
            "seconds": seconds,
            "samples": stats.samples,
            "batches": stats.batches,
            "chunks": up.stats.chunks,
            "payload_bytes": up.stats.bytes,
            "bytes_per_s_of_recording": up.stats.bytes / seconds,
            "mb_per_30_min": up.stats.bytes / seconds * 1800 / 1e6,
            "table_bytes_per_s": None if table_bytes is None else table_bytes / seconds,
            "trial_upload_commits": up.stats.commits,
            "trial_upload_failures": up.stats.failures,
            "chunk_write_ms_p50": _pct(write_s, 50) * 1e3,
            "chunk_write_ms_p99": _pct(write_s, 99) * 1e3,
            "chunk_write_ms_max": max(write_s) * 1e3,
            "chunk_writes": len(write_s),
            "chunk_bytes_mean": size / max(len(layout), 1),
            "handover_us_p50": _pct(sink.handover_s, 50) * 1e6,
            "handover_us_p99": _pct(sink.handover_s, 99) * 1e6,
        }
    finally:
        db.close()


@contextlib.contextmanager
def _postgres() -> Iterator[str | None]:
    url = os.environ.get("LIMPACT_TEST_POSTGRES_URL")
    if url:
        yield url
        return
    try:  # the test suite's throwaway cluster (tests/server/conftest.py)
        conftest: Any = importlib.import_module("tests.server.conftest")
    except ImportError:
        yield None
        return
    PG, ThrowawayPostgres = conftest.PG, conftest.ThrowawayPostgres
    new_postgres_database = conftest.new_postgres_database
    if PG.kind != "throwaway" or PG.bindir is None:
        yield None
        return
    with ThrowawayPostgres(PG.bindir) as cluster:
        yield new_postgres_database(cluster.url, "bench")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-postgres", action="store_true")
    args = parser.parse_args(argv)
    if not 5 <= args.seconds <= 3600:
        sys.stderr.write(f"--seconds {args.seconds} is out of range; allowed 5-3600\n")
        return 2
    warnings.filterwarnings("ignore")
    block = real_telemetry(min(args.seconds, 60.0))
    results = []
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        results.append(measure(f"sqlite:///{work / 'bench.db'}", block, args.seconds, work))
        if not args.no_postgres:
            with _postgres() as pg:
                if pg is None:
                    sys.stderr.write("no PostgreSQL (LIMPACT_TEST_POSTGRES_URL, binaries)\n")
                else:
                    results.append(measure(pg, block, args.seconds, work))
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    for r in results:
        table = (
            f", table on disk {r['table_bytes_per_s'] / 1e3:.1f} kB/s"
            if r["table_bytes_per_s"]
            else ""
        )
        print(f"{r['dialect']}: {r['seconds']:g} s recorded, {r['samples']} samples")
        print(
            f"  in the database: {r['bytes_per_s_of_recording'] / 1e3:.1f} kB per second of "
            f"recording ({r['mb_per_30_min']:.0f} MB per 30 min){table}; {r['chunks']} chunks "
            f"in {r['trial_upload_commits']} commits"
        )
        print(
            f"  one chunk write ({r['chunk_bytes_mean'] / 1e3:.0f} kB, one transaction): "
            f"p50 {r['chunk_write_ms_p50']:.2f} ms, p99 {r['chunk_write_ms_p99']:.2f} ms, "
            f"max {r['chunk_write_ms_max']:.2f} ms ({r['chunk_writes']} writes)"
        )
        print(
            f"  recorder thread hand-over per batch: p50 {r['handover_us_p50']:.1f} us, "
            f"p99 {r['handover_us_p99']:.1f} us"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
