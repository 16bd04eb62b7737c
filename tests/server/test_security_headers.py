"""Security headers on every answer (issue 13 item 9) and the origin rule for cookie requests
(item 10).

Every operation of the OpenAPI document is called (with its example body, by an admin, so that
most answer 2xx; also without a login), and every answer must carry the headers.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from starlette.applications import Starlette
from starlette.responses import PlainTextResponse
from starlette.routing import Route

from server.api.security_headers import SecurityHeadersMiddleware
from server.app import create_app
from server.roles_doc import operations
from tests.server.conftest import PASSWORD, PATIENT, Api, make_settings


def _csp(headers: Any) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in headers["content-security-policy"].split(";"):
        name, *sources = part.split()
        out[name] = sources
    return out


def _check(r: Any, what: str) -> None:
    h = r.headers
    assert h.get("x-content-type-options") == "nosniff", what
    assert h.get("x-frame-options") == "DENY", what
    assert h.get("referrer-policy") == "no-referrer", what
    assert h.get("cache-control") == "no-store", what  # every API answer may carry patient data
    assert h.get("cross-origin-opener-policy") == "same-origin", what
    csp = _csp(h)
    assert csp["frame-ancestors"] == ["'none'"], what
    assert csp["default-src"] == ["'self'"], what
    assert "strict-transport-security" not in h, what  # plain HTTP here


def _example(openapi: dict[str, Any], op: dict[str, Any]) -> tuple[str | None, Any]:
    body = op.get("requestBody")
    if body is None:
        return None, None
    media, content = next(iter(body["content"].items()))
    schema = content["schema"]
    if "$ref" in schema:
        schema = openapi["components"]["schemas"][schema["$ref"].split("/")[-1]]
    return media, (schema.get("examples") or [None])[0]


def _request(api: Api, openapi: dict[str, Any], method: str, path: str, headers: Any) -> Any:
    op = openapi["paths"][path][method.lower()]
    url = path
    for param in op.get("parameters", []):
        if param["in"] == "path":
            value = "low_pressure" if param["name"] == "step_key" else str(uuid.uuid4())
            url = url.replace("{" + param["name"] + "}", value)
    media, example = _example(openapi, op)
    kwargs: dict[str, Any] = {"headers": headers}
    if media == "application/json":
        kwargs["json"] = example
    elif media is not None:
        kwargs["data"] = example
    return api.client.request(method, url, **kwargs)


def test_every_route_answers_with_the_security_headers(api: Api) -> None:
    openapi = api.client.get("/openapi.json").json()
    admin = api.user("admin")
    ops = operations(openapi)
    assert len(ops) >= 40
    statuses = set()
    for method, path, _, _ in ops:
        for who, headers in (("admin", api.token(admin)), ("nobody", {})):
            r = _request(api, openapi, method, path, headers)
            statuses.add(r.status_code)
            _check(r, f"{method} {path} as {who}: {r.status_code}")
    assert {200, 401, 404} <= statuses  # answers of every kind were checked, not only errors
    # Outside the routes: the document, an unknown path, a method the path lacks.
    for r in (
        api.client.get("/openapi.json"),
        api.client.get("/api/v1/no-such-thing"),
        api.client.put("/api/v1/health"),
    ):
        _check(r, f"{r.request.method} {r.request.url.path}: {r.status_code}")


def test_the_policy_allows_what_the_console_needs_and_nothing_inline(api: Api) -> None:
    csp = _csp(api.client.get("/api/v1/health").headers)
    assert csp["script-src"] == ["'self'"]  # no 'unsafe-inline', no 'unsafe-eval'
    assert csp["style-src"] == ["'self'"]
    assert csp["connect-src"] == ["'self'", "ws://testserver", "wss://testserver"]
    assert set(csp["img-src"]) == {"'self'", "data:", "blob:"}
    assert set(csp["worker-src"]) == {"'self'", "blob:"}
    assert csp["object-src"] == ["'none'"] and csp["base-uri"] == ["'none'"]
    # A Host header cannot write into the policy.
    r = api.client.get("/api/v1/health", headers={"host": "evil; script-src *"})
    assert _csp(r.headers)["connect-src"] == ["'self'"]
    assert _csp(r.headers)["script-src"] == ["'self'"]


def test_a_viser_origin_can_be_allowed_as_a_frame(tmp_path: Path, db_url: str) -> None:
    settings = make_settings(tmp_path / "d", db_url, csp_frame_src=["http://127.0.0.1:8080"])
    app = create_app(settings, monitor=False, migrate=False)
    try:
        r = TestClient(app).get("/api/v1/health")
        assert _csp(r.headers)["frame-src"] == ["'self'", "http://127.0.0.1:8080"]
        assert _csp(r.headers)["frame-ancestors"] == ["'none'"]
    finally:
        app.state.services.db.close()


def test_a_route_own_cache_control_is_kept() -> None:
    async def cached(_: Any) -> PlainTextResponse:
        return PlainTextResponse("x", headers={"Cache-Control": "max-age=60"})

    app = SecurityHeadersMiddleware(Starlette(routes=[Route("/static", cached)]))
    r = TestClient(app).get("/static")
    assert r.headers.get_list("cache-control") == ["max-age=60"]
    assert r.headers["x-content-type-options"] == "nosniff"


# ---- item 10: the origin of cookie requests -------------------------------------------------


def _cookie_login(api: Api, role: str = "clinician") -> dict[str, str]:
    user = api.user(role)
    r = api.client.post(
        "/api/v1/auth/login", json={"username": user.username, "password": PASSWORD}
    )
    assert r.status_code == 200
    return {"X-CSRF-Token": r.json()["csrf_token"]}


def _new_patient(api: Api, headers: dict[str, str]) -> Any:
    return api.client.post(
        "/api/v1/patients", json={**PATIENT, "code": f"O-{uuid.uuid4().hex[:8]}"}, headers=headers
    )


def test_cookie_requests_from_another_origin_are_refused(api: Api) -> None:
    csrf = _cookie_login(api)
    for foreign in (
        {"Origin": "https://evil.example"},
        {"Origin": "http://testserver:8080"},  # another port is another origin (a viser page)
        {"Origin": "https://testserver"},  # another scheme too
        {"Origin": "null"},  # a sandboxed frame, a file
        {"Sec-Fetch-Site": "cross-site"},
        {"Sec-Fetch-Site": "same-site"},
        {"Sec-Fetch-Site": "cross-site", "Origin": "http://testserver"},
    ):
        r = _new_patient(api, {**csrf, **foreign})
        assert r.status_code == 403, (foreign, r.text)
        assert "cross-origin request refused" in r.json()["detail"], foreign
    for own in (
        {},  # no Origin: a non-browser client, with the cookie and the CSRF token
        {"Origin": "http://testserver"},
        {"Origin": "http://TESTSERVER:80"},
        {"Sec-Fetch-Site": "same-origin", "Origin": "http://testserver"},
    ):
        r = _new_patient(api, {**csrf, **own})
        assert r.status_code == 201, (own, r.text)
    # The CSRF token is still needed from the own origin.
    r = _new_patient(api, {"Origin": "http://testserver"})
    assert r.status_code == 403 and "X-CSRF-Token" in r.json()["detail"]
    # Reads are not refused (the cookie is SameSite=Strict; nothing is changed).
    r = api.client.get("/api/v1/auth/me", headers={"Origin": "https://evil.example"})
    assert r.status_code == 200


def test_the_estop_is_never_refused_for_its_origin_but_still_needs_the_csrf_token(
    api: Api,
) -> None:
    """A press from the console behind a proxy that rewrote Host (the browser sends an Origin
    that is not the Host's, and no Sec-Fetch-Site) must reach the controller; a page of another
    site still cannot press without the token."""
    foreign = {"Origin": "https://proxy.clinic.example"}
    assert _new_patient(api, {**_cookie_login(api), **foreign}).status_code == 403
    csrf = _cookie_login(api, "viewer")
    for headers in ({**csrf, **foreign}, {**csrf, "Sec-Fetch-Site": "cross-site"}):
        r = api.client.post("/api/v1/status/estop", headers=headers)
        assert r.status_code not in (401, 403), (headers, r.text)
        assert "cross-origin" not in r.text
    r = api.client.post("/api/v1/status/estop", headers=foreign)
    assert r.status_code == 403 and "X-CSRF-Token" in r.json()["detail"]


def test_bearer_requests_are_not_affected_by_the_origin(api: Api) -> None:
    api.client.cookies.clear()
    headers = {**api.as_role("clinician"), "Origin": "https://evil.example"}
    assert _new_patient(api, {**headers, "Sec-Fetch-Site": "cross-site"}).status_code == 201


def test_a_login_from_a_foreign_page_is_refused_before_it_is_counted(api: Api) -> None:
    user = api.user("clinician")
    for _ in range(10):
        r = api.client.post(
            "/api/v1/auth/login",
            json={"username": user.username, "password": "wrong-password-x"},
            headers={"Origin": "https://evil.example"},
        )
        assert r.status_code == 403 and "cross-origin" in r.json()["detail"]
    assert "auth.login_failed" not in api.audit_actions()
    r = api.client.post(
        "/api/v1/auth/login", json={"username": user.username, "password": PASSWORD}
    )
    assert r.status_code == 200  # the foreign page spent none of the user's attempts


def test_a_proxy_origin_can_be_allowed(tmp_path: Path, db_url: str) -> None:
    settings = make_settings(
        tmp_path / "d", db_url, allowed_origins=["https://limpact.ward.example"]
    )
    app = create_app(settings, monitor=False, migrate=False)
    try:
        api = Api(client=TestClient(app), services=app.state.services)
        csrf = _cookie_login(api)
        assert (
            _new_patient(api, {**csrf, "Origin": "https://limpact.ward.example"}).status_code == 201
        )
        assert _new_patient(api, {**csrf, "Origin": "https://other.example"}).status_code == 403
    finally:
        app.state.services.db.close()
