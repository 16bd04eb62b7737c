"""axe-core on every page of the console and every step of the session wizard: no serious or
critical violation, and every action reachable by keyboard (each focusable control on the page,
one stop per radio group, gets the focus by Tab). Controls that are not native (a clickable
<div>) are kept out at build time: svelte-check's a11y warnings fail the build test."""

from __future__ import annotations

import secrets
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


# Every control reachable by Tab: each focusable control of the page (one per radio group: Tab
# stops at the group, the arrow keys move inside it) is tagged, and Tab, pressed twice round the
# page, must give the focus to every tagged one. A page whose controls changed meanwhile (its
# data arrived late on a loaded machine) is tried again.
_TAG_JS = """() => {
  for (const e of document.querySelectorAll('[data-kbd]')) e.removeAttribute('data-kbd');
  const groups = new Set();
  let k = 0;
  for (const e of document.querySelectorAll(
      'a[href], button, input, select, textarea, iframe, [tabindex]')) {
    if (e.disabled || e.tabIndex < 0 || e.offsetParent === null) continue;
    let target = e;
    if (e.type === 'radio' && e.name) {
      if (groups.has(e.name)) continue;
      groups.add(e.name);
      target = document.querySelector(`input[type=radio][name="${e.name}"]:checked`) || e;
    }
    target.setAttribute('data-kbd', String(k++));
  }
  return k;
}"""

_FOCUSED_JS = """() => {
  const e = document.activeElement;
  return e && e.hasAttribute('data-kbd') ? Number(e.getAttribute('data-kbd')) : -1;
}"""

_STILL_TAGGED_JS = "() => document.querySelectorAll('[data-kbd]').length"

_NAME_JS = """(k) => { const e = document.querySelector(`[data-kbd="${k}"]`);
  return e ? e.tagName + ' ' + (e.id || e.getAttribute('href') || e.getAttribute('aria-label')
    || e.textContent || '').trim().slice(0, 50) : `control ${k} (gone)`; }"""


def _assert_every_control_reached(page: Page, where: str, attempts: int = 3) -> None:
    for attempt in range(attempts):
        n = int(page.evaluate(_TAG_JS))
        page.locator("body").focus()
        seen: set[int] = set()
        for _ in range(2 * n + 5):
            page.keyboard.press("Tab")
            seen.add(int(page.evaluate(_FOCUSED_JS)))
        stable = int(page.evaluate(_STILL_TAGGED_JS)) == n
        if stable or attempt == attempts - 1:
            break
        page.wait_for_timeout(1000)  # the page re-rendered while Tab went round: again
    assert stable, f"{where}: the page's controls kept changing while Tab went round"
    assert n >= 3, f"{where}: only {n} controls"
    missed = [page.evaluate(_NAME_JS, k) for k in range(n) if k not in seen]
    assert missed == [], f"{where}: Tab never reaches {missed}"


@pytest.mark.parametrize("where", PAGES)
def test_every_control_is_reached_by_tab(page: Page, console: Console, where: str) -> None:
    login(page, console, "admin")
    page.goto(console.url + "/" + where)
    expect(page.get_by_role("main")).to_be_visible()
    page.wait_for_timeout(500)  # the page's first data
    _assert_every_control_reached(page, where)


@pytest.fixture(scope="module")
def session_id(console: Console) -> str:
    """A session with a fit and a complete don checklist (its wizard has a page per step)."""
    return console.server.ready_session(f"KBD-{secrets.token_hex(3)}")


@pytest.mark.parametrize("step", ["patient", "fit", "don", "protocol", "run", "doff", "export"])
def test_every_control_of_the_wizard_is_reached_by_tab(
    page: Page, console: Console, session_id: str, step: str
) -> None:
    login(page, console, "admin")
    page.goto(f"{console.url}/#/sessions/{session_id}/{step}")
    expect(page.get_by_role("main")).to_be_visible()
    expect(page.locator("h1")).to_contain_text("Session of")
    page.wait_for_timeout(500)
    assert _serious(Axe().run(page)) == [], step
    _assert_every_control_reached(page, step)
