"""Trials over the API on a real controller process (the app's supervised child): interlocks,
a full trial recorded and checksummed, abort, a safety trip, export, and crash recovery."""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import os
import signal
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from controller.rt.link import LinkClient
from server.app import create_app
from server.core.config import Settings
from server.db.models import Trial
from server.domain.checklists import DON_TEMPLATE
from server.services import default_controller_command
from server.trials.recording import TrialRecorder, read_recording, sha256_file
from server.trials.recovery import recover
from server.trials.runner import FOLLOW_GRACE_S
from tests.server.conftest import FIT, Api
from tests.server.test_protocols_api import PRBS


def _wait(cond: Any, timeout_s: float = 30.0, what: str = "condition") -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _wait_past(live: Api, tid: str, percent: float) -> None:
    """Wait until trial ``tid`` has played more than ``percent`` %; if it ends before that,
    fail at once with the trial (its status, reason and trip say why)."""
    v = live.as_role("viewer")

    def past() -> bool:
        if live.client.get(f"/api/v1/trials/{tid}/progress", headers=v).json()["percent"] > percent:
            return True
        t = live.client.get(f"/api/v1/trials/{tid}", headers=v).json()
        assert t["status"] in ("starting", "running"), t
        return False

    _wait(past, what=f"{percent:g} % of the trial")


@contextlib.contextmanager
def live_stack(settings: Settings) -> Iterator[Api]:
    """The app with its supervised controller child, the controller alive, the dry-run worker
    warm (the ``live`` fixture; other modules' own settings)."""
    # real-time as `limpact serve` runs it; the VM steals ~20 ms from a core now and then, and
    # these tests are about the trial flow, not the loop's timing (the sim waits for a stall)
    # (and the server's heartbeat comes from a thread of this pytest process)
    cmd = [
        *default_controller_command(settings),
        "--sim-overrun-streak",
        "1000",
        "--sim-heartbeat-timeout",
        "1.0",
    ]
    app = create_app(settings, migrate=False, controller_command=cmd)
    with TestClient(app) as client:
        api = Api(client=client, services=app.state.services)
        v = api.as_role("viewer")
        _wait(
            lambda: client.get("/api/v1/status", headers=v).json()["controller"]["alive"],
            what="the controller",
        )
        # the dry-run worker's start-up saturates a core for a second or two; let it finish
        # before the first trial (on a VM a busy core also slows the controller's)
        assert api.services.dry_runner.warm().result(timeout=60)
        yield api
    app.state.services.db.close()


@pytest.fixture
def live(settings: Settings) -> Iterator[Api]:
    with live_stack(settings) as api:
        yield api


def _ready_session(api: Api) -> dict[str, Any]:
    h = api.as_role("operator")
    s = api.session(api.patient(passive_rom_deg=None)["id"])
    assert (
        api.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=h).status_code == 201
    )
    cl = api.client.post(
        f"/api/v1/sessions/{s['id']}/checklists", json={"kind": "don"}, headers=h
    ).json()
    for step in DON_TEMPLATE.steps:
        r = api.client.post(
            f"/api/v1/sessions/{s['id']}/checklists/{cl['id']}/steps/{step.key}/confirm",
            json={},
            headers=h,
        )
        assert r.status_code == 200, r.text
    return s


def _protocol(api: Api, body: dict[str, Any]) -> dict[str, Any]:
    r = api.client.post("/api/v1/protocols", json=body, headers=api.as_role("operator"))
    assert r.status_code == 201, r.text
    return dict(r.json())


def _start(api: Api, session_id: str, protocol_id: str) -> Any:
    return api.client.post(
        f"/api/v1/sessions/{session_id}/trials",
        json={"protocol_id": protocol_id},
        headers=api.as_role("operator"),
    )


def _finish(api: Api, trial_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    h = api.as_role("viewer")
    seen: list[float] = []

    answers: list[dict[str, Any]] = []

    def done() -> dict[str, Any] | None:
        p = api.client.get(f"/api/v1/trials/{trial_id}/progress", headers=h).json()
        seen.append(p["percent"])
        answers.append(p)
        return p if p["status"] != "running" else None

    _wait(done, timeout_s, "the end of the trial")
    if seen != sorted(seen):
        i = next(k for k in range(1, len(seen)) if seen[k] < seen[k - 1])
        trial = api.client.get(f"/api/v1/trials/{trial_id}", headers=h).json()
        raise AssertionError(
            f"progress went backwards: {answers[i - 1]} then {answers[i]} "
            f"(answer {i + 1} of {len(seen)}); the trial: {trial}"
        )
    return dict(api.client.get(f"/api/v1/trials/{trial_id}", headers=h).json())


def _trial_count(api: Api) -> int:
    with api.services.db.reader() as s:
        return int(s.execute(select(func.count()).select_from(Trial)).scalar_one())


def _reset(api: Api) -> None:
    r = api.client.post(
        "/api/v1/status/reset-fault",
        json={"reason": "checked the arm"},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 200, r.text


def test_a_trial_before_the_fit_and_checklist_is_refused_and_nothing_is_stored(live: Api) -> None:
    s = live.session()
    p = _protocol(live, PRBS)
    r = _start(live, s["id"], p["id"])
    assert r.status_code == 409
    assert "no fit recorded" in r.json()["detail"]
    assert "don checklist not complete" in r.json()["detail"]
    assert _trial_count(live) == 0
    assert "trial.refused" in live.audit_actions()
    got = live.client.get(f"/api/v1/protocols/{p['id']}", headers=live.as_role("viewer")).json()
    assert not got["locked"]


def test_a_protocol_beyond_the_patients_limits_is_refused_with_every_problem(live: Api) -> None:
    h = live.as_role("operator")
    s = live.session()
    rom = [
        {"min_deg": -5, "max_deg": 100},
        {"min_deg": -25, "max_deg": 85},
        {"min_deg": -50, "max_deg": 55},
        {"min_deg": 2, "max_deg": 95},
    ]
    s = live.session(live.patient(passive_rom_deg=rom)["id"])
    live.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=h)
    stretch = {
        "name": "big stretch",
        "blocks": [
            {
                "kind": "ramp_and_hold",
                "joints": ["q4"],
                "amplitude_deg": 20.0,
                "velocity_deg_s": 100.0,
                "hold_s": 0.2,
            }
        ],
    }
    p = _protocol(live, stretch)
    cl = live.client.post(
        f"/api/v1/sessions/{s['id']}/checklists", json={"kind": "don"}, headers=h
    ).json()
    for step in DON_TEMPLATE.steps:
        live.client.post(
            f"/api/v1/sessions/{s['id']}/checklists/{cl['id']}/steps/{step.key}/confirm",
            json={},
            headers=h,
        )
    r = _start(live, s["id"], p["id"])
    assert r.status_code == 422, r.text
    fields = [d["field"] for d in r.json()["detail"]]
    assert "protocol.body.blocks.0.amplitude_deg" in fields
    assert _trial_count(live) == 0


def test_a_trial_plays_is_recorded_completely_and_locks_its_protocol(live: Api) -> None:
    s = _ready_session(live)
    p = _protocol(live, PRBS)
    r = _start(live, s["id"], p["id"])
    assert r.status_code == 201, r.text
    t = _finish(live, r.json()["id"])
    assert t["status"] == "completed", (t["status"], t["reason"], t["trip"])
    assert t["samples_played"] == t["n_samples"]
    assert t["lost_samples"] == 0 and t["recording_complete"]
    with live.services.db.reader() as db:
        row = db.get(Trial, t["id"])
        assert row is not None
        path = Path(live.services.settings.data_dir) / row.recording_path
    assert sha256_file(path) == t["recording_sha256"]
    rec = read_recording(path)
    assert rec.n_samples == t["samples_recorded"] and rec.gaps() == 0 and not rec.truncated
    played = rec.channels["program_index"][rec.channels["safety_state"] == 3]  # RUNNING
    assert played.size >= t["n_samples"] - 1
    got = live.client.get(f"/api/v1/protocols/{p['id']}", headers=live.as_role("viewer")).json()
    assert got["locked"]
    actions = live.audit_actions()
    assert "trial.start" in actions and "trial.completed" in actions
    events = live.client.get(
        f"/api/v1/sessions/{s['id']}/events", headers=live.as_role("viewer")
    ).json()["data"]
    kinds = [e["kind"] for e in events]
    assert "trial_started" in kinds and "trial_completed" in kinds


def test_a_session_cannot_be_closed_during_a_trial_nor_deleted_with_trials(live: Api) -> None:
    s = _ready_session(live)
    long = copy.deepcopy(PRBS)
    long["name"] = "long prbs"
    long["blocks"][0] |= {"periods": 10}
    tid = _start(live, s["id"], _protocol(live, long)["id"]).json()["id"]
    r = live.client.post(
        f"/api/v1/sessions/{s['id']}/close",
        json={"reason": "end of the day"},
        headers=live.as_role("operator"),
    )
    assert r.status_code == 409 and "a trial is running" in r.json()["detail"]
    live.client.post(
        f"/api/v1/trials/{tid}/abort", json={"reason": "stop"}, headers=live.as_role("operator")
    )
    _finish(live, tid)
    r = live.client.delete(
        f"/api/v1/sessions/{s['id']}?reason=mistake", headers=live.as_role("clinician")
    )
    assert r.status_code == 409 and "trial(s) with recordings" in r.json()["detail"]
    got = live.client.get(f"/api/v1/sessions/{s['id']}", headers=live.as_role("viewer"))
    assert got.status_code == 200 and got.json()["status"] == "open"


def test_abort_stops_the_trial_and_keeps_its_reason(live: Api) -> None:
    s = _ready_session(live)
    long = copy.deepcopy(PRBS)
    long["name"] = "long prbs"
    long["blocks"][0] |= {"periods": 20}
    p = _protocol(live, long)
    tid = _start(live, s["id"], p["id"]).json()["id"]
    _wait_past(live, tid, 5.0)
    r = live.client.post(
        f"/api/v1/trials/{tid}/abort",
        json={"reason": "patient asked to stop"},
        headers=live.as_role("operator"),
    )
    assert r.status_code == 200, r.text
    t = _finish(live, tid)
    assert t["status"] == "aborted" and "patient asked to stop" in t["reason"]
    assert 0 < t["samples_played"] < t["n_samples"]
    assert t["lost_samples"] == 0
    # a finished trial cannot be aborted again (right after its end: the answer must not come
    # from a view of the station older than the end)
    r = live.client.post(
        f"/api/v1/trials/{tid}/abort", json={"reason": "again"}, headers=live.as_role("operator")
    )
    assert r.status_code == 409, r.text
    # nor can its abort stop the next trial the station plays
    nxt = _start(live, s["id"], p["id"])
    assert nxt.status_code == 201, nxt.text
    nid = nxt.json()["id"]
    _wait_past(live, nid, 1.0)
    r = live.client.post(
        f"/api/v1/trials/{tid}/abort", json={"reason": "old"}, headers=live.as_role("operator")
    )
    assert r.status_code == 409 and nid in r.json()["detail"], r.text
    assert (
        live.client.get(f"/api/v1/trials/{nid}/progress", headers=live.as_role("viewer")).json()[
            "status"
        ]
        == "running"
    )
    r = live.client.post(
        f"/api/v1/trials/{nid}/abort", json={"reason": "done"}, headers=live.as_role("operator")
    )
    assert r.status_code == 200, r.text
    assert _finish(live, nid)["status"] == "aborted"


def test_a_protocol_the_dry_run_says_would_trip_is_refused_before_anything_moves(
    live: Api,
) -> None:
    s = _ready_session(live)
    heavy = copy.deepcopy(PRBS)
    heavy["name"] = "shoulder prbs"
    heavy["blocks"][0] |= {"joints": ["q2"], "amplitude_nm": 15.0}
    p = _protocol(live, heavy)
    r = _start(live, s["id"], p["id"])
    assert r.status_code == 409, r.text
    assert "predicts a safety trip: TORQUE_LIMIT" in r.json()["detail"]
    assert _trial_count(live) == 0
    status = live.client.get("/api/v1/status", headers=live.as_role("viewer")).json()
    assert status["controller"]["safety_state"] in ("OFF", "IDLE")  # nothing was armed
    got = live.client.get(f"/api/v1/protocols/{p['id']}", headers=live.as_role("viewer")).json()
    assert not got["locked"]


def test_a_safety_trip_ends_the_trial_is_stored_and_blocks_the_next(live: Api) -> None:
    s = _ready_session(live)
    long = copy.deepcopy(PRBS)
    long["name"] = "long prbs"
    long["blocks"][0] |= {"periods": 20}
    p = _protocol(live, long)
    tid = _start(live, s["id"], p["id"]).json()["id"]
    _wait_past(live, tid, 5.0)
    r = live.client.post("/api/v1/status/estop", headers=live.as_role("viewer"))
    assert r.status_code == 200, r.text
    t = _finish(live, tid)
    assert t["status"] == "tripped", t
    assert "ESTOP" in t["faults"] and t["trip"]["faults"] == t["faults"]
    assert t["trip"]["block"] is not None and 0 < t["trip"]["time_s"] < t["duration_s"]
    assert 0 < t["samples_played"] < t["n_samples"] and t["lost_samples"] == 0
    assert "trial.tripped" in live.audit_actions()
    again = _start(live, s["id"], _protocol(live, PRBS | {"name": "after trip"})["id"])
    # the readiness check or the runner's own (whichever sees the latched state first)
    assert again.status_code == 409
    assert any(k in again.json()["detail"] for k in ("fault latched", "ESTOP (ESTOP)"))
    _reset(live)


def test_a_controller_stalled_shorter_than_the_grace_does_not_end_the_trial(live: Api) -> None:
    # The controller's process is stopped for real (SIGSTOP) for longer than its beat may be
    # stale (0.5 s; the follower looks every 50 ms) but within the follower's grace: the trial
    # must play on and complete, not be recorded as aborted while the program was still
    # playing. After SIGCONT the loop runs the missed ticks back to back, each of them late,
    # until it has caught up: about stall / (1 - compute per tick / 1 ms) late ticks. The stall
    # must keep that under the fixture's 1000-tick overrun streak (the most the safety layer
    # allows): 0.8 s tripped OVERRUN_STREAK in 5 of 6 runs on a slow day of this VM.
    s = _ready_session(live)
    long = copy.deepcopy(PRBS)
    long["name"] = "stalled prbs"
    long["blocks"][0] |= {"periods": 3}
    tid = _start(live, s["id"], _protocol(live, long)["id"]).json()["id"]
    _wait_past(live, tid, 10.0)
    pid = live.client.get("/api/v1/status", headers=live.as_role("viewer")).json()["controller"][
        "pid"
    ]
    assert isinstance(pid, int) and pid > 0
    assert FOLLOW_GRACE_S > 0.6
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(0.6)
    finally:
        os.kill(pid, signal.SIGCONT)
    t = _finish(live, tid)
    assert t["status"] == "completed", (t["status"], t["reason"], t["trip"])
    assert t["samples_played"] == t["n_samples"]


def test_progress_read_before_the_outcome_is_committed_does_not_drop_to_zero(live: Api) -> None:
    # A progress request whose read of the trial row began before the runner's outcome was
    # committed, and that looked at the runner after it was stored, once answered "running,
    # 0 %" for a trial that had played to its end (seen as "progress went backwards").
    s = _ready_session(live)
    tid = _start(live, s["id"], _protocol(live, PRBS)["id"]).json()["id"]
    t = _finish(live, tid)
    assert t["status"] == "completed", (t["status"], t["reason"], t["trip"])
    manager = live.services.trials
    assert manager is not None and manager.active_trial_id() is None

    class StaleRead:
        """A session whose snapshot predates the commit of the outcome."""

        def get(self, model: type, key: str) -> Any:
            with live.services.db.reader() as s:
                row = s.get(model, key)
                assert row is not None
                s.expunge(row)
            row.status, row.samples_played = "running", None
            return row

    p = manager.progress(session=StaleRead(), trial_id=tid)  # type: ignore[arg-type]
    assert p.percent == 100.0 and p.samples_played == t["n_samples"]


def test_the_session_export_is_a_checksummed_bids_bundle_for_clinicians(live: Api) -> None:
    s = _ready_session(live)
    p = _protocol(live, PRBS)
    t = _finish(live, _start(live, s["id"], p["id"]).json()["id"])
    assert t["status"] == "completed", (t["status"], t["reason"], t["trip"])
    url = f"/api/v1/sessions/{s['id']}/export"
    assert live.client.post(url, json={}, headers=live.as_role("operator")).status_code == 403
    r = live.client.post(url, json={"csv": True}, headers=live.as_role("clinician"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert hashlib.sha256(r.content).hexdigest() == r.headers["x-bundle-sha256"]
    zf = zipfile.ZipFile(io.BytesIO(r.content))
    names = zf.namelist()
    motion = [n for n in names if n.endswith("_motion.tsv")]
    assert len(motion) == 1 and "run-1" in motion[0]
    rows = zf.read(motion[0]).decode().splitlines()
    assert len(rows) == t["samples_recorded"]
    events = zf.read(motion[0].replace("_motion.tsv", "_events.tsv")).decode().splitlines()
    onset = float(events[1].split("\t")[0])
    assert 0.5 <= onset < 1.0  # after the arm-to-start ticks and the 0.5 s lead
    manifest = dict(
        reversed(line.split("  ", 1)) for line in zf.read("MANIFEST.sha256").decode().splitlines()
    )
    for name in names:
        if name != "MANIFEST.sha256":
            assert hashlib.sha256(zf.read(name)).hexdigest() == manifest[name], name
    assert any(n.endswith("_recording.csv") for n in names)
    assert "session.export" in live.audit_actions()


def test_recovery_closes_a_trial_left_running_and_counts_what_was_lost(live: Api) -> None:
    """What the next server does after a kill -9: the trial row says running, the recording
    stops where the killed recorder was; the ring of the controller that outlived it says
    what was played after that."""
    s = _ready_session(live)
    p = _protocol(live, PRBS)
    svc = live.services
    data = Path(svc.settings.data_dir)
    client = LinkClient.attach(svc.settings.station)
    try:
        names = client.channel_names
        tick0 = client.controller_tick
        rel = f"recordings/{s['id']}/orphan.arrows"
        rec = TrialRecorder(client, data / rel, "orphan", start_after_tick=tick0)
        rec.start()
        time.sleep(1.2)
        rec._stop.set()  # the recorder dies without closing its stream
        rec._thread.join(2)  # type: ignore[union-attr]
        with svc.db.writer() as db:
            row = Trial(
                session_id=s["id"],
                protocol_id=p["id"],
                run=1,
                status="running",
                reason="running",
                faults=[],
                started_by=live.users["operator"].id,
                seed=0,
                mode="torque",
                limits={},
                events=[],
                n_samples=60_000,
                program_id=int(client.newest()[1][names.index("program_id")]),
                controller_pid=client.info.controller_pid,
                started_tick=tick0,
                recording_path=rel,
                recording_complete=False,
            )
            db.add(row)
            db.commit()
            tid = row.id
        time.sleep(0.3)  # the controller plays on while nobody records
        closed = recover(svc, client=client)
    finally:
        client.detach()
    assert closed == [tid]
    t = live.client.get(f"/api/v1/trials/{tid}", headers=live.as_role("viewer")).json()
    assert t["status"] == "interrupted" and "server stopped" in t["reason"]
    assert t["samples_recorded"] > 500
    # the station was idle (program_id of the idle program, not RUNNING): nothing counted as
    # played-but-lost, and the count is known because the ring still reaches back
    assert t["lost_samples"] == 0
    assert t["recording_sha256"] == sha256_file(data / rel)
    events = live.client.get(
        f"/api/v1/sessions/{s['id']}/events", headers=live.as_role("viewer")
    ).json()["data"]
    assert "trial_interrupted" in [e["kind"] for e in events]


def test_a_clinician_downloads_a_portable_export_of_chosen_patients(live: Api) -> None:
    s = _ready_session(live)
    p = _protocol(live, PRBS)
    t = _finish(live, _start(live, s["id"], p["id"]).json()["id"])
    assert t["status"] == "completed"
    code = live.client.get(
        f"/api/v1/patients/{s['patient_id']}", headers=live.as_role("viewer")
    ).json()["code"]
    other = live.patient()["code"]
    url = "/api/v1/exports/database"
    body = {"patient_codes": [code]}
    assert live.client.post(url, json=body, headers=live.as_role("operator")).status_code == 403
    r = live.client.post(url, json=body, headers=live.as_role("clinician"))
    assert r.status_code == 200, r.text
    assert hashlib.sha256(r.content).hexdigest() == r.headers["x-archive-sha256"]
    zf = zipfile.ZipFile(io.BytesIO(r.content))
    names = zf.namelist()
    assert "manifest.json" in names
    assert any(n.startswith("recordings/") for n in names)
    patients = [n for n in names if "patients" in n]
    text = b"".join(zf.read(n) for n in patients).decode()
    assert code in text and other not in text
    r = live.client.post(
        url, json={"patient_codes": ["NOBODY-1"]}, headers=live.as_role("clinician")
    )
    assert r.status_code == 422 and "NOBODY-1" in r.text
    assert "database.export" in live.audit_actions()
