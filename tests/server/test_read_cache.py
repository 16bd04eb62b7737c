"""The read cache: light reads answered again from what was kept, until anything is committed
to the database, by this process or another one (server/db/read_cache.py, server/api/routing.py).
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from sqlalchemy import create_engine
from sqlalchemy import orm as sqlalchemy_orm

from server.api import routing
from server.api.deps import _api_routes
from server.api.main import API_PREFIX, api_routers
from server.crud import patients as patients_crud
from server.crud import sessions as sessions_crud
from server.db.engine import READ_CACHE, Database
from server.db.models import User
from server.db.read_cache import DataVersion, ReadCache, data_version_of, weight_of
from tests.server.conftest import FIT, Api


class _Version:
    """A data version a test moves by hand."""

    def __init__(self) -> None:
        self.value = 1

    def __call__(self) -> int:
        return self.value


def test_a_kept_result_is_answered_until_the_version_moves() -> None:
    version = _Version()
    cache = ReadCache(version, max_rows=100)
    computed: list[str] = []

    def compute(tag: str) -> Any:
        def run() -> str:
            computed.append(tag)
            return f"{tag}@{version.value}"

        return run

    assert cache.get_or_compute("a", compute("a")) == "a@1"
    assert cache.get_or_compute("a", compute("a")) == "a@1"
    assert cache.get_or_compute("b", compute("b")) == "b@1"
    assert computed == ["a", "b"] and (cache.hits, cache.misses) == (1, 2)
    version.value = 2  # somebody committed
    assert cache.get_or_compute("a", compute("a")) == "a@2"
    assert computed == ["a", "b", "a"] and len(cache) == 1


def test_a_failed_read_is_not_kept_nor_a_read_that_a_commit_overtook() -> None:
    version = _Version()
    cache = ReadCache(version, max_rows=100)

    def fails() -> None:
        raise LookupError("no such patient")

    with pytest.raises(LookupError):
        cache.get_or_compute("a", fails)
    assert len(cache) == 0

    def overtaken() -> str:
        # A commit lands while the read runs, and another read sees it first.
        version.value = 2
        assert cache.get_or_compute("b", lambda: "b@2") == "b@2"
        return "a@1 or newer"

    assert cache.get_or_compute("a", overtaken) == "a@1 or newer"
    assert len(cache) == 1  # only b: a was read under version 1, which is gone
    assert cache.get_or_compute("a", lambda: "a@2") == "a@2"


def test_a_result_is_not_kept_when_its_key_moved_while_it_was_built() -> None:
    cache = ReadCache(_Version(), max_rows=100)
    assert cache.get_or_compute("a", lambda: "built", key_after=lambda: "b") == "built"
    assert len(cache) == 0
    assert cache.get_or_compute("a", lambda: "built", key_after=lambda: "a") == "built"
    assert cache.get_or_compute("a", lambda: pytest.fail("kept")) == "built"


def test_the_cache_keeps_at_most_its_rows_and_drops_the_least_recently_used() -> None:
    cache = ReadCache(_Version(), max_rows=10)
    page = SimpleNamespace(data=list(range(4)))  # weighs 5
    assert weight_of(page) == 5 and weight_of("one object") == 1
    cache.get_or_compute("p1", lambda: page)
    cache.get_or_compute("p2", lambda: page)
    assert cache.rows == 10
    cache.get_or_compute("p1", lambda: pytest.fail("p1 is kept"))  # p1 is now the newest used
    cache.get_or_compute("one", lambda: "x")  # 11 rows: p2, the least recently used, goes
    assert cache.rows == 6 and len(cache) == 2
    assert cache.get_or_compute("p2", lambda: "again") == "again"
    too_big = SimpleNamespace(data=list(range(10)))
    assert cache.get_or_compute("big", lambda: too_big) is too_big
    assert cache.get_or_compute("big", lambda: "computed again") == "computed again"
    with pytest.raises(ValueError, match="max_rows -1 is negative; allowed: 0 or more"):
        ReadCache(_Version(), max_rows=-1)


def _write_in_another_process(path: Path, sql: str, *params: Any) -> None:
    code = (
        "import sqlite3, sys\n"
        "c = sqlite3.connect(sys.argv[1])\n"
        "c.execute(sys.argv[2], sys.argv[3:])\n"
        "c.commit()\n"
    )
    subprocess.run([sys.executable, "-c", code, str(path), sql, *map(str, params)], check=True)


def test_sqlite_data_version_moves_at_each_commit_of_another_connection_or_process(
    tmp_path: Path,
) -> None:
    path = tmp_path / "x.db"
    writer = sqlite3.connect(path, isolation_level=None)
    writer.execute("PRAGMA journal_mode=WAL")
    writer.execute("CREATE TABLE t (x INTEGER)")
    engine = create_engine(f"sqlite:///{path}")
    version = data_version_of(engine)
    assert isinstance(version, DataVersion)
    v0 = version()
    assert version() == v0  # nothing committed
    writer.execute("BEGIN")
    writer.execute("INSERT INTO t VALUES (1)")
    assert version() == v0  # not committed yet
    writer.execute("ROLLBACK")
    assert version() == v0
    writer.execute("INSERT INTO t VALUES (2)")
    v1 = version()
    assert v1 != v0
    _write_in_another_process(path, "INSERT INTO t VALUES (?)", 3)
    assert version() not in (v0, v1)
    version.close()
    writer.close()
    engine.dispose()


def test_no_cache_on_postgresql_in_memory_sqlite_or_with_no_rows(
    db_url: str, tmp_path: Path
) -> None:
    db = Database.open(db_url)
    try:
        sqlite = db.dialect == "sqlite"
        assert (db.read_cache is not None) is sqlite
        with db.reader() as s:
            assert s.info.get(READ_CACHE) is db.read_cache
            assert (READ_CACHE in s.info) is sqlite
        with db.writer() as s:
            assert READ_CACHE not in s.info
    finally:
        db.close()
    assert data_version_of(create_engine("sqlite://")) is None
    assert data_version_of(create_engine("sqlite:///:memory:")) is None
    off = Database.open(f"sqlite:///{tmp_path / 'off.db'}", read_cache_rows=0)
    assert off.read_cache is None
    off.close()


def test_a_cache_key_holds_the_arguments_and_the_caller_and_nothing_it_cannot_compare() -> None:
    def read(**_: Any) -> None:
        return None

    session = sqlalchemy_orm.Session()
    alice = User(id="u1", username="alice", role="viewer")
    pid = uuid.uuid4()
    key = routing.cache_key(read, {"session": session, "_": alice, "patient_id": pid, "limit": 5})
    assert key is not None
    assert key == routing.cache_key(
        read, {"session": sqlalchemy_orm.Session(), "_": alice, "patient_id": pid, "limit": 5}
    )
    others = [
        {"session": session, "_": alice, "patient_id": uuid.uuid4(), "limit": 5},
        {"session": session, "_": alice, "patient_id": pid, "limit": 6},
        {"session": session, "_": alice, "patient_id": str(pid), "limit": 5},
        {"session": session, "_": User(id="u2", role="viewer"), "patient_id": pid, "limit": 5},
        {"session": session, "_": User(id="u1", role="admin"), "patient_id": pid, "limit": 5},
    ]
    assert all(routing.cache_key(read, kw) not in (None, key) for kw in others)
    assert routing.cache_key(read, {"session": session, "thing": object()}) is None
    services = SimpleNamespace()  # not AppServices: cannot be compared, so no key
    assert routing.cache_key(read, {"session": session, "services": services}) is None


def _recorded(monkeypatch: pytest.MonkeyPatch, module: Any, name: str, calls: list[str]) -> None:
    real = getattr(module, name)

    def recorded(*args: Any, **kwargs: Any) -> Any:
        calls.append(name)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, recorded)


def test_a_repeated_read_comes_from_the_cache_and_any_commit_is_seen_at_once(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On SQLite the second read of a patient builds nothing; a change through the API, or
    written into the file by another process, is in the very next answer. On PostgreSQL every
    read is built."""
    sqlite = api.services.db.dialect == "sqlite"
    headers = api.as_role("clinician")
    p = api.patient(notes="first")
    url = f"/api/v1/patients/{p['id']}"
    calls: list[str] = []
    _recorded(monkeypatch, patients_crud, "get_patient", calls)
    first, second = api.client.get(url, headers=headers), api.client.get(url, headers=headers)
    assert first.status_code == second.status_code == 200
    assert first.json() == second.json() == p
    assert len(calls) == (1 if sqlite else 2)
    r = api.client.patch(url, json={"notes": "second"}, headers=headers)
    assert r.status_code == 200, r.text
    assert api.client.get(url, headers=headers).json()["notes"] == "second"
    if sqlite:
        path = Path(api.services.db.engine.url.database or "")
        _write_in_another_process(
            path, "UPDATE patients SET notes = ? WHERE id = ?", "third", p["id"]
        )
        assert api.client.get(url, headers=headers).json()["notes"] == "third"
    else:
        assert api.services.db.read_cache is None


def test_the_cache_sits_behind_the_login_and_the_role_checks(api: Api) -> None:
    clinician = api.as_role("clinician")
    viewer = api.as_role("viewer")
    assert api.client.get("/api/v1/audit?limit=5", headers=clinician).status_code == 200
    assert api.client.get("/api/v1/audit?limit=5", headers=clinician).status_code == 200
    r = api.client.get("/api/v1/audit?limit=5", headers=viewer)
    assert r.status_code == 403 and "clinician" in r.json()["detail"]
    r = api.client.get("/api/v1/audit?limit=5")
    assert r.status_code == 401
    r = api.client.post("/api/v1/auth/logout", headers=clinician)
    assert r.status_code == 204, r.text
    r = api.client.get("/api/v1/audit?limit=5", headers=clinician)
    assert r.status_code == 401, r.text


def test_readiness_from_the_cache_follows_the_controller(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A session's readiness reads the controller's state besides the database: a latched
    fault shows in the next answer although nothing was committed."""
    headers = api.as_role("operator")
    s = api.session()
    state = SimpleNamespace(attached=True, alive=True, latched_fault=False)
    monkeypatch.setattr(api.services, "monitor", SimpleNamespace(snapshot=lambda: state))
    url = f"/api/v1/sessions/{s['id']}/readiness"
    for _ in range(2):
        blocking = api.client.get(url, headers=headers).json()["blocking"]
        assert "controller fault latched" not in blocking
        assert "controller not connected" not in blocking
    state.latched_fault = True
    readiness = api.client.get(url, headers=headers).json()
    one = api.client.get(f"/api/v1/sessions/{s['id']}", headers=headers).json()["readiness"]
    page = api.client.get("/api/v1/sessions", headers=headers).json()["data"]
    listed = next(x for x in page if x["id"] == s["id"])["readiness"]
    for answer in (readiness, one, listed):
        assert "controller fault latched" in answer["blocking"]


def test_readiness_built_while_the_controller_changed_is_not_kept_for_the_old_state(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fault latches while a readiness is being built: that answer (which shows it) must not
    be kept under the state before, or it would be served once the fault is reset."""
    headers = api.as_role("operator")
    s = api.session()
    state = SimpleNamespace(attached=True, alive=True, latched_fault=False)
    monkeypatch.setattr(api.services, "monitor", SimpleNamespace(snapshot=lambda: state))
    real = sessions_crud.readiness

    def latching(**kwargs: Any) -> Any:
        state.latched_fault = True
        kwargs["controller"] = api.services.controller_view()
        return real(**kwargs)

    monkeypatch.setattr(sessions_crud, "readiness", latching)
    url = f"/api/v1/sessions/{s['id']}/readiness"
    assert "controller fault latched" in api.client.get(url, headers=headers).json()["blocking"]
    monkeypatch.setattr(sessions_crud, "readiness", real)
    state.latched_fault = False  # reset, with nothing committed
    assert "controller fault latched" not in api.client.get(url, headers=headers).json()["blocking"]


def _light_routes() -> set[str]:
    found: set[str] = set()
    for router in api_routers:
        for route in _api_routes(router.routes):
            if getattr(route.endpoint, "__limpact_light_read__", None) is not None:
                found.update(f"{m} {API_PREFIX}{route.path}" for m in route.methods or ())
    return found


def test_every_light_read_is_answered_from_the_cache_the_second_time(api: Api) -> None:
    """Each light read, asked twice with nothing committed in between, is built once on SQLite
    (and gives the same answer); the table of reads here covers every route marked light."""
    headers = api.as_role("clinician")
    s = api.session()
    sid = s["id"]
    assert api.client.post(f"/api/v1/sessions/{sid}/fit", json=FIT, headers=headers).is_success
    r = api.client.post(f"/api/v1/sessions/{sid}/checklists", json={"kind": "don"}, headers=headers)
    assert r.status_code == 201, r.text
    cl = r.json()["id"]
    reads = {
        "GET /api/v1/patients": "/api/v1/patients?limit=20",
        "GET /api/v1/patients/{patient_id}": f"/api/v1/patients/{s['patient_id']}",
        "GET /api/v1/sessions": "/api/v1/sessions?limit=10",
        "GET /api/v1/sessions/{session_id}": f"/api/v1/sessions/{sid}",
        "GET /api/v1/sessions/{session_id}/readiness": f"/api/v1/sessions/{sid}/readiness",
        "GET /api/v1/sessions/{session_id}/events": f"/api/v1/sessions/{sid}/events",
        "GET /api/v1/sessions/{session_id}/fit": f"/api/v1/sessions/{sid}/fit",
        "GET /api/v1/sessions/{session_id}/fits": f"/api/v1/sessions/{sid}/fits",
        "GET /api/v1/sessions/{session_id}/checklists": f"/api/v1/sessions/{sid}/checklists",
        "GET /api/v1/sessions/{session_id}/checklists/{checklist_id}": (
            f"/api/v1/sessions/{sid}/checklists/{cl}"
        ),
        "GET /api/v1/audit": "/api/v1/audit?limit=20",
    }
    light = {r for r in _light_routes() if not r.startswith("HEAD ")}
    assert set(reads) == light
    cache = api.services.db.read_cache
    for route, url in reads.items():
        before = (cache.hits, cache.misses) if cache is not None else (0, 0)
        one, two = api.client.get(url, headers=headers), api.client.get(url, headers=headers)
        assert one.status_code == two.status_code == 200, (route, one.text)
        assert one.json() == two.json(), route
        if cache is not None:
            assert (cache.hits - before[0], cache.misses - before[1]) == (1, 1), route
    assert (cache is not None) is (api.services.db.dialect == "sqlite")


def test_a_not_found_is_not_kept(api: Api) -> None:
    headers = api.as_role("operator")
    missing = f"/api/v1/sessions/{uuid.uuid4()}"
    for _ in range(2):
        r = api.client.get(missing, headers=headers)
        assert r.status_code == 404, r.text
    cache = api.services.db.read_cache
    if cache is not None:
        assert cache.hits == 0 and len(cache) == 0
