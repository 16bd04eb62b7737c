"""The session list's count comes from ``session_counts`` (kept by triggers, 0009): it stays
equal to a real count through creates, closes, deletes and a rolled-back create."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select

from server.crud.sessions import list_sessions
from server.db.engine import Database
from server.db.models import ClinicalSession, Patient, SessionCount, User


def _true_counts(db: Database) -> dict[str, int]:
    with db.reader() as s:
        rows = s.execute(
            select(ClinicalSession.status, func.count()).group_by(ClinicalSession.status)
        ).all()
    return {status: int(n) for status, n in rows}


def _kept(db: Database) -> dict[str, int]:
    with db.reader() as s:
        rows = s.execute(select(SessionCount.status, SessionCount.n)).all()
    return {status: int(n) for status, n in rows if n}


def _listed(db: Database, status: str | None) -> int:
    with db.reader() as s:
        return list_sessions(session=s, status=status, limit=1)[1]


@pytest.fixture
def db(db_url: str) -> Database:
    return Database.open(db_url)


def test_the_kept_counts_follow_every_change(db: Database) -> None:
    with db.writer() as s:
        p = Patient(code="CNT-1", birth_year=1960, sex="female", body_mass_kg=70.0,
                    height_m=1.7, affected_side="left")  # fmt: skip
        u = User(username="cnt-op", role="operator", password_hash="!")
        s.add_all([p, u])
        s.flush()
        sessions = [
            ClinicalSession(patient_id=p.id, operator_id=u.id, station="a") for _ in range(5)
        ]
        s.add_all(sessions)
        s.commit()
        ids = [c.id for c in sessions]
    before = _true_counts(db)
    assert _kept(db) == before and before.get("open", 0) >= 5
    with db.writer() as s:  # close two, delete one closed and one open
        for sid in ids[:2]:
            s.get_one(ClinicalSession, sid).status = "closed"
        s.flush()
        s.delete(s.get_one(ClinicalSession, ids[0]))
        s.delete(s.get_one(ClinicalSession, ids[4]))
        s.commit()
    with db.writer() as s:  # a create that is rolled back counts nothing
        s.add(ClinicalSession(patient_id=p.id, operator_id=u.id, station="a"))
        s.flush()
        s.rollback()
    after = _true_counts(db)
    assert after.get("open", 0) == before.get("open", 0) - 3
    assert after.get("closed", 0) == before.get("closed", 0) + 1
    assert _kept(db) == after
    assert _listed(db, None) == sum(after.values())
    assert _listed(db, "open") == after.get("open", 0)
    assert _listed(db, "closed") == after.get("closed", 0)
    db.close()
