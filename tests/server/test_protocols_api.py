"""Protocols over the API: versions, immutability once run, validation (every problem, wire
units), the built-in library, and dry-runs with the session's patient arm."""

from __future__ import annotations

import copy
from typing import Any

import pytest
from sqlalchemy import func, select

from controller.protocols.library import builtin_protocols
from server.db.models import Protocol
from tests.server.conftest import FIT, Api

PRBS: dict[str, Any] = {
    "name": "elbow prbs",
    "description": "torque PRBS on the elbow",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q4"],
            "amplitude_nm": 3.0,
            "prbs_bits": 8,
            "bit_period_s": 0.004,
            "periods": 1,
            "fade_in_s": 0.1,
            "fade_out_s": 0.1,
        }
    ],
}
STRETCH: dict[str, Any] = {
    "name": "elbow stretch",
    "blocks": [
        {
            "kind": "ramp_and_hold",
            "joints": ["q4"],
            "amplitude_deg": 20.0,
            "velocity_deg_s": 120.0,
            "hold_s": 0.5,
            "repetitions": 2,
            "rest_after_s": 0.5,
        }
    ],
    "start_pose_deg": [20.0, 20.0, 0.0, 80.0],
}


def _count(api: Api) -> int:
    with api.services.db.reader() as s:
        return int(s.execute(select(func.count()).select_from(Protocol)).scalar_one())


def _post(api: Api, body: dict[str, Any], role: str = "operator") -> Any:
    return api.client.post("/api/v1/protocols", json=body, headers=api.as_role(role))


def _session_with_fit(api: Api, **patient: Any) -> dict[str, Any]:
    s = api.session(api.patient(**patient)["id"])
    r = api.client.post(
        f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=api.as_role("operator")
    )
    assert r.status_code == 201, r.text
    return s


def test_a_protocol_is_stored_as_version_1_with_its_kind_and_duration(api: Api) -> None:
    r = _post(api, PRBS)
    assert r.status_code == 201, r.text
    p = r.json()
    assert (p["name"], p["version"], p["kind"], p["locked"], p["builtin"]) == (
        "elbow prbs",
        1,
        "torque",
        False,
        False,
    )
    # 255 bits x 4 ms + 0.5 s lead + 0.5 s tail
    assert p["duration_s"] == pytest.approx(255 * 0.004 + 1.0, abs=2e-3)
    assert p["body"]["blocks"][0]["amplitude_nm"] == 3.0
    got = api.client.get(f"/api/v1/protocols/{p['id']}", headers=api.as_role("viewer")).json()
    assert got == p
    r2 = _post(api, STRETCH)
    assert r2.status_code == 201 and r2.json()["kind"] == "position"
    assert "protocol.create" in api.audit_actions()


def test_every_problem_is_reported_at_once_in_wire_units_and_nothing_is_stored(api: Api) -> None:
    before = _count(api)
    bad = copy.deepcopy(STRETCH)
    bad["blocks"][0]["joints"] = ["q4", "q9"]
    bad["blocks"][0]["velocity_deg_s"] = 2000.0
    bad["blocks"].append({"kind": "torque_prbs", "joints": [2], "amplitude_nm": 50.0})
    r = _post(api, bad)
    assert r.status_code == 422, r.text
    detail = {d["field"]: d for d in r.json()["detail"]}
    assert detail["body.blocks.0.joints.1"]["input"] == "q9"
    assert "unknown" in detail["body.blocks.0.joints.1"]["msg"]
    v = detail["body.blocks.0.velocity_deg_s"]
    assert v["input"] == 2000.0 and "deg/s" in v["ctx"]["allowed"] and "rad" not in v["msg"]
    assert "573" in v["ctx"]["allowed"]  # 10 rad/s in deg/s
    assert detail["body.blocks.1.amplitude_nm"]["input"] == 50.0
    assert "36 N m" in detail["body.blocks.1.amplitude_nm"]["ctx"]["allowed"]
    # a torque block in a position protocol
    assert "body.blocks.0.kind" in detail
    assert _count(api) == before


def test_an_amplitude_in_the_wrong_unit_is_refused_by_name(api: Api) -> None:
    bad = copy.deepcopy(PRBS)
    bad["blocks"][0]["amplitude_deg"] = 5.0
    r = _post(api, bad)
    assert r.status_code == 422
    fields = {d["field"] for d in r.json()["detail"]}
    assert "body.blocks.0.amplitude_deg" in fields


def test_an_unrun_version_is_edited_in_place_a_run_one_makes_a_new_version(api: Api) -> None:
    p = _post(api, PRBS).json()
    edit = copy.deepcopy(PRBS)
    edit["blocks"][0]["amplitude_nm"] = 4.0
    h = api.as_role("operator")
    r = api.client.put(f"/api/v1/protocols/{p['id']}", json=edit, headers=h)
    assert r.status_code == 200 and r.json()["id"] == p["id"] and r.json()["version"] == 1
    assert r.json()["body"]["blocks"][0]["amplitude_nm"] == 4.0
    # lock it (as a trial does), then edit: version 2, version 1 unchanged
    with api.services.db.writer() as s:
        row = s.get(Protocol, p["id"])
        assert row is not None
        row.locked = True
        s.commit()
    edit["blocks"][0]["amplitude_nm"] = 5.0
    r = api.client.put(f"/api/v1/protocols/{p['id']}", json=edit, headers=h)
    assert r.status_code == 201, r.text
    new = r.json()
    assert new["id"] != p["id"] and new["version"] == 2 and not new["locked"]
    old = api.client.get(f"/api/v1/protocols/{p['id']}", headers=h).json()
    assert old["body"]["blocks"][0]["amplitude_nm"] == 4.0 and old["locked"]
    latest = api.client.get("/api/v1/protocols?latest=true&name=elbow%20prbs", headers=h).json()[
        "data"
    ]
    assert [x["version"] for x in latest] == [2]
    # a bad edit changes nothing
    edit["blocks"][0]["amplitude_nm"] = -1.0
    r = api.client.put(f"/api/v1/protocols/{new['id']}", json=edit, headers=h)
    assert r.status_code == 422
    again = api.client.get(f"/api/v1/protocols/{new['id']}", headers=h).json()
    assert again["body"]["blocks"][0]["amplitude_nm"] == 5.0
    actions = api.audit_actions()
    assert "protocol.update" in actions and "protocol.new_version" in actions


def test_the_name_of_a_version_cannot_change(api: Api) -> None:
    p = _post(api, PRBS).json()
    r = api.client.put(
        f"/api/v1/protocols/{p['id']}",
        json=PRBS | {"name": "other"},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 422 and "same name" in r.json()["detail"][0]["msg"]


def test_viewers_read_protocols_but_cannot_write_them(api: Api) -> None:
    assert _post(api, PRBS, role="viewer").status_code == 403
    assert api.client.get("/api/v1/protocols", headers=api.as_role("viewer")).status_code == 200


def test_the_builtin_library_is_stored_and_locked(api: Api) -> None:
    r = api.client.get("/api/v1/protocols?latest=true&limit=200", headers=api.as_role("viewer"))
    stored = {p["name"]: p for p in r.json()["data"] if p["builtin"]}
    assert set(stored) == {p.name for p in builtin_protocols().values()}
    for p in stored.values():
        assert p["locked"] and p["description"] and 0 < p["duration_s"] <= 300


def test_validation_against_a_patients_fitted_limits(api: Api) -> None:
    h = api.as_role("operator")
    assert api.client.post("/api/v1/protocols/validate", json=STRETCH, headers=h).status_code == 200
    # a patient whose elbow extends to 2 deg and flexes to only 95 deg: 80 + 20 > 95 - 5 margin
    rom = [
        {"min_deg": -5, "max_deg": 100},
        {"min_deg": -25, "max_deg": 85},
        {"min_deg": -50, "max_deg": 55},
        {"min_deg": 2, "max_deg": 95},
    ]
    s = _session_with_fit(api, passive_rom_deg=rom)
    r = api.client.post(f"/api/v1/protocols/validate?session_id={s['id']}", json=STRETCH, headers=h)
    assert r.status_code == 422, r.text
    d = {x["field"]: x for x in r.json()["detail"]}["body.blocks.0.amplitude_deg"]
    assert d["input"] == 20.0 and "deg" in d["ctx"]["allowed"] and "q4" in d["ctx"]["allowed"]
    # a session without a fit cannot be validated against
    bare = api.session()
    r = api.client.post(
        f"/api/v1/protocols/validate?session_id={bare['id']}", json=STRETCH, headers=h
    )
    assert r.status_code == 409 and "no fit" in r.json()["detail"]


def test_a_dry_run_predicts_peaks_per_joint_and_where_it_would_trip(api: Api) -> None:
    h = api.as_role("operator")
    s = _session_with_fit(api)
    safe = _post(api, PRBS).json()
    r = api.client.post(
        f"/api/v1/protocols/{safe['id']}/dry-run", json={"session_id": s["id"]}, headers=h
    )
    assert r.status_code == 200, r.text
    rep = r.json()
    assert rep["completed"] and not rep["would_trip"] and rep["trip"] is None
    joints = {j["joint"]: j for j in rep["joints"]}
    assert set(joints) == {"q1", "q2", "q3", "q4"}
    assert 2.0 < joints["q4"]["peak_torque_nm"] < joints["q4"]["torque_limit_nm"]
    assert rep["simulated_s"] == pytest.approx(safe["duration_s"], abs=2e-3)
    # a PRBS on the shoulder on top of the arm's weight reaches the 20 N m limit
    heavy = copy.deepcopy(PRBS)
    heavy["name"] = "shoulder prbs"
    heavy["blocks"][0] |= {"joints": ["q2"], "amplitude_nm": 15.0}
    p = _post(api, heavy).json()
    r = api.client.post(
        f"/api/v1/protocols/{p['id']}/dry-run", json={"session_id": s["id"]}, headers=h
    )
    rep = r.json()
    assert r.status_code == 200 and rep["would_trip"] and not rep["completed"]
    assert rep["trip"]["fault"] == "TORQUE_LIMIT"
    assert 0 < rep["trip"]["time_s"] < p["duration_s"]
    assert rep["trip"]["block"] is not None or rep["trip"]["time_s"] < 0.5


def test_a_dry_run_needs_a_fit(api: Api) -> None:
    p = _post(api, PRBS).json()
    s = api.session()
    r = api.client.post(
        f"/api/v1/protocols/{p['id']}/dry-run",
        json={"session_id": s["id"]},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 409 and "no fit" in r.json()["detail"]


def test_booleans_are_not_numbers_and_validate_is_not_a_protocol_id(api: Api) -> None:
    before = _count(api)
    r = _post(api, PRBS | {"seed": False})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "body.seed"
    bad = copy.deepcopy(PRBS)
    bad["blocks"][0]["periods"] = True
    assert _post(api, bad).status_code == 422
    assert _count(api) == before
    h = api.as_role("operator")
    assert api.client.put("/api/v1/protocols/validate", json=PRBS, headers=h).status_code == 405
    assert api.client.get("/api/v1/protocols/validate", headers=h).status_code == 405
