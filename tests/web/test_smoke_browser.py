"""The console in a real browser: the login page, a login, the shell."""

from __future__ import annotations

from playwright.sync_api import Page, expect

from tests.web.conftest import Console


def login(page: Page, console: Console, role: str) -> None:
    page.goto(console.url + "/")
    page.get_by_label("User name").fill(role)
    page.get_by_label("Password").fill(console.passwords[role])
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()


def test_login_shows_the_shell(page: Page, console: Console) -> None:
    login(page, console, "operator")
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.reload()  # a logged-in load: the login survives it
    expect(page.get_by_text("operator (operator)")).to_be_visible()
    # the operator does not see user management
    expect(page.get_by_role("link", name="Users")).to_have_count(0)
    assert errors == [], errors  # no CSP violation, no failed request


def test_wrong_password_is_refused_in_words(page: Page, console: Console) -> None:
    page.goto(console.url + "/")
    page.get_by_label("User name").fill("viewer")
    page.get_by_label("Password").fill("not-the-password")
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("alert")).to_contain_text("password")
