"""Status, e-stop and fault reset against a fake controller publishing on a real link."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from types import SimpleNamespace
from typing import Any

import pytest
from fastapi.testclient import TestClient

from controller.commands import CommandKind
from server.app import create_app
from server.core.config import Settings
from server.domain.checklists import DON_TEMPLATE
from tests.server.conftest import FIT, Api
from tests.server.fake_controller import FakeController


def _wait(cond: Callable[[], Any], timeout_s: float = 3.0) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


@pytest.fixture
def fake(settings: Settings) -> Iterator[FakeController]:
    controller = FakeController(settings.station).start()
    yield controller
    controller.stop()


@pytest.fixture
def live(settings: Settings, fake: FakeController) -> Iterator[Api]:
    app = create_app(settings, migrate=False)
    with TestClient(app) as client:
        api = Api(client=client, services=app.state.services)
        v = api.as_role("viewer")
        _wait(lambda: client.get("/api/v1/status", headers=v).json()["controller"]["alive"])
        yield api
    app.state.services.db.close()


def _status(api: Api) -> dict[str, Any]:
    return api.client.get("/api/v1/status", headers=api.as_role("viewer")).json()["controller"]


def test_status_reports_state_mode_faults_tick_and_timing(live: Api, fake: FakeController) -> None:
    c = _wait(lambda: (s := _status(live))["last_10s"] and s["last_10s"]["samples"] > 50 and s)
    assert c["attached"] and c["alive"] and c["safety_state"] == "OFF" and c["mode"] == "off"
    assert c["faults"] == [] and c["tick"] > 0 and c["channels"] == 9
    assert c["pid"] > 0
    t = c["last_10s"]
    assert (
        t["missed"] is not None
        and 0 <= t["missed_rate"] <= 1
        and t["late_p99_us"] >= t["late_p50_us"]
    )
    assert t["lost_samples"] == 0 and c["since_start"]["samples"] >= t["samples"]
    # The server's heartbeat reaches the controller.
    beats = fake.link.server_beats
    _wait(lambda: fake.link.server_beats > beats + 5)
    assert fake.link.server_heartbeat_age_s(time.monotonic_ns()) < 0.5


def test_estop_by_any_user_latches_and_blocks_the_session_until_reset(
    live: Api, fake: FakeController
) -> None:
    s = live.session()
    op = live.as_role("operator")
    live.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=op)
    cl = live.client.post(
        f"/api/v1/sessions/{s['id']}/checklists", json={"kind": "don"}, headers=op
    ).json()
    for step in DON_TEMPLATE.steps:
        live.client.post(
            f"/api/v1/sessions/{s['id']}/checklists/{cl['id']}/steps/{step.key}/confirm",
            json={},
            headers=op,
        )
    assert (
        live.client.get(f"/api/v1/sessions/{s['id']}/readiness", headers=op).json()["ready"] is True
    )

    r = live.client.post("/api/v1/status/estop", headers=live.as_role("viewer"))
    assert r.status_code == 200 and r.json()["delivered"] and r.json()["accepted"]
    assert CommandKind.ESTOP in fake.received
    safety = _wait(
        lambda: (
            (x := live.client.get("/api/v1/status/safety", headers=op).json())["estop_active"] and x
        )
    )
    assert safety["latched_fault"] and safety["faults"] == ["ESTOP"]
    # pressed again while latched: ESTOP goes out again and is acknowledged again
    r = live.client.post("/api/v1/status/estop", headers=live.as_role("viewer"))
    assert r.status_code == 200 and r.json()["reason"] == "e-stop latched", r.text
    assert fake.received.count(CommandKind.ESTOP) == 2
    ready = live.client.get(f"/api/v1/sessions/{s['id']}/readiness", headers=op).json()
    assert not ready["ready"] and ready["blocking"] == ["controller fault latched"]
    assert "controller.estop" in live.audit_actions()

    body = {"reason": "Patient asked to stop; checked."}
    assert (
        live.client.post(
            "/api/v1/status/reset-fault", json=body, headers=live.as_role("viewer")
        ).status_code
        == 403
    )
    r = live.client.post("/api/v1/status/reset-fault", json=body, headers=op)
    assert r.status_code == 200 and r.json()["accepted"]
    _wait(lambda: _status(live)["safety_state"] == "OFF")
    r = live.client.post("/api/v1/status/reset-fault", json=body, headers=op)
    assert r.status_code == 409 and "no fault is latched" in r.json()["detail"]
    resets = live.client.get(
        "/api/v1/audit?action=controller.reset_fault", headers=live.as_role("admin")
    ).json()["data"]
    assert (
        len(resets) == 2
        and resets[1]["reason"] == body["reason"]
        and resets[1]["before"]["state"] == "ESTOP"
    )


def test_an_unacknowledged_estop_withholds_the_heartbeat_until_the_reset(
    live: Api, fake: FakeController
) -> None:
    fake.answer_commands = False
    r = live.client.post("/api/v1/status/estop", headers=live.as_role("viewer"))
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["estop_written"] and body["heartbeat_withheld"] and body["press_recorded"]
    assert not body["delivered"] and "heartbeat withheld until the reset: yes" in body["detail"]
    beats = fake.link.server_beats
    time.sleep(1.5)  # longer than the old 1 s hold: withheld until the reset now
    assert fake.link.server_beats == beats  # silent: an armed controller would trip
    assert fake.link.server_heartbeat_age_s(time.monotonic_ns()) >= 1.4
    assert _status(live)["heartbeat_withheld"] is True
    op = live.as_role("operator")
    body = {"reason": "Checked the patient after the e-stop."}
    # nothing but the e-stop may go into the mailbox while it waits there
    r = live.client.post("/api/v1/status/return-to-range", json=body, headers=op)
    assert r.status_code == 409 and "e-stop" in r.json()["detail"], r.text
    r = live.client.post("/api/v1/status/reset-fault", json=body, headers=op)
    assert r.status_code == 409 and "not acknowledged it yet" in r.json()["detail"], r.text
    fake.answer_commands = True  # the controller reads the ESTOP still in its mailbox
    _wait(lambda: _status(live)["safety_state"] == "ESTOP")
    assert fake.received == [CommandKind.ESTOP]
    assert fake.link.server_beats == beats  # still withheld: only the reset releases it
    r = live.client.post("/api/v1/status/reset-fault", json=body, headers=op)
    assert r.status_code == 200 and "latch was released" in r.json()["reason"], r.text
    assert fake.link.server_beats > beats
    _wait(lambda: (s := _status(live))["safety_state"] == "OFF" and not s["heartbeat_withheld"])


def test_an_estop_without_a_controller_latches_and_reaches_the_next_one(
    live: Api, fake: FakeController, settings: Settings
) -> None:
    fake.stop()
    c = _wait(lambda: (s := _status(live))["alive"] is False and s)
    assert c["supervised"] is False
    _wait(lambda: not _status(live)["attached"])
    r = live.client.post("/api/v1/status/estop", headers=live.as_role("viewer"))
    assert r.status_code == 202, r.text
    body = r.json()
    assert not body["estop_written"] and body["heartbeat_withheld"] and body["press_recorded"]
    assert "no controller link segment" in body["reason"]
    assert "ESTOP written to the mailbox: no" in body["detail"]
    rows = live.client.get(
        "/api/v1/audit?action=controller.estop", headers=live.as_role("admin")
    ).json()["data"]
    assert len(rows) == 1 and rows[0]["after"]["estop_written"] is False
    # a controller that appears later gets the latched e-stop and no heartbeat
    second = FakeController(settings.station).start()
    try:
        _wait(lambda: _status(live)["safety_state"] == "ESTOP")
        assert second.received == [CommandKind.ESTOP] and second.link.server_beats == 0
        assert _status(live)["estop_acknowledged"] is True
        r = live.client.post(
            "/api/v1/status/reset-fault",
            json={"reason": "Controller restarted; patient checked."},
            headers=live.as_role("operator"),
        )
        assert r.status_code == 200, r.text
        _wait(lambda: second.link.server_beats > 0 and _status(live)["safety_state"] == "OFF")
    finally:
        second.stop()


def test_return_to_range_is_for_operators_forwarded_audited_and_a_refusal_explained(
    live: Api, fake: FakeController
) -> None:
    body = {"reason": "Shoulder sank below its range after the restart; patient checked."}
    url = "/api/v1/status/return-to-range"
    assert live.client.post(url, json=body, headers=live.as_role("viewer")).status_code == 403
    assert live.client.post(url, json={}, headers=live.as_role("operator")).status_code == 422
    assert CommandKind.RETURN_TO_RANGE not in fake.received
    r = live.client.post(url, json=body, headers=live.as_role("operator"))
    # The stand-in controller refuses it; the server says who refused and why, and audits it.
    assert r.status_code == 409
    assert r.json()["detail"] == (
        "the controller refused the return to range: RETURN_TO_RANGE not allowed in OFF"
    )
    assert CommandKind.RETURN_TO_RANGE in fake.received
    rows = live.client.get(
        "/api/v1/audit?action=controller.return_to_range", headers=live.as_role("admin")
    ).json()["data"]
    assert len(rows) == 1 and rows[0]["reason"] == body["reason"]
    assert rows[0]["before"]["state"] == "OFF" and rows[0]["after"]["accepted"] is False


def _audited(api: Api, action: str) -> list[dict[str, Any]]:
    r = api.client.get(f"/api/v1/audit?action={action}", headers=api.as_role("admin"))
    assert r.status_code == 200, r.text
    rows: list[dict[str, Any]] = r.json()["data"]
    return rows


def test_without_a_controller_the_commands_are_refused_and_the_estop_is_audited(
    api: Api,
) -> None:
    """A server without a station monitor or a supervisor (the ``api`` fixture): the commands
    answer 409 in words and are not audited; the e-stop press is audited and answered 409."""
    body = {"reason": "Checking the refusals of a server without a controller."}
    operator = api.as_role("operator")
    for path, action in [
        ("/status/reset-fault", "controller.reset_fault"),
        ("/status/return-to-range", "controller.return_to_range"),
    ]:
        r = api.client.post(f"/api/v1{path}", json=body, headers=operator)
        assert r.status_code == 409, r.text
        assert r.json() == {"detail": "no controller is configured on this server"}
        assert _audited(api, action) == []
    r = api.client.post("/api/v1/status/controller/restart", json=body, headers=operator)
    assert r.status_code == 409, r.text
    assert r.json() == {"detail": "this server does not supervise a controller (--no-controller)"}
    assert _audited(api, "controller.restart") == []

    r = api.client.post("/api/v1/status/estop", headers=api.as_role("viewer"))
    assert r.status_code == 409, r.text
    pressed = r.json()
    assert not pressed["delivered"] and not pressed["estop_written"]
    assert pressed["press_recorded"] and pressed["reason"] == (
        "no controller is configured on this server"
    )
    assert pressed["detail"] == (
        "e-stop not acknowledged (no controller is configured on this server): ESTOP written "
        "to the mailbox: no; heartbeat withheld until the reset: no; press recorded: yes"
    )
    (row,) = _audited(api, "controller.estop")
    assert row["target_type"] == "controller" and row["target_id"] == api.services.settings.station
    assert row["after"]["delivered"] is False and row["after"]["estop_written"] is False


def test_a_controller_that_does_not_answer_a_command_is_a_503_and_not_audited(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Connected but silent: 503 naming the silence (no Retry-After), nothing audited; a
    latched e-stop the controller has not acknowledged refuses the reset with 409."""
    from controller.rt.link import LinkError
    from server.station.monitor import EstopLatchedError, StationSnapshot

    def silent(*_: Any, **__: Any) -> Any:
        raise TimeoutError("no ack in 0.5 s")

    snap = StationSnapshot(station="s", attached=True, alive=True, safety_state="FAULT")
    monitor = SimpleNamespace(snapshot=lambda: snap, send=silent, release_estop=lambda: False)
    monkeypatch.setattr(api.services, "monitor", monitor)
    body = {"reason": "Checking a controller that does not answer."}
    operator = api.as_role("operator")
    r = api.client.post("/api/v1/status/reset-fault", json=body, headers=operator)
    assert r.status_code == 503, r.text
    assert r.json() == {"detail": "the controller did not answer: no ack in 0.5 s"}
    assert "retry-after" not in r.headers
    assert _audited(api, "controller.reset_fault") == []

    def latched(*_: Any, **__: Any) -> Any:
        raise EstopLatchedError("the e-stop is latched")

    monitor.send = latched
    r = api.client.post("/api/v1/status/return-to-range", json=body, headers=operator)
    assert r.status_code == 409 and r.json() == {"detail": "the e-stop is latched"}, r.text
    monitor.release_estop = latched
    r = api.client.post("/api/v1/status/reset-fault", json=body, headers=operator)
    assert r.status_code == 409 and r.json() == {"detail": "the e-stop is latched"}, r.text

    def gone(*_: Any, **__: Any) -> Any:
        raise LinkError("the segment is gone")

    monitor.send, monitor.release_estop = gone, lambda: False
    r = api.client.post("/api/v1/status/return-to-range", json=body, headers=operator)
    assert r.status_code == 503, r.text
    assert r.json() == {"detail": "the controller did not answer: the segment is gone"}
    assert _audited(api, "controller.return_to_range") == []
    snap = StationSnapshot(station="s", attached=True, alive=False)
    monitor.snapshot = lambda: snap
    r = api.client.post("/api/v1/status/return-to-range", json=body, headers=operator)
    assert r.status_code == 409 and r.json() == {"detail": "the controller is not connected"}
