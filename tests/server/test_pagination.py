"""Keyset pagination of the patient search, the session list, a session's trials and the audit
listing: a cursor walk returns every row once and in order, rows inserted during the walk do
not shift it, a bad cursor is a 422 naming it, and the page size is capped. Both backends."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from server.core.cursor import encode_cursor
from server.db.models import Protocol, Trial
from tests.server.conftest import Api


def _walk(api: Api, path: str, limit: int, *, during: Any = None) -> list[dict[str, Any]]:
    """Every row of ``path`` through its cursors; ``during(page_no)`` runs between pages."""
    v = api.as_role("admin")
    rows: list[dict[str, Any]] = []
    cursor: str | None = None
    sep = "&" if "?" in path else "?"
    for page_no in range(1000):
        url = f"{path}{sep}limit={limit}" + (f"&cursor={cursor}" if cursor else "")
        r = api.client.get(url, headers=v)
        assert r.status_code == 200, r.text
        body = r.json()
        assert len(body["data"]) <= limit
        if "/trials" not in path:  # a cursor page does not count again; the first page does
            assert (body["count"] == -1) == (cursor is not None), body["count"]
        rows += body["data"]
        cursor = body["next_cursor"]
        if cursor is None:
            return rows
        if during is not None:
            during(page_no)
    raise AssertionError("the walk did not end")


def test_patient_search_walk_is_every_row_once_in_order_under_inserts(api: Api) -> None:
    for i in range(11):
        api.patient(code=f"KS-{i:03d}")
    api.patient(code="OTHER-1")
    added: list[str] = []

    def insert(page_no: int) -> None:
        # one behind the walk (never seen) and one ahead of it (seen, in its place)
        for code in (f"KS-{page_no:03d}a", f"KS-ZZZ-{page_no}"):
            api.patient(code=code)
            added.append(code)

    codes = [p["code"] for p in _walk(api, "/api/v1/patients?q=ks-", 4, during=insert)]
    assert codes == sorted(codes) and len(codes) == len(set(codes))
    assert [c for c in codes if len(c) == 6] == [f"KS-{i:03d}" for i in range(11)]
    ahead = [c for c in added if c.startswith("KS-ZZZ")]
    assert set(ahead) <= set(codes)  # inserted after the cursor: seen
    assert not {c for c in added if c.endswith("a")} & set(codes)  # behind it: never


def test_session_list_walk_is_newest_first_once_under_inserts(api: Api) -> None:
    pid = api.patient()["id"]
    made = [api.session(pid)["id"] for _ in range(7)]
    v = api.as_role("viewer")
    offset = api.client.get(f"/api/v1/sessions?patient_id={pid}&limit=200", headers=v).json()
    rows = _walk(api, f"/api/v1/sessions?patient_id={pid}", 3, during=lambda _n: api.session(pid))
    ids = [s["id"] for s in rows]
    assert ids == [s["id"] for s in offset["data"]]  # same order as the offset list
    assert sorted(ids) == sorted(made)  # the sessions opened during the walk are newer
    stamps = [(s["created_at"], s["id"]) for s in rows]
    assert stamps == sorted(stamps, reverse=True)


def test_trial_list_walk_is_every_run_once_oldest_first(api: Api) -> None:
    sess = api.session()
    with api.services.db.writer() as s:
        protocol = s.execute(select(Protocol).limit(1)).scalar_one()
        user = api.users["operator"]
        for run in (1, 2, 3, 4, 5):
            s.add(
                Trial(
                    session_id=sess["id"],
                    protocol_id=protocol.id,
                    run=run,
                    status="completed",
                    started_by=user.id,
                    mode="torque",
                    limits={},
                    n_samples=10,
                    recording_path="",
                )
            )
        s.commit()
    runs = [t["run"] for t in _walk(api, f"/api/v1/sessions/{sess['id']}/trials", 2)]
    assert runs == [1, 2, 3, 4, 5]


def test_audit_walk_is_every_seq_once_newest_first_under_appends(api: Api) -> None:
    for _ in range(6):
        api.patient()
    v = api.as_role("admin")
    head = api.client.get("/api/v1/audit?limit=1", headers=v).json()["data"][0]["seq"]
    rows = _walk(api, "/api/v1/audit", 7, during=lambda _n: api.patient())
    seqs = [r["seq"] for r in rows]
    assert seqs == list(range(head, 0, -1))  # every row up to the first page's head, once
    creates = _walk(api, "/api/v1/audit?action=patient.create", 2)
    assert [r["action"] for r in creates] == ["patient.create"] * len(creates)
    assert len(creates) >= 6 and [r["seq"] for r in creates] == sorted(
        (r["seq"] for r in creates), reverse=True
    )


def test_a_bad_cursor_is_422_naming_it(api: Api) -> None:
    v = api.as_role("admin")
    sess = api.session()
    wrong_list = encode_cursor("patients", "P-1")
    for path in (
        "/api/v1/patients",
        "/api/v1/sessions",
        f"/api/v1/sessions/{sess['id']}/trials",
        "/api/v1/audit",
    ):
        for bad in ("not*a*cursor", wrong_list if "patients" not in path else "WzFd"):
            r = api.client.get(f"{path}?cursor={bad}", headers=v)
            assert r.status_code == 422, (path, r.text)
            detail = r.json()["detail"][0]
            assert detail["loc"] == ["query", "cursor"] and bad in detail["msg"], detail
        r = api.client.get(f"{path}?cursor={wrong_list}&skip=3", headers=v)
        assert r.status_code == 422 and "skip 3" in r.text, r.text


def test_the_page_size_is_capped(api: Api) -> None:
    v = api.as_role("admin")
    for path, cap in (("/api/v1/patients", 200), ("/api/v1/sessions", 200), ("/api/v1/audit", 500)):
        assert api.client.get(f"{path}?limit={cap}", headers=v).status_code == 200
        r = api.client.get(f"{path}?limit={cap + 1}", headers=v)
        assert r.status_code == 422 and str(cap) in r.text, r.text
