"""Faults during trials on a real ``limpact serve``: does the program stop, and how soon?

Each case runs N trials (``--trials``, default 20) on one real server (tests/server/live.py,
its simulated controller, real-time as in production) and injects its fault into each trial
while the program plays. Per trial it measures, against the issue's target ("the program
stops within 100 ms of the fault being detectable, the outcome is recorded, nothing stored
before the fault is lost, and the server answers the next request"):

* **stop**: from the moment the fault is detectable (the case says when: for a full disk, the
  moment the disk is full to the byte, which is before or at the recorder's ENOSPC or the
  failed commit) to the controller's first sample no longer RUNNING, both wall times, the
  latter from the controller's own telemetry ring (``utc_s``); negative when the server
  stopped the program before the disk was completely full (its low-water watch);
* **outcome recorded**: the trial's stored status left ``running`` within 15 s;
* **intact**: every trial stored before the fault is unchanged (status, reason, sample counts,
  checksum), its recording's SHA-256 still the stored one, and this trial's recording readable
  without a gap (what reached the disk before it filled; the samples still waiting for their
  batch, less than 0.5 s, cannot be written); at the end of the case the audit chain verifies
  (``limpact audit verify``);
* **answered**: the request right after the fault (``GET /status``) answered 200 within 2 s,
  and a write (``POST /patients``) answered with a status that is not 5xx-but-503/500 (507
  naming the full disk counts as answered).

A case registered with ``expects_stop=False`` (``hostile-body``: a 10 MB body sent during the
trial) is not a fault that should stop the program: there "stops within 100 ms" does not apply
and no stop time is measured; its target is the program **unaffected** instead: the trial
completes (``completed``, every sample played, no fault such as ``HEARTBEAT_LOST``), and the
outcome recorded, intact and answered hold as above. Its own checks and figures (the 413, the
heartbeat's age) are ``Bench.checks`` and ``Bench.figures``.

Cases are functions registered with :func:`case`; adding one is one function::

    @case("estop-during-stall", prepare=None)
    def estop_during_stall(bench: Bench) -> Fault:
        ...  # make the fault happen now; return when it is detectable and how to undo it

Run (root: the disk cases mount tmpfs)::

    .venv/bin/python benchmarks/bench_faults.py [--trials 20] [--case recording-disk-full] [--json]

Exit 0 when every case met its target (a stop within 100 ms, or the program unaffected) in
every trial.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.rt.link import LinkClient  # noqa: E402
from server.trials.recording import read_recording, sha256_file  # noqa: E402
from tests.server.faults import fill, stopped_after, tmpfs  # noqa: E402
from tests.server.hostile import AgeSampler, controller_cpu, raw_request  # noqa: E402
from tests.server.live import PATIENT, LiveServer, prbs_protocol, wait_for  # noqa: E402

__all__ = ["CASES", "Bench", "Case", "CaseReport", "Fault", "case", "main", "run_case"]

#: The issue's target for the stop, s.
STOP_TARGET_S = 0.100


@dataclass
class Fault:
    """What a case's injection returns: from when the fault is detectable, how to undo it."""

    at: float  # wall time (time.time())
    undo: Callable[[], None] = lambda: None


@dataclass
class Bench:
    """What a case's injection gets: the running server and the trial under way."""

    server: LiveServer
    session_id: str
    trial_id: str
    #: Yes/no checks a case makes of its own fault (each must hold for the target).
    checks: dict[str, bool] = field(default_factory=dict)
    #: Figures a case measures of its own fault (reported per case: median and max of trials).
    figures: dict[str, float] = field(default_factory=dict)


Prepare = Callable[[Path], contextlib.AbstractContextManager[Any]]


@dataclass
class Case:
    """A fault: ``inject`` makes it happen during a playing trial; ``prepare`` (a context
    manager on the work directory) sets up what the server must start on (a mount).
    ``expects_stop``: the fault must stop the program within the target; False for one that
    must leave it unaffected (the trial completes untripped; no stop time is measured)."""

    name: str
    inject: Callable[[Bench], Fault]
    prepare: Prepare | None = None
    trial_seconds: float = 4.0
    expects_stop: bool = True


CASES: dict[str, Case] = {}


def case(
    name: str,
    *,
    prepare: Prepare | None = None,
    trial_seconds: float = 4.0,
    expects_stop: bool = True,
) -> Callable[[Callable[[Bench], Fault]], Callable[[Bench], Fault]]:
    """Register ``inject`` as the case ``name`` (a decorator)."""

    def register(inject: Callable[[Bench], Fault]) -> Callable[[Bench], Fault]:
        CASES[name] = Case(name, inject, prepare, trial_seconds, expects_stop)
        return inject

    return register


# ---------------------------------------------------------------------- the cases
def _mounted(rel: str, size: str) -> Prepare:
    """A tmpfs of ``size`` at ``<work>/<rel>`` for the case's server."""

    def prepare(work: Path) -> contextlib.AbstractContextManager[Any]:
        return tmpfs(work / rel, size)

    return prepare


def _fill_disk(directory: Path) -> Fault:
    filler, at = fill(directory, name=f"filler-{time.monotonic_ns()}")
    return Fault(at, lambda: filler.unlink(missing_ok=True))


@case("recording-disk-full", prepare=_mounted("data/recordings", "16m"))
def recording_disk_full(bench: Bench) -> Fault:
    """The recordings directory is a disk of its own (16 MB tmpfs); it is filled to the byte."""
    return _fill_disk(bench.server.data / "recordings")


@case("data-disk-full", prepare=_mounted("data", "32m"))
def data_disk_full(bench: Bench) -> Fault:
    """The data directory (SQLite file, recordings, reserve) is a 32 MB tmpfs, filled."""
    return _fill_disk(bench.server.data)


#: The controller's stall of the e-stop case, s (uniform; the issue's 0.3-1.5 s).
STALL_S = (0.3, 1.5)


def _estop_rows(srv: LiveServer) -> int:
    """``controller.estop`` rows in the server's audit trail (its SQLite file)."""
    with contextlib.closing(sqlite3.connect(srv.data / "limpact.db")) as db:
        return int(
            db.execute(
                "SELECT count(*) FROM audit_log WHERE action = 'controller.estop'"
            ).fetchone()[0]
        )


def _reset_after_estop(srv: LiveServer) -> None:
    """The operator's reset after the e-stop: it releases the server's latch and the
    controller's; if the shoulder sank out of range while unpowered, the return to range."""
    r = srv.api().post("/status/reset-fault", json={"reason": "benchmark: patient checked"})
    if r.status_code == 409 and "return_to_range" in r.text:
        srv.return_to_range()
    wait_for(lambda: srv.status()["safety_state"] in ("IDLE", "OFF"), 10.0, "the reset")


@case("estop-during-stall")
def estop_during_stall(bench: Bench) -> Fault:
    """The controller process is stopped (SIGSTOP) for 0.3-1.5 s, and the e-stop is pressed
    during the stall. The fault is detectable when the controller runs again (SIGCONT): from
    then its program must stop within the target. The press must say it wrote ESTOP and
    withholds the heartbeat, and be in the audit trail."""
    srv = bench.server
    rng = random.Random(bench.trial_id)
    stall_s = rng.uniform(*STALL_S)
    press_s = rng.uniform(0.05, 0.6 * stall_s)
    pid = srv.status()["pid"]
    rows = _estop_rows(srv)
    answer: dict[str, Any] = {}

    def press() -> None:
        with contextlib.suppress(Exception):
            r = srv.api().post("/status/estop", timeout=10.0)
            answer.update(r.json(), status=r.status_code)

    presser = threading.Thread(target=press, daemon=True)
    os.kill(pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    try:
        time.sleep(press_s)
        presser.start()
        time.sleep(max(0.0, t_stop + stall_s - time.monotonic()))
    finally:
        at = time.time()
        os.kill(pid, signal.SIGCONT)
    presser.join(timeout=10.0)
    bench.checks["press answered"] = answer.get("status") in (200, 202)
    bench.checks["ESTOP written"] = bool(answer.get("estop_written"))
    bench.checks["heartbeat withheld"] = bool(answer.get("heartbeat_withheld"))
    bench.checks["press recorded"] = bool(answer.get("press_recorded")) and (
        _estop_rows(srv) == rows + 1
    )
    return Fault(at, lambda: _reset_after_estop(srv))


#: What the hostile body may do to the server's heartbeat age, s (issue 13: under 50 ms; the
#: controller's watchdog trips at 100 ms).
HOSTILE_AGE_LIMIT_S = 0.050


def _token(srv: LiveServer) -> str:
    return str(srv.api().headers["Authorization"]).split(" ", 1)[1]


@case("hostile-body", trial_seconds=3.0, expects_stop=False)
def hostile_body(bench: Bench) -> Fault:
    """A hostile 10 MB JSON body (5 million numbers) POSTed to ``/patients`` during the trial,
    over real sockets (tests/server/hostile.py's ``raw_request``), anonymous and logged in,
    each twice: by its headers alone (the answer must come before the body is sent: unread,
    unparsed) and sent whole. Each must be a 413; the heartbeat's age, sampled every 2 ms from
    the shared memory during the sends (and 0.25 s after), must stay under 50 ms. Nothing
    should stop: the trial must complete untripped (the framework checks it). The senders run
    on the controller's CPU, as the hostile clients in the tests do (a remote client takes no
    CPU from the server; the controller's SCHED_FIFO thread pre-empts them)."""
    srv = bench.server
    body = b"[" + b"0," * 5_000_000 + b"0]"  # 10 000 001 bytes
    who = {"anonymous": None, "logged in": _token(srv)}
    hows = {"unread": 0.3, "sent whole": 0.0}  # raw_request's early_s: 0 sends it at once
    # (status, seconds to the answer, answered before the body was sent); 0: no answer
    answers = {f"{n} {h}": (0, float("nan"), False) for n in who for h in hows}

    def send() -> None:
        os.sched_setaffinity(0, controller_cpu())  # this thread only (Linux)
        for name, token in who.items():
            for how, early_s in hows.items():
                with contextlib.suppress(OSError):
                    answers[f"{name} {how}"] = raw_request(
                        srv.port, "/api/v1/patients", body, token=token, early_s=early_s,
                        timeout_s=10.0,
                    )  # fmt: skip

    link = LinkClient.attach(srv.station)
    ages = AgeSampler(link)
    ages.start()
    try:
        time.sleep(0.05)
        at = time.time()
        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        sender.join(60.0)
        time.sleep(0.25)  # whatever the sends leave the server to do
    finally:
        ages.stop()
        link.detach()
    for name in who:
        status, _, early = answers[f"{name} unread"]
        bench.checks[f"413 {name}, unread"] = status == 413 and early
        status, _, early = answers[f"{name} sent whole"]
        bench.checks[f"413 {name}, sent whole"] = status == 413 and not early
    median_ms, p99_ms, max_ms = ages.summary_ms()
    bench.checks["heartbeat age < 50 ms"] = max_ms < 1e3 * HOSTILE_AGE_LIMIT_S  # nan: False
    bench.figures.update(
        answer_unread_ms=1e3 * max(answers[f"{n} unread"][1] for n in who),
        answer_sent_whole_ms=1e3 * max(answers[f"{n} sent whole"][1] for n in who),
        heartbeat_age_median_ms=median_ms,
        heartbeat_age_p99_ms=p99_ms,
        heartbeat_age_max_ms=max_ms,
    )
    return Fault(at)


# ---------------------------------------------------------------------- running a case
@dataclass
class TrialFigures:
    """One trial of a case."""

    stop_s: float | None = None  # None: still playing 3 s after the fault
    outcome: str | None = None  # the stored status (None: still running after 15 s)
    reason: str = ""
    intact: bool = False
    answered: bool = False
    write_status: int | None = None
    samples_recorded: int | None = None  # in this trial's recording
    note: str = ""
    checks: dict[str, bool] = field(default_factory=dict)  # the case's own (Bench.checks)
    figures: dict[str, float] = field(default_factory=dict)  # the case's own (Bench.figures)
    #: completed, every sample played, no fault (what a case that expects no stop needs)
    untripped: bool = False


@dataclass
class CaseReport:
    """A case's figures (``trials`` holds each trial's)."""

    name: str
    trials: list[TrialFigures] = field(default_factory=list)
    audit_ok: bool | None = None
    ended_early: list[str] = field(default_factory=list)  # trials run again, and why
    #: the case's target: a stop within STOP_TARGET_S (True), or the program unaffected
    expects_stop: bool = True

    @property
    def stops(self) -> list[float]:
        return [t.stop_s for t in self.trials if t.stop_s is not None]

    def figures(self) -> dict[str, dict[str, float]]:
        """Each of the case's own figures over the trials: median and max."""
        keys = sorted({k for t in self.trials for k in t.figures})
        out = {}
        for k in keys:
            vals = [t.figures[k] for t in self.trials if k in t.figures]
            out[k] = {"median": round(statistics.median(vals), 1), "max": round(max(vals), 1)}
        return out

    def summary(self) -> dict[str, Any]:
        stops_ms = [1e3 * s for s in self.stops]
        return {
            "case": self.name,
            "target": (
                f"stop within {STOP_TARGET_S * 1e3:.0f} ms"
                if self.expects_stop
                else "unaffected (no stop expected: the trial completes untripped)"
            ),
            "trials": len(self.trials),
            "stopped": len(stops_ms),
            "stop_median_ms": round(statistics.median(stops_ms), 1) if stops_ms else None,
            "stop_max_ms": round(max(stops_ms), 1) if stops_ms else None,
            "completed_untripped": sum(t.untripped for t in self.trials),
            "outcome_recorded": sum(t.outcome is not None for t in self.trials),
            "intact": sum(t.intact for t in self.trials),
            "answered": sum(t.answered for t in self.trials),
            "checks_held": sum(all(t.checks.values()) for t in self.trials),
            "audit_ok": self.audit_ok,
            "ended_before_the_fault": len(self.ended_early),
            "figures": self.figures(),
        }

    @property
    def met(self) -> bool:
        """Every trial met the case's target: for a fault that must stop the program, a stop
        within STOP_TARGET_S; for one that must not (``expects_stop`` False), the trial
        completed untripped and no stop at all (the 100 ms does not apply, no stop time is
        made up); and in both, the outcome recorded, what was stored intact, the next request
        answered, the case's own checks held and the audit chain verified."""
        n = len(self.trials)
        s = self.summary()
        if self.expects_stop:
            target = (
                s["stopped"] == n
                and s["stop_max_ms"] is not None
                and s["stop_max_ms"] <= 1e3 * STOP_TARGET_S
            )
        else:
            target = s["completed_untripped"] == n and s["stopped"] == 0
        return bool(
            n
            and target
            and s["outcome_recorded"] == n
            and s["intact"] == n
            and s["answered"] == n
            and s["checks_held"] == n
            and self.audit_ok
        )


def _rows(srv: LiveServer, sid: str) -> dict[str, tuple[Any, ...]]:
    got = srv.api().get(f"/sessions/{sid}/trials", params={"limit": 200}).json()["data"]
    keys = ("status", "reason", "samples_played", "samples_recorded", "recording_sha256")
    return {t["id"]: tuple(t[k] for k in keys) for t in got}


def _trial(srv: LiveServer, tid: str) -> dict[str, Any]:
    return dict(srv.api().get(f"/trials/{tid}").json())


def _recording(srv: LiveServer, sid: str, tid: str) -> Path:
    return srv.data / "recordings" / sid / f"{tid}.arrows"


class _EndedEarlyError(Exception):
    """The trial ended before its fault was injected (a trip of the loaded VM, say)."""


def _playing(srv: LiveServer, tid: str) -> bool:
    p = srv.api().get(f"/trials/{tid}/progress").json()
    if p["status"] != "running":
        raise _EndedEarlyError(f"{p['status']}: {p['reason']}")
    return bool(p["percent"] > 10.0)


def _one_trial(srv: LiveServer, c: Case, sid: str, pid: str, n: int) -> TrialFigures:
    fig = TrialFigures()
    before = _rows(srv, sid)
    r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": pid})
    if r.status_code == 409 and "return_to_range" in r.text:
        # the shoulder sank out of the patient's range while the power was off (start-up, an
        # e-stop): an operator brings it back before the trial (docs/safety.md)
        srv.return_to_range()
        r = srv.api().post(f"/sessions/{sid}/trials", json={"protocol_id": pid})
    if r.status_code != 201:
        fig.note = f"start refused: {r.status_code} {r.text[:200]}"
        return fig
    tid = r.json()["id"]
    wait_for(lambda: _playing(srv, tid), 15.0, "10 % of the trial")
    playing = time.time()
    bench = Bench(srv, sid, tid)
    fault = c.inject(bench)
    try:
        if c.expects_stop:
            try:
                fig.stop_s = stopped_after(srv.station, fault.at, playing_at=playing)
            except AssertionError as exc:
                fig.note = str(exc)
        try:
            fig.answered = srv.api().get("/status", timeout=2.0).status_code == 200
            w = srv.api().post("/patients", json={**PATIENT, "code": f"F-{n}"}, timeout=2.0)
            fig.write_status = w.status_code
            fig.answered &= w.status_code not in (500, 503)
        except Exception as exc:  # a timeout or a dropped connection: not answered
            fig.note += f" next request: {type(exc).__name__}"
        end = time.monotonic() + 15.0 + (0.0 if c.expects_stop else c.trial_seconds)
        t = _trial(srv, tid)
        while t["status"] in ("starting", "running") and time.monotonic() < end:
            time.sleep(0.1)
            t = _trial(srv, tid)
        if t["status"] not in ("starting", "running"):
            fig.outcome, fig.reason = t["status"], t["reason"]
        fig.untripped = bool(
            t["status"] == "completed" and not t["faults"] and t["samples_played"] == t["n_samples"]
        )
        if not c.expects_stop and not fig.untripped:
            fig.note += (
                f" disturbed: {t['status']} ({t['reason']}; faults {t['faults']}; played "
                f"{t['samples_played']} of {t['n_samples']})"
            )
        playing_on = fig.stop_s is None if c.expects_stop else fig.outcome is None
        if playing_on:  # the program plays on: stop it as an operator would
            with contextlib.suppress(Exception):
                srv.api().post(f"/trials/{tid}/abort", json={"reason": "benchmark"})
            with contextlib.suppress(Exception):
                srv.api().post("/status/estop")
    finally:
        fault.undo()
        fig.checks = dict(bench.checks)
        fig.figures = dict(bench.figures)
    after = _rows(srv, sid)
    changed = [k for k, v in before.items() if after.get(k) != v]
    for k, v in before.items():
        f = _recording(srv, sid, k)
        if not (f.exists() and v[4] is not None and sha256_file(f) == v[4]):
            changed.append(f"{k} (its recording)")
    try:  # this trial's recording: what reached the disk before the fault, readable, no gap
        rec = read_recording(_recording(srv, sid, tid))
        fig.samples_recorded = rec.n_samples
        if rec.gaps():
            changed.append(f"{tid} (a gap of {rec.gaps()} samples)")
    except Exception as exc:
        changed.append(f"{tid} (unreadable: {exc})")
    fig.intact = not changed
    if changed:
        fig.note += f" not intact: {', '.join(changed)}"
    srv.reset_fault_if_latched()
    wait_for(lambda: srv.status()["safety_state"] in ("IDLE", "OFF"), 10.0, "the station idle")
    return fig


def _audit_ok(srv: LiveServer) -> bool:
    done = subprocess.run(
        [sys.executable, "-m", "server", "audit", "verify", "--data-dir", str(srv.data)],
        cwd=ROOT,
        env=srv.env,
        capture_output=True,
        timeout=120,
    )
    return done.returncode == 0


def run_case(name: str, *, trials: int = 20, work: Path | None = None) -> CaseReport:
    """Run case ``name`` for ``trials`` trials on a real server in ``work`` (a temporary
    directory by default); return its figures."""
    c = CASES[name]
    report = CaseReport(name, expects_stop=c.expects_stop)
    with contextlib.ExitStack() as stack:
        if work is None:
            work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-faults-")))
        if c.prepare is not None:
            stack.enter_context(c.prepare(work))
        srv = LiveServer(work)
        srv.start()
        stack.callback(srv.stop)
        sid = srv.ready_session(f"FAULT-{name}"[:30])
        pid = srv.post("/protocols", json=prbs_protocol(f"{name} prbs", c.trial_seconds))["id"]
        for n in range(trials):
            for _ in range(3):  # a trial that ends before its fault is run again
                try:
                    report.trials.append(_one_trial(srv, c, sid, pid, n))
                    break
                except _EndedEarlyError as exc:
                    report.ended_early.append(str(exc))
                    print(f"  {name} {n + 1}: ended before the fault: {exc}", file=sys.stderr)
                    srv.reset_fault_if_latched()
            else:
                report.trials.append(TrialFigures(note="ended before the fault 3 times"))
            print(f"  {name} {n + 1}/{trials}: {asdict(report.trials[-1])}", file=sys.stderr)
        srv.stop()
        report.audit_ok = _audit_ok(srv)
    return report


def main(argv: list[str] | None = None) -> int:
    """Run the cases; print one summary line per case (or JSON); exit 0 if all met."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=20, help="trials per case (default 20)")
    p.add_argument("--case", action="append", choices=sorted(CASES), help="(default: all)")
    p.add_argument("--json", action="store_true", help="the figures as JSON")
    args = p.parse_args(argv)
    reports = [run_case(name, trials=args.trials) for name in (args.case or list(CASES))]
    if args.json:
        print(json.dumps([r.summary() | {"met": r.met} for r in reports], indent=2))
    else:
        for r in reports:
            s = r.summary()
            if not r.expects_stop:
                print(_unaffected_line(r))
                continue
            print(
                f"{s['case']}: {s['stopped']}/{s['trials']} stopped, stop median "
                f"{s['stop_median_ms']} ms, max {s['stop_max_ms']} ms (target "
                f"{STOP_TARGET_S * 1e3:.0f} ms); outcome recorded {s['outcome_recorded']}; "
                f"stored before intact {s['intact']}; next request answered {s['answered']}; "
                f"audit chain {'verifies' if s['audit_ok'] else 'BROKEN'}; "
                f"{s['ended_before_the_fault']} trial(s) ended before the fault, run again; "
                f"{'met' if r.met else 'NOT met'}"
            )
    return 0 if all(r.met for r in reports) else 1


def _unaffected_line(r: CaseReport) -> str:
    """The summary line of a case that must leave the program unaffected."""
    s = r.summary()
    figs = "; ".join(f"{k} median {v['median']} max {v['max']}" for k, v in s["figures"].items())
    failed = sorted({k for t in r.trials for k, ok in t.checks.items() if not ok})
    return (
        f"{s['case']}: no stop expected (target: the program unaffected, the 100 ms stop "
        f"does not apply): {s['completed_untripped']}/{s['trials']} trials completed "
        f"untripped, {s['stopped']} stopped; case checks held {s['checks_held']}/{s['trials']}"
        f"{' (failed: ' + ', '.join(failed) + ')' if failed else ''}; {figs}; outcome recorded "
        f"{s['outcome_recorded']}; stored before intact {s['intact']}; next request answered "
        f"{s['answered']}; audit chain {'verifies' if s['audit_ok'] else 'BROKEN'}; "
        f"{s['ended_before_the_fault']} trial(s) ended before the fault, run again; "
        f"{'met' if r.met else 'NOT met'}"
    )


if __name__ == "__main__":
    sys.exit(main())
