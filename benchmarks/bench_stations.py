"""Ten stations' servers on one PostgreSQL, each with a session's write load: write p99 and the
chain.

Starts a throwaway PostgreSQL cluster (tests/server/conftest.py ``ThrowawayPostgres``: a Unix
socket, ``fsync=off`` and ``synchronous_commit=off``, so a commit costs less than on a real
server's disk; the figures are those of the chain's lock and the server, not of a disk), one
migrated database and ``--stations`` real ``limpact serve`` processes on it sharing one
installation key (tests/server/live.py ``LiveServer``; the first ``--controllers`` with their
simulated controllers, the others ``--no-controller``, which is what 2 cores allow).

Each station then runs, for ``--duration-s``, what an operator does to prepare a session, in a
loop: create a patient, open a session, store a fit, start the don checklist and confirm each
step, one write every ``--pace-s`` seconds (default 1 s: a checklist step a second, faster than
an operator confirms one; the stations' starts spread over one pace, after one unmeasured
preparation per station as a warm-up), while each station with a controller records a trial of
that length (an elbow PRBS; its recording's chunks go to the database as it is written). Every
one of these writes is audited (an audit row in the one chain). Printed: the write latency
p50/p99/max over all stations (target p99 <= 100 ms), per station p99, how long each server held
the chain's head lock per commit (``GET /audit/lock``, since the server started: p50/p99/max),
and a verify of the whole chain at the end. Then ``--flat-out-s`` seconds of the same writes
with no pause at all (every station as fast as its server answers): the saturation figures,
which have no target, printed so the head lock's queue under overload is seen.

Before that, in this process: the head lock's hold with ``--lock-writers`` processes (10)
writing a patient and its audit row each, with the chain row appended first in the transaction
(the lock held through all of it, as before issue 16) and last (at the commit, as now).

Usage: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_stations.py [--stations 10]
[--controllers 2] [--duration-s 60] [--pace-s 1] [--flat-out-s 30]``
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import secrets
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from server.db.engine import Database
from server.db.models import Patient
from server.domain import audit
from server.domain.audit import audit_key, verify
from tests.server.conftest import (
    ThrowawayPostgres,
    find_postgres_bin,
    new_postgres_database,
    postgres_search_path,
)
from tests.server.live import FIT, PATIENT, LiveServer, prbs_protocol, wait_for


def _pct(samples: list[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e3


def _load(
    server: LiveServer,
    until: float,
    pace_s: float,
    out: list[float],
    errors: list[str],
    offset_s: float = 0.0,
) -> None:
    """What an operator does to prepare sessions, in a loop until ``until``: one audited write
    every ``pace_s`` seconds (0: as fast as the server answers), the first after ``offset_s``
    (the stations' operators do not click in step). The latency is each POST's."""
    client = server.api()
    due = time.monotonic() + offset_s
    time.sleep(offset_s)

    def post(path: str, body: object) -> dict[str, object]:
        nonlocal due
        due += pace_s
        t0 = time.perf_counter()
        r = client.post(path, json=body)
        out.append(time.perf_counter() - t0)
        if r.status_code >= 400:
            errors.append(f"{server.station} POST {path}: {r.status_code} {r.text[:200]}")
            raise RuntimeError(errors[-1])
        result: dict[str, object] = r.json()
        time.sleep(max(0.0, due - time.monotonic()))
        return result

    n = 0
    while time.monotonic() < until:
        n += 1
        p = post("/patients", {**PATIENT, "code": f"B-{server.station[-6:]}-{pace_s:g}-{n}"})
        sid = post("/sessions", {"patient_id": p["id"]})["id"]
        post(f"/sessions/{sid}/fit", FIT)
        cl = post(f"/sessions/{sid}/checklists", {"kind": "don"})
        steps = cl["steps"]
        assert isinstance(steps, list)
        for step in steps:
            if time.monotonic() >= until:
                break
            post(f"/sessions/{sid}/checklists/{cl['id']}/steps/{step['key']}/confirm", {})


def _prepare_recording(server: LiveServer, seconds: float) -> tuple[str, str]:
    """A ready session and an elbow PRBS protocol of ``seconds``, dry-run: the dry-run (a
    simulation of the whole protocol, minutes of CPU on a busy machine) is done before the load
    starts, and the start reuses it. Returns (session id, protocol id)."""
    sid = server.ready_session(f"R-{server.station[-6:]}-{time.monotonic_ns()}")
    pid = str(server.post("/protocols", json=prbs_protocol("bench recording", seconds))["id"])
    r = server.api().post(f"/protocols/{pid}/dry-run", json={"session_id": sid}, timeout=900.0)
    if r.status_code != 200:
        raise RuntimeError(f"the dry-run was refused: {r.status_code} {r.text[:200]}")
    return sid, pid


def _recording(
    server: LiveServer, prepared: tuple[str, str], seconds: float, notes: list[str]
) -> None:
    """A station with a controller records a trial meanwhile: its recording's chunks go to the
    database as they are written (server/trials/chunks.py)."""
    try:
        trial = server.start_trial(*prepared)
        done = wait_for(
            lambda: (
                (t := server.api().get(f"/trials/{trial['id']}").json())["status"]
                not in ("starting", "running")
                and t
            ),
            seconds + 120.0,
            "the trial's end",
        )
        notes.append(
            f"{server.station} recorded a {seconds:.0f} s trial meanwhile: {done['status']}, "
            f"{done['lost_samples']} samples lost"
        )
    except Exception as exc:  # reported, not fatal: the write figures stand on their own
        notes.append(f"{server.station}: no recording ({exc})")


def _phase(
    servers: list[LiveServer],
    seconds: float,
    pace_s: float,
    recordings: list[tuple[LiveServer, tuple[str, str]]],
) -> tuple[dict[str, list[float]], list[str], list[str]]:
    samples: dict[str, list[float]] = {s.station: [] for s in servers}
    errors: list[str] = []
    notes: list[str] = []
    until = time.monotonic() + seconds
    threads = [
        threading.Thread(
            target=_load,
            args=(s, until, pace_s, samples[s.station], errors, pace_s * i / len(servers)),
        )
        for i, s in enumerate(servers)
    ] + [
        threading.Thread(target=_recording, args=(s, prep, seconds, notes))
        for s, prep in recordings
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return samples, errors, notes


def _lock_writer(url: str, key: str, mode: str, seconds: float, w: int, out: Any) -> None:
    """One writer process of :func:`lock_ab`: its commits, hold and wait times (s)."""
    db = Database.open(url, read_cache_rows=0)
    akey = audit_key(key)
    stop = time.monotonic() + seconds
    n = 0
    try:
        while time.monotonic() < stop:
            n += 1
            with db.writer() as s:
                if mode == "first":
                    audit.append(session=s, key=akey, user=None, action="bench.row",
                                 target_type="patient", defer=False)  # fmt: skip
                s.add(
                    Patient(
                        code=f"L{mode[0]}-{w}-{n}", birth_year=1960, sex="female",
                        body_mass_kg=70.0, height_m=1.7, affected_side="left",
                    )
                )  # fmt: skip
                s.flush()
                s.execute(select(func.count()).select_from(Patient)).scalar_one()
                if mode == "last":
                    audit.append(session=s, key=akey, user=None, action="bench.row",
                                 target_type="patient")  # fmt: skip
                s.commit()
    finally:
        db.close()
    held, wait = audit.LOCK_STATS.snapshot()
    out.put((n, held, wait))


def lock_ab(url: str, key: str, writers: int, seconds: float) -> None:
    """The head lock's hold with ``writers`` processes, each a loop of transactions of a
    patient's insert, a read and its audit row: the chain row appended first (the lock held
    through the whole transaction, as before issue 16) and last (at the commit, as now)."""
    ctx = multiprocessing.get_context("fork")
    for mode in ("first", "last"):
        out = ctx.Queue()
        procs = [
            ctx.Process(target=_lock_writer, args=(url, key, mode, seconds, w, out))
            for w in range(writers)
        ]
        for p in procs:
            p.start()
        results = [out.get(timeout=seconds + 120) for _ in procs]
        for p in procs:
            p.join()
        commits = sum(r[0] for r in results)
        held = [x for r in results for x in r[1]]
        wait = [x for r in results for x in r[2]]
        print(
            f"head lock, {writers} writer processes, chain row {mode}: {commits} commits "
            f"({commits / seconds:.0f}/s), held p50 {statistics.median(held) * 1e3:.2f} ms p99 "
            f"{_pct(held, 0.99):.2f} ms max {max(held) * 1e3:.2f} ms; waited for it p50 "
            f"{statistics.median(wait) * 1e3:.2f} ms p99 {_pct(wait, 0.99):.2f} ms",
            flush=True,
        )


def _report(
    servers: list[LiveServer],
    samples: dict[str, list[float]],
    errors: list[str],
    notes: list[str],
    seconds: float,
    pace_s: float,
    controllers: int,
) -> None:
    every = [x for v in samples.values() for x in v]
    pace = f"a write every {pace_s:g} s per station" if pace_s > 0 else "flat out"
    print(
        f"{len(servers)} stations ({controllers} with controllers) on one PostgreSQL, "
        f"{seconds:.0f} s of writes, {pace}: {len(every)} writes ({len(every) / seconds:.0f}/s), "
        f"{len(errors)} errors"
    )
    p99 = _pct(every, 0.99)
    verdict = ("ok" if p99 <= 100 else "MISSED") if pace_s > 0 else "saturation, no target"
    print(
        f"write latency p50 {statistics.median(every) * 1e3:.1f} ms, p99 {p99:.1f} ms, "
        f"max {max(every) * 1e3:.1f} ms (target p99 <= 100 ms): {verdict}"
    )
    for s in servers:
        lock = s.api().get("/audit/lock").json()  # since the server started
        print(
            f"  {s.station}: {len(samples[s.station])} writes, p99 "
            f"{_pct(samples[s.station], 0.99):.1f} ms; head lock held p50 "
            f"{lock['p50_ms']:.2f} ms p99 {lock['p99_ms']:.2f} ms max "
            f"{lock['max_ms']:.2f} ms over {lock['n']} commits; waited for it p50 "
            f"{lock['wait_p50_ms']:.2f} ms p99 {lock['wait_p99_ms']:.2f} ms"
        )
    for n in notes:
        print(f"  {n}")
    for e in errors[:5]:
        print(f"  error: {e}")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stations", type=int, default=10)
    ap.add_argument("--controllers", type=int, default=2)
    ap.add_argument("--duration-s", type=float, default=60.0, help="seconds of the paced load")
    ap.add_argument(
        "--pace-s", type=float, default=1.0, help="seconds between a station's writes (> 0)"
    )
    ap.add_argument(
        "--flat-out-s",
        type=float,
        default=30.0,
        help="then seconds of writes as fast as the servers answer (saturation; 0: none)",
    )
    ap.add_argument("--lock-writers", type=int, default=10, help="processes of the lock A/B")
    ap.add_argument("--lock-s", type=float, default=15.0, help="seconds of each lock run")
    ap.add_argument("--lock-only", action="store_true", help="only the in-process lock A/B")
    ap.add_argument("--start-timeout-s", type=float, default=600.0)
    args = ap.parse_args(argv)
    if not args.pace_s > 0:
        ap.error(f"--pace-s {args.pace_s:g}: must be > 0 (the flat-out phase is --flat-out-s)")
    key = secrets.token_urlsafe(32)
    work = Path(tempfile.mkdtemp(prefix="bench-stations-"))
    bindir = find_postgres_bin(postgres_search_path(os.environ))
    if bindir is None:
        raise SystemExit("no PostgreSQL binaries found (initdb, pg_ctl)")
    servers: list[LiveServer] = []
    with ThrowawayPostgres(bindir) as pg:
        url = new_postgres_database(pg.url, "stations")
        if args.lock_s > 0:
            lock_ab(url, key, args.lock_writers, args.lock_s)
        if args.lock_only:
            return 0
        try:
            t0 = time.monotonic()
            for i in range(args.stations):
                servers.append(
                    LiveServer(
                        work / f"station{i}",
                        station=f"station-{i + 1:02d}",
                        database_url=url,
                        secret_key=key,
                        controller=i < args.controllers,
                    )
                )
            failed: list[str] = []

            def up(s: LiveServer) -> None:
                try:
                    s.start(timeout_s=args.start_timeout_s)
                    print(f"started {s.station} ({time.monotonic() - t0:.0f} s)", file=sys.stderr)
                except Exception as exc:  # reported below
                    failed.append(f"{s.station}: {exc}")

            starting = [threading.Thread(target=up, args=(s,)) for s in servers]
            for t in starting:  # at once: on a shared machine one at a time takes minutes each
                t.start()
            for t in starting:
                t.join()
            if failed:
                raise SystemExit("servers did not start: " + "; ".join(failed))
            # warm-up, not measured: one preparation on every station (a server's first
            # requests import and compile what the later ones reuse)
            warm = [
                threading.Thread(target=s.ready_session, args=(f"W-{s.station[-6:]}",))
                for s in servers
            ]
            for t in warm:
                t.start()
            for t in warm:
                t.join()
            recordings = []
            for s in servers[: args.controllers]:
                try:
                    recordings.append((s, _prepare_recording(s, args.duration_s)))
                except Exception as exc:  # reported, the write load runs all the same
                    print(f"  {s.station}: no recording ({exc})")
            phases: list[tuple[float, float, list[tuple[LiveServer, tuple[str, str]]]]] = [
                (args.duration_s, args.pace_s, recordings)
            ]
            if args.flat_out_s > 0:
                phases.append((args.flat_out_s, 0.0, []))
            for seconds, pace_s, recording in phases:
                samples, errors, notes = _phase(servers, seconds, pace_s, recording)
                _report(servers, samples, errors, notes, seconds, pace_s, args.controllers)
            db = Database.open(url, read_cache_rows=0)
            try:
                t1 = time.perf_counter()
                with db.reader() as session:
                    report = verify(session=session, key=audit_key(key))
                took = time.perf_counter() - t1
            finally:
                db.close()
            print(
                f"chain: {report.rows} rows, verify ok={report.ok} in {took:.2f} s"
                + "".join(f"\n  {p.message}" for p in report.problems[:5])
            )
        finally:
            for s in reversed(servers):
                with contextlib.suppress(Exception):
                    s.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
