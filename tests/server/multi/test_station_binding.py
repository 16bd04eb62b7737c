"""Sessions bound to their station, readiness from the owner, recovery of one's own trials only,
and the station overview: real servers on one PostgreSQL (issue 16, defects 1 and 2).

Defect 1: server B started a trial on a session opened at station A (on B's controller), and
B said "ready" for A's session while A was in e-stop. Defect 2: A's crash recovery closed the
trial B was running. The recovery rule is also checked on rows as the old code left them (a
trial of station B in a session of station A), where the live path can no longer make them.
"""

from __future__ import annotations

import datetime as dt
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.db.models import (
    ClinicalSession,
    Patient,
    Protocol,
    Trial,
    TrialStatus,
    User,
)
from server.services import build_services
from server.trials.recovery import recover
from tests.server.conftest import make_settings
from tests.server.live import PATIENT, LiveServer, prbs_protocol, wait_for

Stations = Callable[..., list[LiveServer]]
#: How long a server's restart may take here (the harness's start bound, for the same reason).
START_S = 240.0


def _protocol(server: LiveServer, name: str, seconds: float) -> str:
    return str(server.post("/protocols", json=prbs_protocol(name, seconds))["id"])


def _wait_ended(server: LiveServer, trial_id: str, timeout_s: float) -> dict[str, Any]:
    def ended() -> dict[str, Any] | None:
        t = server.api().get(f"/trials/{trial_id}").json()
        return None if t["status"] in ("starting", "running") else dict(t)

    return dict(wait_for(ended, timeout_s, f"the end of trial {trial_id}"))


def _stations(server: LiveServer) -> dict[str, dict[str, Any]]:
    r = server.api().get("/stations")
    assert r.status_code == 200, r.text
    return {s["name"]: s for s in r.json()["data"]}


def test_session_is_bound_to_its_station(stations: Stations) -> None:
    """B refuses A's session (409 naming both stations); A's trial records station A and A's
    server; with A in e-stop B's readiness for A's session is A's fault, never "ready"; once
    A is gone it "cannot be known"; the overview lists both, A offline after its kill."""
    a, b = stations(2)
    sid = a.ready_session("BIND-A1")
    pid = _protocol(a, "binding", 2.0)

    r = b.api().post(f"/sessions/{sid}/trials", json={"protocol_id": pid})
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert f"open at station {a.station}" in detail, detail
    assert f"this is station {b.station}" in detail, detail
    assert f"from station {a.station}'s console" in detail, detail
    assert b.api().get(f"/sessions/{sid}/trials").json()["count"] == 0  # nothing ran on B

    started = a.start_trial(sid, pid)
    ended = _wait_ended(a, started["id"], 30.0)
    assert ended["status"] == "completed", ended
    seen_on_b = b.api().get(f"/trials/{started['id']}").json()
    a_server_id = _stations(b)[a.station]["server_id"]
    assert seen_on_b["station"] == a.station
    assert seen_on_b["server_id"] == a_server_id

    # Both stations online in the overview, as every server sees it.
    for who in (a, b):
        listed = _stations(who)
        assert listed[a.station]["state"] == "online" and listed[b.station]["state"] == "online"
        assert listed[a.station]["this_server"] is (who is a)
        assert listed[a.station]["session_id"] == sid
        assert listed[a.station]["patient_code"] == "BIND-A1"
        assert listed[a.station]["operator_username"] == a.username

    ready_b = b.api().get(f"/sessions/{sid}/readiness").json()
    assert ready_b["ready"] is True and ready_b["controller_source"] == "station_row", ready_b

    # A in e-stop: A says so, and so does B (from A's row), never "ready".
    a.api().post("/status/estop")
    wait_for(lambda: a.status()["safety_state"] == "ESTOP", 5.0, "A's e-stop")
    ready_a = a.api().get(f"/sessions/{sid}/readiness").json()
    assert ready_a["ready"] is False and "controller fault latched" in ready_a["blocking"]

    def b_sees_fault() -> dict[str, Any] | None:
        got = dict(b.api().get(f"/sessions/{sid}/readiness").json())
        return got if not got["ready"] else None

    ready_b = wait_for(b_sees_fault, 5.0, "B to see A's e-stop")
    assert any(
        text.startswith(f"controller fault latched at station {a.station}")
        for text in ready_b["blocking"]
    ), ready_b
    session_on_b = b.api().get(f"/sessions/{sid}").json()
    assert session_on_b["state"] != "ready" and session_on_b["readiness"]["ready"] is False
    assert _stations(b)[a.station]["safety_state"] == "ESTOP"

    # A killed: B cannot know A's state; the overview shows A offline.
    a.kill()
    t_kill = time.monotonic()

    def a_offline() -> dict[str, Any] | None:
        got = _stations(b)[a.station]
        return got if got["state"] == "offline" else None

    offline = wait_for(a_offline, 15.0, "A offline in B's overview")
    assert offline["last_seen_age_s"] >= 5.0
    assert time.monotonic() - t_kill < 12.0  # within the liveness window and a refresh
    ready_b = b.api().get(f"/sessions/{sid}/readiness").json()
    assert ready_b["ready"] is False and ready_b["controller_source"] == "unknown"
    assert any(
        f"station {a.station}'s state cannot be known (its server was last seen" in text
        for text in ready_b["blocking"]
    ), ready_b
    assert _stations(b)[b.station]["state"] == "online"


def test_recovery_spares_the_trial_another_station_runs(stations: Stations) -> None:
    """B runs a trial in B's session; A is killed (-9) and restarted meanwhile; A's recovery
    leaves B's trial running, and it completes (no ``trial.interrupted`` in the audit)."""
    # B with its controller, A without one. A's restart loads the machine while B's trial
    # plays: B's loop keeps its safety, but a streak of late ticks (not what this tests; the
    # overrun trip has tests of its own) is allowed to be long.
    b, a = stations(2, controllers=1, overrun_streak=1000)
    sid_b = b.ready_session("REC-B1")
    pid = _protocol(b, "long", 40.0)
    # The dry-run of a long protocol takes minutes on a busy machine: done first (the start
    # reuses it), so that the start answers at once.
    r = b.api().post(f"/protocols/{pid}/dry-run", json={"session_id": sid_b}, timeout=900.0)
    assert r.status_code == 200, r.text
    a.kill()
    restart = threading.Thread(target=a.start, kwargs={"timeout_s": START_S})
    restart.start()  # A registers its station, then recovers, then answers
    started = b.start_trial(sid_b, pid)
    tid = started["id"]
    assert started["station"] == b.station
    restart.join(START_S + 10.0)
    a_row = _stations(b)[a.station]
    if a.api().get(f"/trials/{tid}").json()["status"] == "running":  # A answered in time
        on_a = a.api().get(f"/trials/{tid}/progress").json()  # not final; says where it runs
        assert on_a["status"] == "running" and f"running at station {b.station}" in on_a["reason"]
    ended = _wait_ended(b, tid, 120.0)
    assert ended["status"] == "completed", ended
    assert ended["recording_complete"] is True
    # A's recovery (right after its registration) ran while B's trial was under way.
    t0, t1, ta = (
        dt.datetime.fromisoformat(x)
        for x in (ended["started_at"], ended["ended_at"], a_row["started_at"])
    )
    assert t0 < ta < t1, (ended, a_row)
    actions = [
        e["action"]
        for e in b.api().get("/audit", params={"target_id": tid, "limit": 50}).json()["data"]
    ]
    assert "trial.interrupted" not in actions, actions
    assert "trial.completed" in actions and "trial.start" in actions, actions


def test_recovery_closes_only_this_stations_trials(tmp_path: Path, pg_database: str) -> None:
    """Rows as the old code could leave them: a trial of station B in a session of station A
    (defect 1), a trial of A from before trials recorded their station, one of A's own. The
    recovery of A closes the last two and leaves B's."""
    settings = make_settings(
        tmp_path / "data", pg_database, station="stA", secret_key=secrets.token_urlsafe(32)
    )
    services = build_services(settings, monitor=False)
    try:
        with services.db.writer() as s:
            user = User(username="op", role="operator", password_hash="x")
            patient = Patient(code="REC-1", **PATIENT)
            s.add_all([user, patient])
            s.flush()
            clinical = ClinicalSession(
                patient_id=patient.id, operator_id=user.id, station="stA", status="open"
            )
            s.add(clinical)
            s.flush()
            protocol_id = s.query(Protocol.id).first()[0]  # type: ignore[index]
            ids = {}
            for run, station in enumerate(("stB", None, "stA"), start=1):
                t = Trial(
                    session_id=clinical.id,
                    protocol_id=protocol_id,
                    run=run,
                    status=TrialStatus.RUNNING,
                    reason="running",
                    started_by=user.id,
                    mode="torque",
                    limits={},
                    n_samples=10_000,
                    recording_path="",
                    station=station,
                )
                s.add(t)
                s.flush()
                ids[station] = t.id
            s.commit()
        closed = recover(services)
        assert sorted(closed) == sorted([ids[None], ids["stA"]])
        with services.db.reader() as s:
            b_trial = s.get(Trial, ids["stB"])
            assert b_trial is not None and b_trial.status == TrialStatus.RUNNING
            for key in (None, "stA"):
                own = s.get(Trial, ids[key])
                assert own is not None and own.status == TrialStatus.INTERRUPTED
    finally:
        services.db.close()
