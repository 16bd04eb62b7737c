"""Don/doff checklists (the paper's donning order), overrides, session state and closing."""

from __future__ import annotations

import warnings
from typing import Any

import pytest
from sqlalchemy import func, select

from server.db.models import Checklist, ChecklistStep
from server.domain.checklists import DOFF_TEMPLATE, DON_TEMPLATE
from tests.server.conftest import FIT, Api


def _start(api: Api, session_id: str, kind: str) -> dict[str, Any]:
    r = api.client.post(
        f"/api/v1/sessions/{session_id}/checklists",
        json={"kind": kind},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 201, r.text
    return r.json()


def _confirm(
    api: Api, session_id: str, cl: dict[str, Any], key: str, role: str = "operator"
) -> Any:
    url = f"/api/v1/sessions/{session_id}/checklists/{cl['id']}/steps/{key}/confirm"
    return api.client.post(url, json={}, headers=api.as_role(role))


def test_don_template_follows_the_papers_order_after_the_safety_steps() -> None:
    keys = [s.key for s in DON_TEMPLATE.steps]
    assert keys[:4] == ["low_pressure", "rom_limits_loaded", "stop_button_tested", "beacon_on"]
    assert keys[4:] == [
        "proximal_upper_brace",
        "adjust_upper_arm_length",
        "distal_upper_brace",
        "proximal_forearm_brace",
        "adjust_forearm_length",
        "distal_forearm_brace",
    ]
    braces = [s.key for s in DOFF_TEMPLATE.steps if s.key.endswith("brace")]
    assert braces == [k for k in reversed(keys) if k.endswith("brace")]
    assert DOFF_TEMPLATE.steps[0].safety and DOFF_TEMPLATE.steps[0].key == "controller_safe"


def test_steps_are_confirmed_in_order_by_a_user_and_timed(api: Api) -> None:
    s = api.session()
    cl = _start(api, s["id"], "don")
    assert cl["next_step"] == "low_pressure" and not cl["complete"]
    r = _confirm(api, s["id"], cl, "beacon_on")
    assert r.status_code == 409 and "next step is 'low_pressure'" in r.json()["detail"]
    assert _confirm(api, s["id"], cl, "low_pressure", role="viewer").status_code == 403
    for step in DON_TEMPLATE.steps:
        r = _confirm(api, s["id"], cl, step.key)
        assert r.status_code == 200, r.text
    done = r.json()
    assert done["complete"] and done["next_step"] is None and done["duration_s"] >= 0
    assert done["paper_don_time_s"] == 60
    operator = api.users["operator"].id
    assert all(st["status"] == "confirmed" and st["done_by"] == operator for st in done["steps"])
    assert sum(st["elapsed_s"] for st in done["steps"]) == pytest.approx(done["duration_s"])
    assert _confirm(api, s["id"], cl, "low_pressure").status_code == 409
    assert "checklist.complete" in api.audit_actions()


def test_skipping_needs_a_clinician_and_a_reason_and_is_audited(api: Api) -> None:
    s = api.session()
    cl = _start(api, s["id"], "don")
    url = f"/api/v1/sessions/{s['id']}/checklists/{cl['id']}/steps/low_pressure/skip"
    body = {"reason": "Pressure selector broken; pump set by hand"}
    assert api.client.post(url, json=body, headers=api.as_role("operator")).status_code == 403
    assert (
        api.client.post(url, json={"reason": "  "}, headers=api.as_role("clinician")).status_code
        == 422
    )
    r = api.client.post(url, json=body, headers=api.as_role("clinician"))
    assert r.status_code == 200 and r.json()["steps"][0]["status"] == "skipped"
    e = api.client.get(
        "/api/v1/audit?action=checklist.override", headers=api.as_role("admin")
    ).json()["data"]
    assert (
        len(e) == 1 and e[0]["reason"] == body["reason"] and e[0]["after"]["step"] == "low_pressure"
    )


def test_one_unfinished_checklist_of_a_kind_at_a_time(api: Api) -> None:
    s = api.session()
    _start(api, s["id"], "don")
    r = api.client.post(
        f"/api/v1/sessions/{s['id']}/checklists",
        json={"kind": "don"},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 409
    assert (
        len(
            api.client.get(
                f"/api/v1/sessions/{s['id']}/checklists", headers=api.as_role("viewer")
            ).json()["data"]
        )
        == 1
    )


def test_session_state_follows_fit_and_don_and_doff(api: Api) -> None:
    s = api.session()
    v, op = api.as_role("viewer"), api.as_role("operator")
    ready = api.client.get(f"/api/v1/sessions/{s['id']}/readiness", headers=v).json()
    assert not ready["ready"] and ready["blocking"][:2] == [
        "no fit recorded",
        "don checklist not complete",
    ]
    api.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=op)
    cl = _start(api, s["id"], "don")
    for step in DON_TEMPLATE.steps:
        _confirm(api, s["id"], cl, step.key)
    ready = api.client.get(f"/api/v1/sessions/{s['id']}/readiness", headers=v).json()
    assert ready["fit_recorded"] and ready["don_complete"]
    assert ready["blocking"] == ["controller not connected"]  # no controller in this app
    assert (
        api.client.get(f"/api/v1/sessions/{s['id']}", headers=v).json()["state"]
        == "controller not connected"
    )
    _start(api, s["id"], "doff")
    assert not api.client.get(f"/api/v1/sessions/{s['id']}/readiness", headers=v).json()[
        "don_complete"
    ]


def test_closing_needs_a_reason_when_the_patient_was_not_doffed(api: Api) -> None:
    s = api.session()
    op = api.as_role("operator")
    _start(api, s["id"], "don")
    r = api.client.post(f"/api/v1/sessions/{s['id']}/close", json={}, headers=op)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "reason"]
    r = api.client.post(
        f"/api/v1/sessions/{s['id']}/close", json={"reason": "Emergency doff"}, headers=op
    )
    assert r.status_code == 200 and r.json()["status"] == "closed" and r.json()["state"] == "closed"
    assert r.json()["closed_at"] is not None
    # A closed session takes no more changes.
    assert (
        api.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=op).status_code == 409
    )
    assert (
        api.client.patch(f"/api/v1/sessions/{s['id']}", json={"notes": "x"}, headers=op).status_code
        == 409
    )
    assert (
        api.client.post(
            f"/api/v1/sessions/{s['id']}/events", json={"text": "x"}, headers=op
        ).status_code
        == 409
    )
    kinds = [
        e["kind"]
        for e in api.client.get(f"/api/v1/sessions/{s['id']}/events", headers=op).json()["data"]
    ]
    assert kinds == ["session_opened", "don_started", "session_closed"]


def test_sessions_are_listed_and_handed_over(api: Api) -> None:
    p = api.patient()
    a, b = api.session(p["id"]), api.session()
    v = api.as_role("viewer")
    assert api.client.get(f"/api/v1/sessions?patient_id={p['id']}", headers=v).json()["count"] == 1
    assert {
        x["id"] for x in api.client.get("/api/v1/sessions?status=open", headers=v).json()["data"]
    } == {a["id"], b["id"]}
    other = api.user("operator")
    r = api.client.patch(
        f"/api/v1/sessions/{a['id']}",
        json={"operator_id": other.id},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 200 and r.json()["operator_username"] == other.username
    viewer = api.user("viewer")
    r = api.client.patch(
        f"/api/v1/sessions/{a['id']}",
        json={"operator_id": viewer.id},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "operator_id"]
    assert (
        api.client.delete(
            f"/api/v1/sessions/{a['id']}", headers=api.as_role("operator")
        ).status_code
        == 403
    )
    assert (
        api.client.delete(
            f"/api/v1/sessions/{a['id']}", headers=api.as_role("clinician")
        ).status_code
        == 204
    )
    assert api.client.get(f"/api/v1/sessions/{a['id']}", headers=v).status_code == 404


def test_a_note_is_logged_in_the_session_and_audited(api: Api) -> None:
    s = api.session()
    op = api.as_role("operator")
    text = "Patient reports shoulder discomfort."
    r = api.client.post(f"/api/v1/sessions/{s['id']}/events", json={"text": text}, headers=op)
    assert r.status_code == 201, r.text
    note = r.json()
    assert note["kind"] == "note" and note["detail"] == {"text": text}
    rows = api.client.get("/api/v1/audit?action=session.note", headers=api.as_role("admin")).json()[
        "data"
    ]
    assert len(rows) == 1 and rows[0]["target_type"] == "session"
    assert rows[0]["target_id"] == s["id"]
    assert rows[0]["after"] == {"event_id": note["id"], "text": text}


def test_deleting_a_session_removes_its_checklists_and_steps_in_order(api: Api) -> None:
    """Steps go before their checklists: the mapped classes have no relationship for the unit of
    work to order them by, and a checklist deleted first takes its steps with it by the foreign
    key's cascade, leaving the steps' own DELETE to match nothing (SQLAlchemy warns; the
    schemathesis run showed it)."""
    s = api.session()
    don = _start(api, s["id"], "don")
    assert _confirm(api, s["id"], don, "low_pressure").status_code == 200
    _start(api, s["id"], "doff")
    with api.services.db.reader() as db:
        n_steps = db.execute(select(func.count()).select_from(ChecklistStep)).scalar_one()
    assert n_steps == len(DON_TEMPLATE.steps) + len(DOFF_TEMPLATE.steps)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an SAWarning from the flush fails the request
        r = api.client.delete(
            f"/api/v1/sessions/{s['id']}?reason=entered twice",
            headers=api.as_role("clinician"),
        )
    assert r.status_code == 204, r.text
    with api.services.db.reader() as db:
        assert db.execute(select(func.count()).select_from(ChecklistStep)).scalar_one() == 0
        assert db.execute(select(func.count()).select_from(Checklist)).scalar_one() == 0
    assert "session.delete" in api.audit_actions()
