"""Logins: cookie flags, CSRF, timeouts, bearer tokens, throttling, argon2, the secret."""

from __future__ import annotations

import datetime as dt
import os
import stat
from pathlib import Path

import pytest
from sqlalchemy import select, update

from server.core.config import InsecureSecretError, Settings, load_or_create_secret
from server.db.models import AuthSession, User
from tests.server.conftest import PASSWORD, PATIENT, Api


def _login(api: Api, name: str, password: str = PASSWORD):  # type: ignore[no-untyped-def]
    return api.client.post("/api/v1/auth/login", json={"username": name, "password": password})


def test_browser_login_sets_a_strict_httponly_cookie_and_needs_csrf_to_change(api: Api) -> None:
    user = api.user("clinician")
    r = _login(api, user.username)
    assert r.status_code == 200
    cookie = r.headers["set-cookie"].lower()
    assert "limpact_session=" in cookie and "httponly" in cookie and "samesite=strict" in cookie
    csrf = r.json()["csrf_token"]
    assert api.client.get("/api/v1/auth/me").json()["username"] == user.username
    body = {**PATIENT, "code": "CSRF-1"}
    assert api.client.post("/api/v1/patients", json=body).status_code == 403
    assert (
        api.client.post("/api/v1/patients", json=body, headers={"X-CSRF-Token": "nope"}).status_code
        == 403
    )
    assert (
        api.client.post("/api/v1/patients", json=body, headers={"X-CSRF-Token": csrf}).status_code
        == 201
    )
    # A bearer token needs no CSRF header (a browser never sends it by itself).
    api.client.cookies.clear()
    assert (
        api.client.post(
            "/api/v1/patients", json={**body, "code": "CSRF-2"}, headers=api.token(user)
        ).status_code
        == 201
    )


def test_cookie_sessions_time_out_when_idle_and_absolutely(api: Api) -> None:
    user = api.user("viewer")
    assert _login(api, user.username).status_code == 200
    assert api.client.get("/api/v1/auth/me").status_code == 200
    idle = api.services.settings.session_idle_timeout_s
    with api.services.db.writer() as s:
        then = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=idle + 5)
        s.execute(update(AuthSession).values(last_seen_at=then))
        s.commit()
    api.services.auth_cache.clear()  # as after its 2 s: the change came from outside
    r = api.client.get("/api/v1/auth/me")
    assert r.status_code == 401 and "idle" in r.json()["detail"]
    assert _login(api, user.username).status_code == 200
    with api.services.db.writer() as s:
        past = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
        s.execute(update(AuthSession).values(expires_at=past))
        s.commit()
    api.services.auth_cache.clear()
    r = api.client.get("/api/v1/auth/me")
    assert r.status_code == 401 and "expired" in r.json()["detail"]


def test_bearer_tokens_from_the_password_flow(api: Api) -> None:
    user = api.user("operator")
    r = api.client.post(
        "/api/v1/auth/token", data={"username": user.username, "password": PASSWORD}
    )
    assert r.status_code == 200 and r.json()["token_type"] == "bearer"
    headers = {"Authorization": f"Bearer {r.json()['access_token']}"}
    assert api.client.get("/api/v1/auth/me", headers=headers).json()["role"] == "operator"
    assert api.client.post("/api/v1/auth/logout", headers=headers).status_code == 204
    assert api.client.get("/api/v1/auth/me", headers=headers).status_code == 401
    wrong = api.client.post(
        "/api/v1/auth/token", data={"username": user.username, "password": "wrong-password"}
    )
    assert wrong.status_code == 401


def test_passwords_are_argon2id_and_a_change_ends_every_session(api: Api) -> None:
    user = api.user("viewer")
    with api.services.db.reader() as s:
        stored = s.get(User, user.id)
        assert stored is not None and stored.password_hash.startswith("$argon2id$")
        assert PASSWORD not in stored.password_hash
    headers = api.token(user)
    body = {"current_password": "not-the-password", "new_password": "a-new-password-9"}
    r = api.client.post("/api/v1/auth/me/password", json=body, headers=headers)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "current_password"]
    body["current_password"] = PASSWORD
    assert (
        api.client.post("/api/v1/auth/me/password", json=body, headers=headers).status_code == 204
    )
    assert api.client.get("/api/v1/auth/me", headers=headers).status_code == 401
    assert _login(api, user.username, "a-new-password-9").status_code == 200


def test_login_failures_are_audited_and_throttled(api: Api) -> None:
    """Issue 13 item 7 changed this: no lock-out of the account, a growing delay for the
    (account, address) pair once its free failures are spent (tests/server/test_login_throttle.py
    has the rest: other addresses, known clients, the caps, a restart)."""
    user = api.user("viewer")
    free = api.services.settings.login_free_failures
    for _ in range(free + 1):
        assert _login(api, user.username, "wrong-password").status_code == 401
    r = _login(api, user.username)  # this pair waits now, right password or not
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert "try again in" in r.json()["detail"]
    assert api.audit_actions().count("auth.login_failed") == free + 1


def test_disabled_users_are_logged_out(api: Api) -> None:
    user = api.user("operator")
    headers = api.token(user)
    r = api.client.patch(
        f"/api/v1/users/{user.id}", json={"is_active": False}, headers=api.as_role("admin")
    )
    assert r.status_code == 200
    assert api.client.get("/api/v1/auth/me", headers=headers).status_code == 401
    assert _login(api, user.username).status_code == 401


def test_the_last_admin_cannot_be_demoted(api: Api) -> None:
    admin = api.user("admin", "root")
    headers = api.token(admin)
    r = api.client.patch(f"/api/v1/users/{admin.id}", json={"role": "viewer"}, headers=headers)
    assert r.status_code == 409 and "last active admin" in r.json()["detail"]
    r = api.client.patch(f"/api/v1/users/{admin.id}", json={"role": None}, headers=headers)
    assert r.status_code == 422


def test_the_secret_is_generated_0600_and_placeholders_are_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    secret = load_or_create_secret(tmp_path / "d")
    path = tmp_path / "d" / "secret_key"
    assert len(secret) >= 32 and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_or_create_secret(tmp_path / "d") == secret  # kept, not regenerated
    os.chmod(path, 0o644)
    with pytest.raises(InsecureSecretError, match="chmod 600"):
        load_or_create_secret(tmp_path / "d")
    monkeypatch.setenv("LIMPACT_SECRET_KEY", "changethis")
    with pytest.raises(InsecureSecretError, match="placeholder"):
        Settings()
    monkeypatch.setenv("LIMPACT_SECRET_KEY", "short")
    with pytest.raises(InsecureSecretError, match="at least 32"):
        Settings()


def test_settings_come_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LIMPACT_DATA_DIR", str(tmp_path / "env-dir"))
    monkeypatch.delenv("LIMPACT_DATABASE_URL", raising=False)
    s = Settings()
    assert s.data_dir == tmp_path / "env-dir"
    assert s.sqlalchemy_url == f"sqlite:///{(tmp_path / 'env-dir' / 'limpact.db').resolve()}"
    monkeypatch.setenv("LIMPACT_DATABASE_URL", "postgresql://u:p@127.0.0.1:5432/x")
    assert Settings().sqlalchemy_url == "postgresql+psycopg://u:p@127.0.0.1:5432/x"


def test_a_stale_login_advances_its_idle_clock_once_not_once_per_request(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cached login keeps its old last_seen_at until the cache entry expires; every request
    of that window used to queue its own write (BEGIN IMMEDIATE, fsync), hundreds under load."""
    from server.api import deps

    user = api.user("viewer")
    headers = api.token(user)
    with api.services.db.writer() as s:
        then = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=120)
        s.execute(update(AuthSession).values(last_seen_at=then))
        s.commit()
    api.services.auth_cache.clear()
    touched: list[str] = []
    real_touch = deps._touch

    def counted_touch(services: object, auth_id: str) -> None:
        touched.append(auth_id)
        real_touch(services, auth_id)  # type: ignore[arg-type]

    monkeypatch.setattr(deps, "_touch", counted_touch)
    for _ in range(20):
        assert api.client.get("/api/v1/auth/me", headers=headers).status_code == 200
    assert len(touched) == 1
    with api.services.db.reader() as s:
        seen = s.execute(
            select(AuthSession.last_seen_at).where(AuthSession.user_id == user.id)
        ).scalar_one()
    assert seen > then + dt.timedelta(seconds=60)  # the one touch was written
