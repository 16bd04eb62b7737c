"""The first login with a one-time password asks for a new one (an account an admin made
through the API), and the console goes on with the new password."""

from __future__ import annotations

import httpx
from playwright.sync_api import Page, expect

from tests.web.conftest import Console


def _admin_token(console: Console) -> str:
    r = httpx.post(
        f"{console.url}/api/v1/auth/token",
        data={"username": "admin", "password": console.passwords["admin"]},
    )
    return str(r.json()["access_token"])


def test_one_time_password_is_changed_at_the_first_login(page: Page, console: Console) -> None:
    auth = {"Authorization": f"Bearer {_admin_token(console)}"}
    made = httpx.post(
        f"{console.url}/api/v1/users",
        json={"username": "newcomer", "role": "operator", "password": "one-time-pass-123"},
        headers=auth,
    )
    assert made.status_code == 201 and made.json()["must_change_password"] is True
    page.goto(console.url + "/")
    page.get_by_label("User name").fill("newcomer")
    page.get_by_label("Password", exact=True).fill("one-time-pass-123")
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("heading", name="Choose a new password")).to_be_visible()
    # the two new passwords differ: said at the field, nothing changed
    page.get_by_label("New password", exact=True).fill("my-own-password-456")
    page.get_by_label("Repeat the new password").fill("my-own-password-457")
    page.get_by_role("button", name="Change the password and continue").click()
    expect(page.locator("#err-repeat")).to_be_visible()
    assert (
        httpx.post(
            f"{console.url}/api/v1/auth/token",
            data={"username": "newcomer", "password": "my-own-password-456"},
        ).status_code
        == 401
    )
    page.get_by_label("Repeat the new password").fill("my-own-password-456")
    page.get_by_role("button", name="Change the password and continue").click()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()
    expect(page.get_by_text("newcomer (operator)")).to_be_visible()
    after = httpx.get(f"{console.url}/api/v1/users/{made.json()['id']}", headers=auth).json()
    assert after["must_change_password"] is False
