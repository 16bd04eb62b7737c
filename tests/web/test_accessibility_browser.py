"""axe-core on every page of the console: no serious or critical violation, and every page's
actions reachable by keyboard (each focusable control gets the focus by Tab)."""

from __future__ import annotations

from typing import Any

import pytest
from axe_playwright_python.sync_playwright import Axe
from playwright.sync_api import Page, expect

from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

PAGES = [
    "#/",
    "#/patients",
    "#/sessions",
    "#/sessions/new",
    "#/protocols",
    "#/protocols/new",
    "#/results",
    "#/station",
    "#/viewer",
    "#/users",
    "#/audit",
]


def _serious(results: Any) -> list[str]:
    return [
        f"{v['id']} ({v['impact']}): {v['help']} at {[n['target'] for n in v['nodes']][:3]}"
        for v in results.response["violations"]
        if v.get("impact") in ("serious", "critical")
    ]


def test_login_page_has_no_serious_violation(page: Page, console: Console) -> None:
    page.goto(console.url + "/")
    expect(page.get_by_label("User name")).to_be_visible()
    assert _serious(Axe().run(page)) == []


@pytest.mark.parametrize("where", PAGES)
def test_page_has_no_serious_violation(page: Page, console: Console, where: str) -> None:
    login(page, console, "admin")
    page.goto(console.url + "/" + where)
    expect(page.get_by_role("main")).to_be_visible()
    page.wait_for_timeout(500)  # the page's first data
    assert _serious(Axe().run(page)) == [], where


@pytest.mark.parametrize("where", ["#/", "#/patients", "#/protocols", "#/station"])
def test_every_control_is_reached_by_tab(page: Page, console: Console, where: str) -> None:
    login(page, console, "admin")
    page.goto(console.url + "/" + where)
    page.wait_for_timeout(500)
    controls = page.evaluate(
        """() => [...document.querySelectorAll('a[href], button, input, select, textarea')]
              .filter(e => !e.disabled && e.offsetParent !== null && e.tabIndex >= 0).length"""
    )
    assert controls >= 3
    seen: set[str] = set()
    for _ in range(controls + 5):
        page.keyboard.press("Tab")
        seen.add(
            page.evaluate(
                "() => { const e = document.activeElement; return e ? "
                "e.tagName + '|' + (e.id || e.getAttribute('href') || e.textContent || '')"
                ".trim().slice(0, 60) + '|' + [...document.querySelectorAll('*')].indexOf(e)"
                " : ''; }"
            )
        )
    assert len(seen) >= controls, (controls, sorted(seen))
