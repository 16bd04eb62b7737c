"""The role x route matrix, walked from the OpenAPI document; docs/api-roles.md is current;
no object is reachable around the role checks by guessing its id or nesting it elsewhere."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

from server.roles_doc import ROLE_ORDER, operations, render
from tests.server.conftest import FIT, ROLES, Api

DOC = Path(__file__).resolve().parents[2] / "docs" / "api-roles.md"


def _example(openapi: dict[str, Any], op: dict[str, Any]) -> tuple[str | None, Any]:
    body = op.get("requestBody")
    if body is None:
        return None, None
    media, content = next(iter(body["content"].items()))
    schema = content["schema"]
    if "$ref" in schema:
        schema = openapi["components"]["schemas"][schema["$ref"].split("/")[-1]]
    return media, schema["examples"][0]


def _call(
    api: Api, openapi: dict[str, Any], method: str, path: str, headers: dict[str, str]
) -> int:
    op = openapi["paths"][path][method.lower()]
    url = path
    for param in op.get("parameters", []):
        if param["in"] == "path":
            value = "low_pressure" if param["name"] == "step_key" else str(uuid.uuid4())
            url = url.replace("{" + param["name"] + "}", value)
    query = {
        p["name"]: str(uuid.uuid4())
        for p in op.get("parameters", [])
        if p["in"] == "query" and p.get("required")
    }
    media, example = _example(openapi, op)
    kwargs: dict[str, Any] = {"headers": headers, "params": query}
    if media == "application/json":
        kwargs["json"] = example
    elif media is not None:
        kwargs["data"] = example
    return api.client.request(method, url, **kwargs).status_code


def test_every_request_body_has_an_example(api: Api) -> None:
    openapi = api.client.get("/openapi.json").json()
    bodies = 0
    for method, path, _, _ in operations(openapi):
        media, example = _example(openapi, openapi["paths"][path][method.lower()])
        if media is not None:
            bodies += 1
            assert example is not None, f"{method} {path} has no example"
    assert bodies >= 15


def test_the_role_matrix_holds_for_every_route(api: Api) -> None:
    openapi = api.client.get("/openapi.json").json()
    ops = operations(openapi)
    assert len(ops) >= 40
    users = {role: api.user(role) for role in ROLES}
    for method, path, required, _ in ops:
        assert required in ROLE_ORDER, f"{method} {path} declares no role"
        if required == "none":
            code = _call(api, openapi, method, path, {})
            assert code not in (403,), (method, path, code)
            continue
        assert _call(api, openapi, method, path, {}) == 401, (method, path)
        bad = {"Authorization": "Bearer " + "x" * 43}
        assert _call(api, openapi, method, path, bad) == 401, (method, path)
        for role in ROLES:
            code = _call(api, openapi, method, path, api.token(users[role]))
            if ROLE_ORDER.index(role) < ROLE_ORDER.index(required):
                assert code == 403, (method, path, role, code)
            else:
                assert code not in (401, 403), (method, path, role, code)
                assert code < 500, (method, path, role, code)


def test_docs_api_roles_is_generated_from_the_app(api: Api) -> None:
    assert DOC.read_text() == render(api.client.get("/openapi.json").json())


def test_health_needs_no_login(api: Api) -> None:
    r = api.client.get("/api/v1/health")
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_objects_are_not_reachable_through_another_session(api: Api) -> None:
    op = api.as_role("operator")
    a, b = api.session(), api.session()
    r = api.client.post(f"/api/v1/sessions/{a['id']}/checklists", json={"kind": "don"}, headers=op)
    checklist = r.json()["id"]
    # The checklist of session a is not found under session b, for reading or for writing.
    assert (
        api.client.get(f"/api/v1/sessions/{b['id']}/checklists/{checklist}", headers=op).status_code
        == 404
    )
    url = f"/api/v1/sessions/{b['id']}/checklists/{checklist}/steps/low_pressure/confirm"
    assert api.client.post(url, json={}, headers=op).status_code == 404
    assert (
        api.client.get(f"/api/v1/sessions/{a['id']}/checklists/{checklist}", headers=op).status_code
        == 200
    )
    # Ids are random UUIDs: nothing to count, and a guess is a 404.
    assert uuid.UUID(a["id"]).version == 4
    assert api.client.get(f"/api/v1/sessions/{uuid.uuid4()}", headers=op).status_code == 404
    assert api.client.get("/api/v1/sessions/1", headers=op).status_code == 422
    api.client.post(f"/api/v1/sessions/{a['id']}/fit", json=FIT, headers=op)
    assert api.client.get(f"/api/v1/sessions/{b['id']}/fit", headers=op).status_code == 404
