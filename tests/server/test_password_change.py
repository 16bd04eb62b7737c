"""A one-time password (the first start's admin, an account an admin made through the API)
must be changed at the first login: until then every route but me, the password change and
the logout answers 403, and the telemetry stream closes with 4403."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import create_engine, inspect, text
from starlette.websockets import WebSocketDisconnect

from server.cli import main
from server.crud import users as users_crud
from server.db.engine import Database
from server.db.migrate import upgrade
from server.db.models import User
from tests.server.conftest import PASSWORD, Api

DETAIL = "password change required: POST /api/v1/auth/me/password first"
NEW_PASSWORD = "a-new-password-77"


def _created_by_admin(api: Api, name: str, role: str = "operator") -> dict[str, object]:
    r = api.client.post(
        "/api/v1/users",
        json={"username": name, "role": role, "password": PASSWORD},
        headers=api.as_role("admin"),
    )
    assert r.status_code == 201, r.text
    return dict(r.json())


def test_an_account_an_admin_made_must_change_its_password_first(api: Api) -> None:
    made = _created_by_admin(api, "newbie")
    assert made["must_change_password"] is True
    r = api.client.post("/api/v1/auth/login", json={"username": "newbie", "password": PASSWORD})
    assert r.status_code == 200
    assert r.json()["must_change_password"] is True
    assert r.json()["user"]["must_change_password"] is True
    csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
    for method, path in (
        ("GET", "/api/v1/patients"),
        ("GET", "/api/v1/status"),
        ("GET", "/api/v1/sessions"),
        ("POST", "/api/v1/status/reset-fault"),
    ):
        got = api.client.request(method, path, headers=csrf)
        assert got.status_code == 403, (path, got.text)
        assert got.json()["detail"] == DETAIL
    me = api.client.get("/api/v1/auth/me")
    assert me.status_code == 200 and me.json()["must_change_password"] is True
    assert api.client.get("/api/v1/health").status_code == 200  # no login needed
    # The e-stop is never refused to a logged-in user (no controller here: 409, pressed).
    estop = api.client.post("/api/v1/status/estop", headers=csrf)
    assert estop.status_code == 409 and estop.json()["press_recorded"] is True
    changed = api.client.post(
        "/api/v1/auth/me/password",
        json={"current_password": PASSWORD, "new_password": NEW_PASSWORD},
        headers=csrf,
    )
    assert changed.status_code == 204, changed.text
    # The change ended the session: log in again, with the new password; all routes open.
    r = api.client.post("/api/v1/auth/login", json={"username": "newbie", "password": NEW_PASSWORD})
    assert r.status_code == 200 and r.json()["must_change_password"] is False
    assert api.client.get("/api/v1/patients").status_code == 200
    listed = api.client.get("/api/v1/users", headers=api.as_role("admin")).json()["data"]
    assert [u["must_change_password"] for u in listed if u["username"] == "newbie"] == [False]


def test_a_token_is_refused_too_and_the_logout_still_works(api: Api) -> None:
    _created_by_admin(api, "scripted", role="viewer")
    r = api.client.post("/api/v1/auth/token", data={"username": "scripted", "password": PASSWORD})
    assert r.status_code == 200
    bearer = {"Authorization": f"Bearer {r.json()['access_token']}"}
    got = api.client.get("/api/v1/status", headers=bearer)
    assert got.status_code == 403 and got.json()["detail"] == DETAIL
    with (
        pytest.raises(WebSocketDisconnect) as closed,
        api.client.websocket_connect("/api/v1/stream", headers=bearer) as ws,
    ):
        ws.receive_text()
    assert closed.value.code == 4403 and closed.value.reason == DETAIL
    assert api.client.post("/api/v1/auth/logout", headers=bearer).status_code == 204
    assert api.client.get("/api/v1/auth/me", headers=bearer).status_code == 401


def test_an_admin_changing_someone_elses_password_does_not_clear_the_flag(api: Api) -> None:
    made = _created_by_admin(api, "pending")
    r = api.client.patch(
        f"/api/v1/users/{made['id']}",
        json={"password": NEW_PASSWORD},
        headers=api.as_role("admin"),
    )
    assert r.status_code == 200 and r.json()["must_change_password"] is True


def test_a_password_an_admin_resets_is_a_one_time_password(api: Api) -> None:
    made = _created_by_admin(api, "resetme")
    r = api.client.post("/api/v1/auth/login", json={"username": "resetme", "password": PASSWORD})
    csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
    changed = api.client.post(
        "/api/v1/auth/me/password",
        json={"current_password": PASSWORD, "new_password": NEW_PASSWORD},
        headers=csrf,
    )
    assert changed.status_code == 204
    # the user chose their own: the flag is gone ...
    me = api.client.get(f"/api/v1/users/{made['id']}", headers=api.as_role("admin"))
    assert me.json()["must_change_password"] is False
    # ... until an admin resets it (the user forgot it): then it is one-time again
    reset = api.client.patch(
        f"/api/v1/users/{made['id']}",
        json={"password": "reset-by-admin-42"},
        headers=api.as_role("admin"),
    )
    assert reset.status_code == 200 and reset.json()["must_change_password"] is True


def test_the_bootstrapped_admin_must_change_but_a_cli_account_need_not(
    tmp_path: Path, api: Api
) -> None:
    # bootstrap_admin only acts on an empty database: a fresh one.
    data = tmp_path / "fresh"
    data.mkdir()
    db = Database.open(f"sqlite:///{data / 'x.db'}")
    try:
        upgrade(db.engine)
        with db.writer() as s:
            password = users_crud.bootstrap_admin(
                session=s, passwords=api.services.passwords, key=api.services.audit_key
            )
            s.commit()
        assert password
        with db.reader() as s:
            admin = users_crud.get_user_by_username(session=s, username="admin")
            assert admin is not None and admin.must_change_password is True
    finally:
        db.close()
    pw = tmp_path / "pw"
    pw.write_text("typed-by-an-admin-1\n")
    cli_data = tmp_path / "cli"
    argv = ["user", "add", "carol", "--role", "operator", "--password-file", str(pw)]
    assert main([*argv, "--data-dir", str(cli_data)]) == 0
    db = Database.open(f"sqlite:///{cli_data / 'limpact.db'}")
    try:
        with db.reader() as s:
            carol = users_crud.get_user_by_username(session=s, username="carol")
            assert isinstance(carol, User) and carol.must_change_password is False
    finally:
        db.close()


def test_the_migration_adds_the_column_false_for_existing_accounts(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite:///{tmp_path / 'm.db'}")
    try:
        upgrade(engine, "0002")
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO users (id, username, role, password_hash, is_active, "
                    "created_at, updated_at) VALUES ('u1', 'old', 'viewer', 'x', 1, "
                    "'2026-01-01 00:00:00', '2026-01-01 00:00:00')"
                )
            )
        upgrade(engine)
        cols = {c["name"] for c in inspect(engine).get_columns("users")}
        assert "must_change_password" in cols
        with engine.connect() as conn:
            flag = conn.execute(
                text("SELECT must_change_password FROM users WHERE id = 'u1'")
            ).scalar_one()
        assert flag in (0, False)
    finally:
        engine.dispose()
