"""What a read costs the server: one worker-thread hop per request, none for a light read on
SQLite, and the sessions' views in a number of queries that does not grow with the number of
sessions."""

from __future__ import annotations

import asyncio
import inspect
import re
import threading
import uuid
from typing import Any

import pytest
from fastapi import Depends, FastAPI, HTTPException
from fastapi.testclient import TestClient
from pydantic import BaseModel
from sqlalchemy import event
from sqlalchemy import orm as sqlalchemy_orm

from server.api import routing
from server.api.deps import _api_routes
from server.api.main import api_routers
from server.crud import patients as patients_crud
from server.crud import sessions as sessions_crud
from server.db.engine import READS_NEVER_WAIT
from tests.server.conftest import FIT, PATIENT, Api


class _Out(BaseModel):
    thread: int


def _counted(monkeypatch: pytest.MonkeyPatch, module: Any, calls: list[str], name: str) -> None:
    real = module.run_in_threadpool

    async def counted(func: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(name)
        return await real(func, *args, **kwargs)

    monkeypatch.setattr(module, "run_in_threadpool", counted)


def test_a_plain_endpoint_takes_one_worker_hop_and_its_response_is_checked_on_the_loop(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import fastapi.routing

    loop_thread: list[int] = []

    async def on_loop() -> None:
        loop_thread.append(threading.get_ident())

    router = routing.api_router()

    @router.get("/work", response_model=_Out)
    def work(_: None = Depends(on_loop)) -> _Out:
        return _Out(thread=threading.get_ident())

    @router.get("/refuse")
    def refuse() -> None:
        raise HTTPException(status_code=409, detail="not now")

    app = FastAPI()
    app.include_router(router)
    calls: list[str] = []
    _counted(monkeypatch, routing, calls, "ours")
    _counted(monkeypatch, fastapi.routing, calls, "fastapi's")
    with TestClient(app) as client:
        r = client.get("/work")
        assert r.status_code == 200
        # The endpoint ran off the event loop, and FastAPI hopped to no thread of its own (with
        # a plain APIRouter it hops twice: the endpoint, then the response validation).
        assert r.json()["thread"] != loop_thread[0]
        assert calls == ["ours"]
        r = client.get("/refuse")
        assert r.status_code == 409 and r.json()["detail"] == "not now"


def test_every_api_route_is_a_worker_thread_route() -> None:
    routes = [r for router in api_routers for r in _api_routes(router.routes)]
    assert len(routes) > 40
    plain = 0
    for route in routes:
        assert isinstance(route, routing.WorkerThreadRoute), route.path
        assert inspect.iscoroutinefunction(route.endpoint), route.path
        plain += not inspect.iscoroutinefunction(inspect.unwrap(route.endpoint))
    assert plain > 30  # most endpoints are plain functions, run on a worker thread


def test_session_views_take_the_same_queries_for_one_session_as_for_many(api: Api) -> None:
    sessions = [api.session() for _ in range(5)]
    fit = api.client.post(
        f"/api/v1/sessions/{sessions[0]['id']}/fit", json=FIT, headers=api.as_role("operator")
    )
    assert fit.status_code == 201, fit.text
    statements: list[str] = []

    def count(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        if statement.lstrip().upper().startswith("SELECT"):
            statements.append(statement)

    event.listen(api.services.db.engine, "before_cursor_execute", count)
    try:
        with api.services.db.reader() as s:
            # the views of the stations as the routes see them (here: no monitor; every session
            # is at this server's own station, whose view takes no query)
            view = api.services.controller_views(s)
            rows, _ = sessions_crud.list_sessions(session=s, limit=1)
            statements.clear()
            one = sessions_crud.session_publics(session=s, rows=rows, controller=view)
            for_one = len(statements)
            rows, _ = sessions_crud.list_sessions(session=s, limit=50)
            statements.clear()
            many = sessions_crud.session_publics(session=s, rows=rows, controller=view)
            for_many = len(statements)
    finally:
        event.remove(api.services.db.engine, "before_cursor_execute", count)
    assert len(one) == 1 and len(many) == 5
    assert for_one == for_many == 2
    # ... and the views say what the single-session route says.
    headers = api.as_role("viewer")
    for view_of in many:
        r = api.client.get(f"/api/v1/sessions/{view_of.id}", headers=headers)
        assert r.json() == view_of.model_dump(mode="json")
    fitted = {v.id: v.readiness.fit_recorded for v in many}
    assert fitted == {s["id"]: s["id"] == sessions[0]["id"] for s in sessions}


def test_every_request_gives_its_database_connection_back(api: Api) -> None:
    """Sessions are closed by CloseSessionsMiddleware after the response: after reads, writes and
    refusals (404, 422, and a 409 from inside a write), no connection stays out and the write
    lock is free (a later write succeeds)."""
    headers = api.as_role("clinician")
    s = api.session()
    bad = str(uuid.uuid4())
    answers = [
        api.client.get(f"/api/v1/sessions/{s['id']}", headers=headers).status_code,
        api.client.get(f"/api/v1/sessions/{bad}", headers=headers).status_code,
        api.client.post("/api/v1/patients", json={"code": ""}, headers=headers).status_code,
        api.client.post(f"/api/v1/sessions/{s['id']}/close", json={}, headers=headers).status_code,
        api.client.post(
            f"/api/v1/sessions/{s['id']}/events", json={"text": "after"}, headers=headers
        ).status_code,
    ]
    # the 409 is raised inside the writer's transaction (SQLite's write lock already taken)
    assert answers == [200, 404, 422, 200, 409]
    assert api.services.db.engine.pool.checkedout() == 0
    p = api.client.post("/api/v1/patients", json={**PATIENT, "code": "AFTER-1"}, headers=headers)
    assert p.status_code == 201, p.text
    assert api.services.db.engine.pool.checkedout() == 0


def test_no_route_of_one_router_can_take_a_path_of_another() -> None:
    """The routers are included in the order of use (server/api/main.py); that is safe only if
    no path one router serves also matches a route of another with the same method."""
    from starlette.routing import compile_path

    table = []
    for index, router in enumerate(api_routers):
        for route in _api_routes(router.routes):
            regex, _, _ = compile_path(route.path)
            concrete = re.sub(r"\{[^}]+\}", "p1", route.path)
            table.append((index, route.path, route.methods, regex, concrete))
    assert len(table) > 40
    for index, path, methods, _, concrete in table:
        takers = [
            (other_path, other_index)
            for other_index, other_path, other_methods, other_regex, _ in table
            if other_index != index and methods & other_methods and other_regex.match(concrete)
        ]
        assert takers == [], f"{sorted(methods)} {path} would also match {takers}"


def _where(monkeypatch: pytest.MonkeyPatch, module: Any, name: str, seen: list[str]) -> None:
    """Record, for each call of ``module.name``, whether it ran on the event loop's thread."""
    real = getattr(module, name)

    def recorded(*args: Any, **kwargs: Any) -> Any:
        try:
            asyncio.get_running_loop()
            seen.append(f"{name}: loop")
        except RuntimeError:
            seen.append(f"{name}: worker")
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, recorded)


def test_a_light_read_runs_on_the_loop_on_sqlite_and_on_a_worker_thread_otherwise(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On SQLite (readers never wait) a light read runs on the event loop; a page larger than
    LOOP_PAGE_MAX rows, a write, and every read on PostgreSQL run on a worker thread."""
    sqlite = api.services.db.dialect == "sqlite"
    with api.services.db.reader() as s:
        assert s.info[READS_NEVER_WAIT] is sqlite
    with api.services.db.writer() as s:
        assert not s.info.get(READS_NEVER_WAIT)
    headers = api.as_role("clinician")
    p = api.patient()
    seen: list[str] = []
    for name in ("get_patient", "list_patients", "create_patient"):
        _where(monkeypatch, patients_crud, name, seen)
    big = routing.LOOP_PAGE_MAX + 1
    answers = [
        api.client.get(f"/api/v1/patients/{p['id']}", headers=headers),
        api.client.get("/api/v1/patients?limit=20", headers=headers),
        api.client.get(f"/api/v1/patients?limit={big}", headers=headers),
        api.client.post("/api/v1/patients", json={**PATIENT, "code": "W-1"}, headers=headers),
        api.client.get(f"/api/v1/patients/{uuid.uuid4()}", headers=headers),
    ]
    assert [r.status_code for r in answers] == [200, 200, 200, 201, 404]
    assert answers[0].json() == p
    assert [x["code"] for x in answers[2].json()["data"]] == [p["code"]]
    light = "loop" if sqlite else "worker"
    assert seen == [
        f"get_patient: {light}",
        f"list_patients: {light}",
        "list_patients: worker",
        "create_patient: worker",
        f"get_patient: {light}",  # the 404 is raised on the loop, and answered as ever
    ]
    assert api.services.db.engine.pool.checkedout() == 0


def test_runs_on_loop_needs_a_marked_endpoint_sessions_that_never_wait_and_a_small_page() -> None:
    class _Session(sqlalchemy_orm.Session):
        pass

    def read(**_: Any) -> None:
        return None

    quick = _Session(info={READS_NEVER_WAIT: True})
    slow = _Session(info={READS_NEVER_WAIT: False})
    assert not routing.runs_on_loop(read, {"session": quick})  # not marked
    light = routing.light_read(read)
    assert routing.runs_on_loop(light, {"session": quick})
    assert routing.runs_on_loop(light, {"session": quick, "limit": routing.LOOP_PAGE_MAX})
    assert not routing.runs_on_loop(light, {"session": quick, "limit": routing.LOOP_PAGE_MAX + 1})
    assert not routing.runs_on_loop(light, {"session": slow})
    assert not routing.runs_on_loop(light, {"a": quick, "b": slow})
    assert not routing.runs_on_loop(light, {"session": _Session()})  # unknown: a worker thread
    assert not routing.runs_on_loop(light, {"user": object()})  # no database session at all
