"""Full disks during a trial, on real tmpfs mounts and a real controller process.

* the recordings disk fills (issue 13, item 1): the program is stopped at once, the trial ends
  ``failed`` naming the full disk, what was recorded before stays readable, and the next start
  is refused (507) with the free and the needed bytes until space is freed;
* the recorder fails (ENOSPC, the runner on its own): STOP goes out from the recorder's error;
* the data disk fills (item 5): the program is stopped, the outcome is stored (in the space of
  the outcome reserve), audited as ``trial.failed``, the audit chain verifies, writes answer
  507 naming the full disk; with no reserve the outcome waits, is answered by progress, and is
  stored once space is freed; a pending-outcome file is stored at the next server start;
* abort stops what the station still plays after the trial's runner ended.

The stop is timed from the controller's own telemetry: the wall time (``utc_s``) of its first
sample no longer RUNNING, against the moment the disk was full.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from controller.commands import CommandKind
from controller.control.safety import SafetyLimits
from controller.rt.link import Ack, AckStatus
from server.core.config import Settings
from server.db.models import AuditEntry, Patient, Trial
from server.domain import audit
from server.trials.disk import LOW_WATER_BYTES, OutcomeReserve, recording_bytes_needed
from server.trials.outcome import PENDING_DIR
from server.trials.recording import read_recording
from server.trials.recovery import recover
from server.trials.runner import TrialRunner
from tests.server.conftest import PATIENT, Api, make_settings
from tests.server.faults import fill, stopped_after, tmpfs
from tests.server.test_protocols_api import PRBS
from tests.server.test_trials_api import _protocol, _ready_session, _wait, live_stack
from tests.server.trials.test_runner import Station, torque_program

#: How soon after the disk is full the program must have stopped, s (the issue's target is
#: 0.1 s, measured by benchmarks/bench_faults.py; a loaded test machine gets a margin).
STOP_WITHIN_S = 0.5


def _long(name: str, periods: int) -> dict[str, Any]:
    body = copy.deepcopy(PRBS)
    body["name"] = name
    body["blocks"][0] |= {"periods": periods}
    return body


#: Headers by role, made before any disk fills (a token is a database write).
HEADERS: dict[str, dict[str, str]] = {}


@contextlib.contextmanager
def _live(settings: Settings) -> Iterator[Api]:
    with live_stack(settings) as api:
        HEADERS.clear()
        HEADERS.update({role: api.as_role(role) for role in ("viewer", "operator", "clinician")})
        yield api


def _status(api: Api) -> dict[str, Any]:
    r = api.client.get("/api/v1/status", headers=HEADERS["viewer"])
    assert r.status_code == 200, r.text
    return dict(r.json())


def _start(api: Api, session_id: str, protocol_id: str) -> Any:
    return api.client.post(
        f"/api/v1/sessions/{session_id}/trials",
        json={"protocol_id": protocol_id},
        headers=HEADERS["operator"],
    )


def _trial(api: Api, tid: str) -> dict[str, Any]:
    return dict(api.client.get(f"/api/v1/trials/{tid}", headers=HEADERS["viewer"]).json())


def _finish(api: Api, tid: str, timeout_s: float = 60.0) -> dict[str, Any]:
    """Wait for the stored outcome of ``tid``; return the trial."""
    return dict(
        _wait(
            lambda: (t := _trial(api, tid))["status"] not in ("starting", "running") and t,
            timeout_s,
            "the trial's stored outcome",
        )
    )


def _wait_playing(api: Api, tid: str, percent: float) -> None:
    v = HEADERS["viewer"]
    _wait(
        lambda: (
            api.client.get(f"/api/v1/trials/{tid}/progress", headers=v).json()["percent"] > percent
        ),
        what=f"{percent:g} % of the trial",
    )


def _actions(api: Api, trial_id: str) -> list[str]:
    with api.services.db.reader() as s:
        q = select(AuditEntry).where(AuditEntry.target_id == trial_id).order_by(AuditEntry.seq)
        rows = s.execute(q).scalars()
        return [e.action for e in rows]


# ---------------------------------------------------------------------- the recordings disk
@pytest.fixture
def recordings_tmpfs(settings: Settings) -> Iterator[Path]:
    settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    with tmpfs(settings.data_dir / "recordings", "3m") as path:
        yield path


def test_a_full_recordings_disk_stops_the_program_and_fails_the_trial(
    settings: Settings, recordings_tmpfs: Path
) -> None:
    with _live(settings) as live:
        h = HEADERS["operator"]
        s = _ready_session(live)
        p = _protocol(live, _long("prbs 6 s", 6))
        r = _start(live, s["id"], p["id"])
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        _wait_playing(live, tid, 15.0)
        playing = time.time()
        filler, full_at = fill(recordings_tmpfs)
        took = stopped_after(settings.station, full_at, playing_at=playing)
        assert took < STOP_WITHIN_S, f"stopped {took * 1e3:.0f} ms after the disk filled"
        t = _finish(live, tid, timeout_s=10.0)
        assert t["status"] == "failed", t
        assert "recordings disk is full" in t["reason"] and "program was stopped" in t["reason"]
        assert 0 < t["samples_played"] < t["n_samples"]
        assert "trial.failed" in _actions(live, tid)
        # the status is the monitor's view, refreshed every 0.1 s: it follows the stop soon after
        _wait(
            lambda: _status(live)["controller"]["safety_state"] in ("IDLE", "OFF"),
            2.0,
            "the status to show the stopped station",
        )
        # what was recorded before the fault is there, without a gap
        rec = read_recording(
            live.services.settings.data_dir / "recordings" / s["id"] / f"{tid}.arrows"
        )
        assert rec.n_samples > 0.1 * t["n_samples"] and rec.gaps() == 0
        # the status shows the free space; the next start is refused with free and needed bytes
        disk = _status(live)["server"]["disk"]
        assert disk["recordings_free_bytes"] < LOW_WATER_BYTES
        assert disk["data_free_bytes"] > LOW_WATER_BYTES  # the data directory is elsewhere
        again = _start(live, s["id"], p["id"])
        assert again.status_code == 507, again.text
        detail = again.json()["detail"]
        need = recording_bytes_needed(t["n_samples"]) + LOW_WATER_BYTES
        assert f"{need} bytes needed" in detail and "bytes free" in detail
        # space freed: the station runs the next trial (it was not left RUNNING)
        filler.unlink()
        again = _start(live, s["id"], p["id"])
        assert again.status_code == 201, again.text
        r = live.client.post(
            f"/api/v1/trials/{again.json()['id']}/abort", json={"reason": "done"}, headers=h
        )
        assert r.status_code == 200, r.text
        assert _finish(live, again.json()["id"])["status"] == "aborted"


@pytest.fixture
def station() -> Iterator[Station]:
    st = Station(f"disk-{os.urandom(4).hex()}")
    yield st
    st.close()


def test_a_recorder_that_hits_a_full_disk_stops_the_program_at_once(
    station: Station, tmp_path: Path
) -> None:
    """The runner alone (no free-space watch): the recorder's ENOSPC stops the program."""
    with tmpfs(tmp_path / "rec", "3m") as disk:
        prog = torque_program()
        runner = TrialRunner(
            station.client, station.send, prog, SafetyLimits(), disk / "t.arrows", "t"
        )
        failed_at: list[float] = []
        recording_failed = runner._recording_failed

        def timed(exc: BaseException) -> None:
            failed_at.append(time.time())
            recording_failed(exc)

        runner._recording_failed = timed  # type: ignore[method-assign]
        runner.start()
        time.sleep(0.6)
        playing = time.time()
        fill(disk)
        result = runner.wait(10.0)
        assert result is not None and result.status == "failed", result
        assert "recordings disk is full" in result.reason and "No space left" in result.reason
        assert failed_at, "the recorder's error callback was not called"
        took = stopped_after(station.name, failed_at[0], playing_at=playing)
        assert took < STOP_WITHIN_S, f"stopped {took * 1e3:.0f} ms after the recorder's ENOSPC"
        assert 0 < result.samples_played < prog.n_samples
        rec = read_recording(disk / "t.arrows")
        assert rec.n_samples > 0 and rec.gaps() == 0


# ---------------------------------------------------------------------- abort
def test_abort_stops_what_the_station_plays_after_the_trial_ended(settings: Settings) -> None:
    """A trial whose recording broke and whose STOP was lost ends with the station still
    RUNNING: abort must stop it all the same (it answered 409 'not running')."""
    with _live(settings) as live:
        h = HEADERS["operator"]
        s = _ready_session(live)
        tid = _start(live, s["id"], _protocol(live, _long("prbs 20 s", 20))["id"]).json()["id"]
        _wait_playing(live, tid, 3.0)
        manager = live.services.trials
        assert manager is not None and manager._active is not None
        runner = manager._active.runner
        send = runner.send

        def lose_stop(kind: CommandKind, payload: list[float], timeout_s: float) -> Ack:
            if kind == CommandKind.STOP:
                return Ack(0, AckStatus.REFUSED, "lost")
            return send(kind, payload, timeout_s)

        runner.send = lose_stop
        assert runner.recorder is not None
        runner.recorder._file.close()  # the recording breaks
        assert runner.wait(10.0) is not None
        assert runner.result is not None and "may still be playing" in runner.result.reason
        assert _finish(live, tid)["status"] == "failed"  # the outcome is stored first
        assert _status(live)["controller"]["safety_state"] == "RUNNING"
        r = live.client.post(f"/api/v1/trials/{tid}/abort", json={"reason": "stop it"}, headers=h)
        assert r.status_code == 200, r.text
        _wait(
            lambda: _status(live)["controller"]["safety_state"] in ("IDLE", "OFF"),
            5.0,
            "the station to stop",
        )
        assert _actions(live, tid)[-2:] == ["trial.failed", "trial.abort"]
        # nothing plays now: abort says so, with the outcome
        r = live.client.post(f"/api/v1/trials/{tid}/abort", json={"reason": "again"}, headers=h)
        assert r.status_code == 409 and "failed" in r.json()["detail"]


# ---------------------------------------------------------------------- the data disk
@pytest.fixture
def data_tmpfs(tmp_path: Path, sqlite_template: Path) -> Iterator[Settings]:
    """Settings whose data directory (SQLite file, recordings, reserve) is a 6 MB tmpfs."""
    with tmpfs(tmp_path / "data", "6m") as data:
        shutil.copy(sqlite_template, data / "limpact.db")
        yield make_settings(data, f"sqlite:///{data / 'limpact.db'}")


def _patients(api: Api) -> list[str]:
    with api.services.db.reader() as s:
        return sorted(p.code for p in s.execute(select(Patient)).scalars())


def _verify(api: Api) -> None:
    with api.services.db.reader() as s:
        report = audit.verify(session=s, key=api.services.audit_key)
    assert report.ok, report.problems


def test_a_full_data_disk_stops_the_program_and_stores_the_outcome(data_tmpfs: Settings) -> None:
    with _live(data_tmpfs) as live:
        s = _ready_session(live)
        manager = live.services.trials
        assert manager is not None and manager.reserve.held
        tid = _start(live, s["id"], _protocol(live, _long("prbs 8 s", 8))["id"]).json()["id"]
        _wait_playing(live, tid, 10.0)
        before = _patients(live)
        playing = time.time()
        filler, full_at = fill(data_tmpfs.data_dir)
        took = stopped_after(data_tmpfs.station, full_at, playing_at=playing)
        assert took < STOP_WITHIN_S, f"stopped {took * 1e3:.0f} ms after the disk filled"
        t = _finish(live, tid, timeout_s=10.0)
        assert t["status"] == "failed" and "disk is full" in t["reason"], t
        assert 0 < t["samples_played"] < t["n_samples"]
        assert "trial.failed" in _actions(live, tid)
        assert not manager.reserve.held  # its space took the outcome
        _verify(live)
        assert _patients(live) == before
        # the disk fills again (whatever filled it still writes): a write answers 507, naming
        # the cause
        fill(data_tmpfs.data_dir)
        r = live.client.post(
            "/api/v1/patients", json=PATIENT | {"code": "FULL-1"}, headers=HEADERS["clinician"]
        )
        assert r.status_code == 507, r.text
        assert "disk is full" in r.json()["detail"]
        assert _status(live)["server"]["disk"]["data_free_bytes"] < LOW_WATER_BYTES
        # space freed: writes and trials again, the reserve taken again at the next start
        filler.unlink()
        r = live.client.post(
            "/api/v1/patients", json=PATIENT | {"code": "FULL-2"}, headers=HEADERS["clinician"]
        )
        assert r.status_code == 201, r.text
        r = _start(live, s["id"], _protocol(live, PRBS)["id"])
        assert r.status_code == 201, r.text
        assert manager.reserve.held
        assert _finish(live, r.json()["id"])["status"] == "completed"
        _verify(live)


def test_an_outcome_the_full_disk_cannot_take_is_stored_once_space_is_freed(
    data_tmpfs: Settings,
) -> None:
    with _live(data_tmpfs) as live:
        v = HEADERS["viewer"]
        s = _ready_session(live)
        manager = live.services.trials
        assert manager is not None
        manager.reserve.release()
        manager.reserve = OutcomeReserve(data_tmpfs.data_dir, size=0)  # no reserve to give
        p = _protocol(live, _long("prbs 8 s", 8))
        tid = _start(live, s["id"], p["id"]).json()["id"]
        _wait_playing(live, tid, 10.0)
        playing = time.time()
        filler, full_at = fill(data_tmpfs.data_dir)
        assert stopped_after(data_tmpfs.station, full_at, playing_at=playing) < STOP_WITHIN_S

        def ended() -> dict[str, Any] | None:
            got = live.client.get(f"/api/v1/trials/{tid}/progress", headers=v).json()
            return got if got["status"] != "running" else None

        progress = _wait(ended, 10.0, "the trial's end")
        assert progress["status"] == "failed" and "not stored yet" in progress["reason"]
        assert "data disk is full" in progress["reason"]
        assert progress["time_left_s"] == 0.0
        assert live.client.get(f"/api/v1/trials/{tid}", headers=v).json()["status"] == "running"
        r = _start(live, s["id"], p["id"])
        assert r.status_code == 507 and f"outcome of trial {tid}" in r.json()["detail"], r.text
        filler.unlink()
        t = _wait(
            lambda: (
                (g := live.client.get(f"/api/v1/trials/{tid}", headers=v).json())["status"]
                != "running"
                and g
            ),
            5.0,
            "the outcome to be stored",
        )
        assert t["status"] == "failed" and "disk is full" in t["reason"]
        assert "trial.failed" in _actions(live, tid)
        _verify(live)


def test_a_pending_outcome_file_is_stored_at_the_next_server_start(settings: Settings) -> None:
    """The server could not store an outcome and died: the next one stores it (not as
    'interrupted')."""
    with _live(settings) as live:
        s = _ready_session(live)
        tid = _start(live, s["id"], _protocol(live, PRBS)["id"]).json()["id"]
        t = _finish(live, tid)
        assert t["status"] == "completed"
        with live.services.db.writer() as db:  # as the dead server left it
            row = db.get(Trial, tid)
            assert row is not None
            row.status, row.reason = "running", "running"
            db.commit()
        outcome = {
            "trial_id": tid,
            "status": "failed",
            "reason": "the data disk is full (0 bytes free on /x); the program was stopped",
            "faults": [],
            "samples_played": 123,
            "ended_tick": 456,
            "ended_at": "2026-12-18T12:00:00+00:00",
            "trip": None,
            "recording": {"samples": 120, "lost": 0, "complete": False},
        }
        pending = Path(settings.data_dir) / PENDING_DIR / f"{tid}.json"
        pending.parent.mkdir(exist_ok=True)
        pending.write_text(json.dumps(outcome))
        assert recover(live.services) == [tid]
        t = live.client.get(f"/api/v1/trials/{tid}", headers=HEADERS["viewer"]).json()
        assert t["status"] == "failed" and t["reason"].startswith("the data disk is full")
        assert t["samples_played"] == 123 and t["samples_recorded"] == 120
        assert _actions(live, tid)[-1] == "trial.failed"
        assert not pending.exists()
