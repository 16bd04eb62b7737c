"""The clinician and admin pages in a real browser: the protocol editor (an error at its field
and nothing stored, the preview plot, save, the library, an edit in place), user management
(create, change a role, deactivate), the audit log (filter, verify the chain), what a viewer
may not do; axe-core on every page (no serious or critical violation), no console error (CSP).

Screenshots go to /tmp/shots-fd/ (looked at by hand, not compared).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from axe_playwright_python.sync_playwright import Axe
from playwright.sync_api import Page, expect

from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

SHOTS = Path("/tmp/shots-fd")
NAME = "fd browser prbs"


def _shot(page: Page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def _axe(page: Page, where: str) -> None:
    """No serious or critical accessibility violation on the page as it is now."""
    results = Axe().run(page)
    bad = [
        (v["id"], v["impact"], [n["target"] for n in v["nodes"]][:3])
        for v in results.response["violations"]
        if v["impact"] in ("serious", "critical")
    ]
    assert bad == [], f"{where}: {bad}"


def _api(console: Console, role: str) -> httpx.Client:
    r = httpx.post(
        console.url + "/api/v1/auth/token",
        data={"username": role, "password": console.passwords[role]},
    )
    r.raise_for_status()
    token = r.json()["access_token"]
    return httpx.Client(base_url=console.url, headers={"Authorization": f"Bearer {token}"})


def _stored(console: Console, name: str) -> list[dict[str, Any]]:
    with _api(console, "clinician") as c:
        r = c.get("/api/v1/protocols", params={"name": name})
        r.raise_for_status()
        rows: list[dict[str, Any]] = r.json()["data"]
        return rows


@pytest.fixture
def errors(page: Page) -> Iterator[list[str]]:
    """The browser console's errors (a CSP violation is one); the test asserts there is none.
    Chromium logs every refused request too: the tests clear the list after the login (whose
    page load asks /auth/me without a login: 401) and drop the 422s they provoke."""
    found: list[str] = []
    page.on("console", lambda m: found.append(m.text) if m.type == "error" else None)
    yield found


def _unexpected(errors: list[str]) -> list[str]:
    return [e for e in errors if "the server responded with a status of 422" not in e]


def test_a_clinician_writes_a_protocol(page: Page, console: Console, errors: list[str]) -> None:
    login(page, console, "clinician")
    errors.clear()
    page.goto(console.url + "/#/protocols")
    expect(page.get_by_role("heading", name="Protocols")).to_be_visible()
    expect(page.get_by_role("cell", name="elbow", exact=False).first).to_be_visible()
    _axe(page, "library")
    page.get_by_role("button", name="New protocol").click()
    expect(page.get_by_role("heading", name="New protocol")).to_be_visible()

    page.get_by_label("Name", exact=True).fill(NAME)
    amplitude = page.get_by_label("Amplitude (N m)")
    amplitude.fill("80")  # above the device's 36 N m
    page.get_by_role("button", name="Check and preview").click()
    expect(amplitude).to_have_attribute("aria-invalid", "true")
    expect(amplitude).to_have_accessible_description(re.compile(r"N m"))
    expect(page.get_by_text("The protocol has 1 problem")).to_be_visible()
    _axe(page, "editor with an error")
    _shot(page, "editor-error")
    # Save is refused the same way, and nothing is stored
    page.get_by_role("button", name="Save").click()
    expect(page.get_by_text("Nothing was stored.")).to_be_visible()
    expect(amplitude).to_have_accessible_description(re.compile(r"N m"))
    assert _stored(console, NAME) == []

    amplitude.fill("3")
    page.get_by_role("button", name="Check and preview").click()
    expect(page.get_by_text("No problems against the device's limits")).to_be_visible()
    expect(amplitude).not_to_have_attribute("aria-invalid", "true")
    preview = page.get_by_role("region", name="Preview of the reference")
    expect(preview.locator("canvas")).to_have_count(1)
    expect(preview).to_contain_text("torque ±36 N m")
    assert _stored(console, NAME) == []  # a preview stores nothing
    _axe(page, "editor with the preview")
    _shot(page, "editor-preview")

    page.get_by_role("button", name="Save").click()
    expect(page.get_by_text(f"Stored “{NAME}” as version 1.")).to_be_visible()
    stored = _stored(console, NAME)
    assert [(p["version"], p["body"]["blocks"][0]["amplitude_nm"]) for p in stored] == [(1, 3.0)]
    expect(
        page.get_by_role("region", name="Preview of the reference").locator("canvas")
    ).to_have_count(1)
    _axe(page, "version view")
    _shot(page, "view")

    # an edit of a version that never ran changes it in place
    page.get_by_role("button", name="Edit", exact=True).click()
    page.get_by_label("Description").fill("edited in the browser test")
    page.get_by_role("button", name="Save").click()
    expect(page.get_by_text("had never been run: it was changed in place")).to_be_visible()
    stored = _stored(console, NAME)
    assert [(p["version"], p["description"]) for p in stored] == [(1, "edited in the browser test")]

    page.goto(console.url + "/#/protocols")
    page.get_by_label("Name or description contains").fill("fd browser")
    row = page.get_by_role("row").filter(has_text=NAME)
    expect(row).to_have_count(1)
    expect(row).to_contain_text("Torque PRBS")
    expect(row).to_contain_text("clinician (you)")
    _shot(page, "library")
    assert _unexpected(errors) == [], errors


def test_an_admin_creates_a_user_and_changes_its_role(
    page: Page, console: Console, errors: list[str]
) -> None:
    login(page, console, "admin")
    errors.clear()
    page.get_by_role("link", name="Users").click()
    expect(page.get_by_role("heading", name="Users")).to_be_visible()
    expect(page.get_by_role("rowheader", name="viewer")).to_be_visible()
    _axe(page, "users")

    page.get_by_label("User name").fill("Bad Name")
    page.get_by_label("Initial password").fill("correct-horse-42")
    page.get_by_role("button", name="Create user").click()
    expect(page.get_by_label("User name")).to_have_attribute("aria-invalid", "true")
    expect(page.get_by_label("User name")).to_have_accessible_description(re.compile(r"\S"))
    _shot(page, "users-error")

    page.get_by_label("User name").fill("fd.tester")
    page.get_by_role("button", name="Create user").click()
    expect(page.get_by_text("Created “fd.tester” as operator.")).to_be_visible()
    expect(page.get_by_role("rowheader", name="fd.tester")).to_be_visible()

    page.get_by_label("Role of fd.tester", exact=True).select_option("clinician")
    page.get_by_role("button", name="Apply the role of fd.tester").click()
    expect(page.get_by_text("“fd.tester” is now clinician.")).to_be_visible()
    page.get_by_role("button", name="Deactivate fd.tester").click()
    expect(page.get_by_role("button", name="Reactivate fd.tester")).to_be_visible()
    with _api(console, "admin") as c:
        users = {u["username"]: u for u in c.get("/api/v1/users").json()["data"]}
    assert (users["fd.tester"]["role"], users["fd.tester"]["is_active"]) == ("clinician", False)
    _axe(page, "users after changes")
    _shot(page, "users")
    assert _unexpected(errors) == [], errors


def test_a_clinician_filters_and_verifies_the_audit_log(
    page: Page, console: Console, errors: list[str]
) -> None:
    login(page, console, "clinician")
    errors.clear()
    page.get_by_role("link", name="Audit log").click()
    expect(page.get_by_role("heading", name="Audit log")).to_be_visible()
    table = page.locator("table.rows tbody")
    expect(table.locator("tr").first).to_be_visible()
    page.get_by_label("Action (or a prefix ending in “.”)").fill("auth.")
    page.get_by_role("button", name="Filter").click()
    expect(page.get_by_text(re.compile(r"Rows 1–\d+ of \d+, newest first"))).to_be_visible()
    actions = table.locator("td:nth-child(4)").all_inner_texts()
    assert actions and all(a.startswith("auth.") for a in actions), actions
    seqs = [int(s) for s in table.locator("td:nth-child(1)").all_inner_texts()]
    assert seqs == sorted(seqs, reverse=True)  # newest first
    _axe(page, "audit")

    page.get_by_role("button", name="Verify the chain").click()
    result = page.get_by_text(re.compile("The chain verifies"))
    expect(result).to_be_visible()
    expect(result).to_contain_text("0 bad rows")
    expect(result).to_contain_text(re.compile(r"[1-9]\d* rows checked"))
    _axe(page, "audit verified")
    _shot(page, "audit")
    assert errors == [], errors


def test_a_viewer_cannot_write_protocols_or_see_users(
    page: Page, console: Console, errors: list[str]
) -> None:
    login(page, console, "viewer")
    errors.clear()
    expect(page.get_by_role("link", name="Users")).to_have_count(0)
    expect(page.get_by_role("link", name="Audit log")).to_have_count(0)
    page.get_by_role("link", name="Protocols").click()
    expect(page.get_by_role("button", name="New protocol")).to_be_disabled()
    page.get_by_role("link", name=re.compile("elbow", re.I)).first.click()
    # a viewer may preview: the plot is there, the edit is not
    expect(
        page.get_by_role("region", name="Preview of the reference").locator("canvas")
    ).to_have_count(1)
    expect(page.get_by_role("button", name=re.compile("^Edit"))).to_be_disabled()
    _axe(page, "viewer's version view")
    _shot(page, "viewer-view")
    page.goto(console.url + "/#/users")
    expect(page.get_by_role("alert")).to_contain_text("Admins only")
    page.goto(console.url + "/#/audit")
    expect(page.get_by_role("alert")).to_contain_text("Clinicians and admins only")
    _shot(page, "viewer-audit")
    assert errors == [], errors
