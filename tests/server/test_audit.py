"""The audit trail: every change is recorded, and verify names changed, removed and inserted
rows (an attacker with database access is simulated by dropping the append-only trigger)."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import text

from server.cli import main as cli_main
from server.db.engine import Database
from server.db.models import AuditEntry
from server.domain import audit
from tests.server.conftest import FIT, Api, make_settings

KEY = b"k" * 32


def _chain(db: Database, n: int) -> None:
    with db.writer() as s:
        for i in range(1, n + 1):
            audit.append(
                session=s,
                key=KEY,
                user=None,
                action=f"test.{i}",
                target_type="test",
                target_id=str(i),
                before={"i": i - 1},
                after={"i": i},
            )
        s.commit()


def _tamper(db: Database, *sql: str, **params: object) -> None:
    """Change the table as someone with write access to the database file would."""
    with db.engine.begin() as c:
        if db.dialect == "sqlite":
            c.execute(text("DROP TRIGGER audit_log_no_update"))
            c.execute(text("DROP TRIGGER audit_log_no_delete"))
        else:
            c.execute(text("ALTER TABLE audit_log DISABLE TRIGGER audit_log_append_only"))
        for stmt in sql:
            c.execute(text(stmt), params)


def _verify(db: Database) -> audit.VerifyReport:
    with db.reader() as s:
        return audit.verify(session=s, key=KEY)


@pytest.fixture
def db(db_url: str) -> Database:
    database = Database.open(db_url)
    yield database  # type: ignore[misc]
    database.close()


def test_an_untouched_chain_verifies(db: Database) -> None:
    _chain(db, 5)
    report = _verify(db)
    assert report.ok and report.rows == 5 and report.head_seq == 5


def test_a_changed_row_is_named(db: Database) -> None:
    _chain(db, 6)
    _tamper(db, "UPDATE audit_log SET after_json = :a WHERE seq = 3", a='{"i":99}')
    report = _verify(db)
    assert [(p.seq, p.kind) for p in report.problems] == [(3, "changed")]
    assert "seq 3" in report.problems[0].message


def test_a_removed_row_is_named(db: Database) -> None:
    _chain(db, 6)
    _tamper(db, "DELETE FROM audit_log WHERE seq = 4")
    report = _verify(db)
    assert [(p.seq, p.kind) for p in report.problems] == [(4, "removed")]


def test_removing_the_newest_rows_is_seen_against_the_head(db: Database) -> None:
    _chain(db, 6)
    _tamper(db, "DELETE FROM audit_log WHERE seq >= 5")
    report = _verify(db)
    assert [(p.seq, p.kind) for p in report.problems] == [(5, "removed")]


def test_an_inserted_row_is_named(db: Database) -> None:
    _chain(db, 4)
    # Make room at seq 3 and put a forged row there (copying the predecessor's hash link).
    with db.reader() as s:
        prev = s.get(AuditEntry, 2)
        assert prev is not None
        prev_hash = prev.row_hash
    _tamper(
        db,
        "UPDATE audit_log SET seq = seq + 100 WHERE seq >= 3",
        "UPDATE audit_log SET seq = seq - 99 WHERE seq >= 103",
        "INSERT INTO audit_log (seq, ts, action, target_type, prev_hash, row_hash) "
        "VALUES (3, '2026-01-01T00:00:00+00:00', 'patient.delete', 'patient', :p, :h)",
        "UPDATE audit_head SET last_seq = 5 WHERE id = 1",
        p=prev_hash,
        h="f" * 64,
    )
    report = _verify(db)
    assert [(p.seq, p.kind) for p in report.problems] == [(3, "inserted")]


def test_cli_verify_exits_1_and_names_the_row(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("LIMPACT_DATABASE_URL", raising=False)
    data = tmp_path / "data"
    settings = make_settings(data)
    from server.app import build_services

    services = build_services(settings, monitor=False)
    with services.db.reader() as s:  # the built-in protocols are audited at the first start
        base = int(s.execute(text("SELECT last_seq FROM audit_head")).scalar_one())
    with services.db.writer() as s:
        for i in range(3):
            audit.append(
                session=s, key=services.audit_key, user=None, action=f"x.{i}", target_type="t"
            )
        s.commit()
    assert cli_main(["audit", "verify", "--data-dir", str(data)]) == 0
    assert f"audit trail ok: {base + 3} rows" in capsys.readouterr().out
    _tamper(services.db, f"UPDATE audit_log SET reason = 'edited' WHERE seq = {base + 2}")
    services.db.close()
    assert cli_main(["audit", "verify", "--data-dir", str(data)]) == 1
    out = capsys.readouterr().out
    assert f"audit changed: row seq {base + 2}" in out and "BROKEN" in out


def test_changes_through_the_api_are_audited_with_before_and_after(api: Api) -> None:
    p = api.patient()
    admin = api.as_role("admin")
    r = api.client.patch(
        f"/api/v1/patients/{p['id']}", json={"fugl_meyer_ue": 40}, headers=api.as_role("clinician")
    )
    assert r.status_code == 200
    r = api.client.get(f"/api/v1/audit?action=patient.update&target_id={p['id']}", headers=admin)
    entries = r.json()["data"]
    assert len(entries) == 1
    assert (
        entries[0]["before"]["fugl_meyer_ue"] is None and entries[0]["after"]["fugl_meyer_ue"] == 40
    )
    assert entries[0]["username"].startswith("clinician-")
    s = api.session(p["id"])
    api.client.post(f"/api/v1/sessions/{s['id']}/fit", json=FIT, headers=api.as_role("operator"))
    prefixed = api.client.get("/api/v1/audit?action=patient.", headers=admin).json()
    assert {e["action"] for e in prefixed["data"]} == {"patient.create", "patient.update"}
    assert {"session.create", "fit.record"} <= set(api.audit_actions())
    assert api.client.get("/api/v1/audit/verify", headers=admin).json()["ok"] is True


def test_audit_is_for_clinicians_and_admins(api: Api) -> None:
    for role, code in (("viewer", 403), ("operator", 403), ("clinician", 200), ("admin", 200)):
        assert api.client.get("/api/v1/audit", headers=api.as_role(role)).status_code == code
