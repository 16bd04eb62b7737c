"""Patients: the record, search and paging, bad input (422 with field and range), conflicts,
and failed requests that leave nothing behind."""

from __future__ import annotations

import math

from sqlalchemy import func, select

from server.db.models import AuditEntry, ClinicalSession, Patient
from tests.server.conftest import PATIENT, Api


def _count(api: Api, model: type) -> int:
    with api.services.db.reader() as s:
        return int(s.execute(select(func.count()).select_from(model)).scalar_one())


def test_a_patient_round_trips_with_rom_in_degrees_and_radians_inside(api: Api) -> None:
    p = api.patient(
        code="LMP-0042", diagnosis_date="2025-03-14", fugl_meyer_ue=38, modified_ashworth="1+"
    )
    got = api.client.get(f"/api/v1/patients/{p['id']}", headers=api.as_role("viewer")).json()
    assert (
        got["code"] == "LMP-0042"
        and got["fugl_meyer_ue"] == 38
        and got["modified_ashworth"] == "1+"
    )
    assert got["passive_rom_deg"] == [
        {"min_deg": r["min_deg"], "max_deg": r["max_deg"]} for r in PATIENT["passive_rom_deg"]
    ]
    with api.services.db.reader() as s:
        row = s.get(Patient, p["id"])
        assert row is not None
        assert math.isclose(row.passive_rom_rad[3][1], math.radians(130))


def test_search_and_paging(api: Api) -> None:
    for i in range(7):
        api.patient(
            code=f"SRCH-{i:02d}", diagnosis="haemorrhagic stroke" if i % 2 else "ischaemic stroke"
        )
    api.patient(code="OTHER-1")
    v = api.as_role("viewer")
    page = api.client.get("/api/v1/patients?q=srch&skip=2&limit=3", headers=v).json()
    assert page["count"] == 7 and [p["code"] for p in page["data"]] == [
        "SRCH-02",
        "SRCH-03",
        "SRCH-04",
    ]
    haem = api.client.get("/api/v1/patients?q=HAEMORRHAGIC", headers=v).json()
    assert haem["count"] == 3
    assert api.client.get("/api/v1/patients?q=%25", headers=v).json()["count"] == 0  # % is literal


def test_bad_input_is_422_naming_the_field_and_the_range(api: Api) -> None:
    c = api.as_role("clinician")
    cases = [
        ({"body_mass_kg": 500}, "body_mass_kg", {"le": 200.0}),
        ({"birth_year": 1800}, "birth_year", {"ge": 1900}),
        ({"fugl_meyer_ue": 67}, "fugl_meyer_ue", {"le": 66}),
        ({"sex": "x"}, "sex", None),
        ({"code": "a"}, "code", None),
    ]
    for change, field, ctx in cases:
        r = api.client.post("/api/v1/patients", json={**PATIENT, **change}, headers=c)
        assert r.status_code == 422, change
        detail = r.json()["detail"][0]
        assert detail["loc"] == ["body", field] and detail["field"] == f"body.{field}"
        if ctx is not None:
            assert detail["ctx"] == ctx
    rom = [dict(r) for r in PATIENT["passive_rom_deg"]]
    rom[1] = {"min_deg": 50, "max_deg": 10}
    r = api.client.post("/api/v1/patients", json={**PATIENT, "passive_rom_deg": rom}, headers=c)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:3] == [
        "body",
        "passive_rom_deg",
        1,
    ]
    assert "min_deg" in r.json()["detail"][0]["msg"]
    assert (
        api.client.post(
            "/api/v1/patients",
            content=b"{not json",
            headers={**c, "content-type": "application/json"},
        ).status_code
        == 422
    )
    assert _count(api, Patient) == 0


CODE_WORDS = (
    "3-32 characters: letters A-Z or a-z, digits, '.', '_' or '-', starting with a letter or digit"
)


def test_a_bad_code_is_said_in_words_and_nothing_is_stored(api: Api) -> None:
    """A code its pattern refuses: the 422 says what is allowed in words, not pydantic's
    "String should match pattern '^...$'", and echoes the code given; nothing is written."""
    c = api.as_role("clinician")
    p = api.patient(code="abc")  # 3 characters, the fewest
    rows = _count(api, AuditEntry)
    for code in ("a", "ab", "a b", "-abc", "_abc", "Müller", "LMP/0042", "x" * 33):
        r = api.client.post("/api/v1/patients", json={**PATIENT, "code": code}, headers=c)
        assert r.status_code == 422, code
        (item,) = r.json()["detail"]
        assert (item["field"], item["type"]) == ("body.code", "string_pattern_mismatch")
        assert item["input"] == code  # the value given is named (the console shows it: “a b”:)
        assert item["msg"] == f"not valid; allowed: {CODE_WORDS}", item
        assert "should match pattern" not in r.text and "A-Za-z0-9" not in item["msg"]
        r = api.client.patch(f"/api/v1/patients/{p['id']}", json={"code": code}, headers=c)
        assert r.status_code == 422 and r.json()["detail"][0]["msg"].endswith(CODE_WORDS), code
    assert _count(api, Patient) == 1 and _count(api, AuditEntry) == rows
    assert api.client.get(f"/api/v1/patients/{p['id']}", headers=c).json()["code"] == "abc"
    assert api.patient(code="x" * 32)["code"] == "x" * 32  # 32 characters, the most


def test_updates_keep_unset_fields_and_refuse_null_for_required_ones(api: Api) -> None:
    p = api.patient()
    c = api.as_role("clinician")
    r = api.client.patch(
        f"/api/v1/patients/{p['id']}", json={"notes": "seen", "diagnosis": None}, headers=c
    )
    assert r.status_code == 200 and r.json()["notes"] == "seen" and r.json()["diagnosis"] is None
    assert r.json()["body_mass_kg"] == p["body_mass_kg"]
    r = api.client.patch(f"/api/v1/patients/{p['id']}", json={"body_mass_kg": None}, headers=c)
    assert r.status_code == 422 and "body_mass_kg may not be null" in r.json()["detail"][0]["msg"]


def test_conflicts_are_409_and_leave_nothing_half_written(api: Api) -> None:
    c = api.as_role("clinician")
    p = api.patient(code="DUP-1")
    audit_rows = _count(api, AuditEntry)
    r = api.client.post("/api/v1/patients", json={**PATIENT, "code": "dup-1"}, headers=c)
    assert r.status_code == 409 and "already in use" in r.json()["detail"]
    s = api.session(p["id"])
    assert s["patient_code"] == "DUP-1"
    r = api.client.delete(f"/api/v1/patients/{p['id']}", headers=c)
    assert r.status_code == 409 and "1 session" in r.json()["detail"]
    # A session for a patient that does not exist: refused, and no session or audit row written.
    rows, sessions = _count(api, AuditEntry), _count(api, ClinicalSession)
    r = api.client.post(
        "/api/v1/sessions",
        json={"patient_id": "00000000-0000-4000-8000-000000000000"},
        headers=api.as_role("operator"),
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "patient_id"]
    assert (_count(api, AuditEntry), _count(api, ClinicalSession)) == (rows, sessions)
    assert rows > audit_rows


def test_delete_is_audited_with_the_record(api: Api) -> None:
    p = api.patient(code="DEL-1")
    r = api.client.delete(
        f"/api/v1/patients/{p['id']}?reason=entered%20twice", headers=api.as_role("clinician")
    )
    assert r.status_code == 204
    assert (
        api.client.get(f"/api/v1/patients/{p['id']}", headers=api.as_role("viewer")).status_code
        == 404
    )
    e = api.client.get("/api/v1/audit?action=patient.delete", headers=api.as_role("admin")).json()[
        "data"
    ][0]
    assert e["before"]["code"] == "DEL-1" and e["reason"] == "entered twice" and e["after"] is None
