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


# Every control reachable by Tab: the list of the page's focusable controls (one per radio
# group: Tab stops at the group, the arrow keys move inside it) must be a subset of where
# Tab took the focus. Controls are told apart by their index in the document.
_CONTROLS_JS = """() => {
  const all = [...document.querySelectorAll('*')];
  const groups = new Set();
  const out = [];
  for (const e of document.querySelectorAll(
      'a[href], button, input, select, textarea, iframe, [tabindex]')) {
    if (e.disabled || e.tabIndex < 0 || e.offsetParent === null) continue;
    if (e.type === 'radio' && e.name) {
      if (groups.has(e.name)) continue;
      groups.add(e.name);
      const checked = document.querySelector(`input[type=radio][name="${e.name}"]:checked`);
      if (checked) { out.push(all.indexOf(checked)); continue; }
    }
    out.push(all.indexOf(e));
  }
  return out;
}"""

_FOCUSED_JS = """() => {
  const e = document.activeElement;
  return e && e !== document.body ? [...document.querySelectorAll('*')].indexOf(e) : -1;
}"""

_NAME_JS = """(i) => { const e = [...document.querySelectorAll('*')][i];
  return e.tagName + ' ' + (e.id || e.getAttribute('href') || e.getAttribute('aria-label')
    || e.textContent || '').trim().slice(0, 50); }"""


def _tab_through(page: Page) -> tuple[list[int], set[int]]:
    """The page's focusable controls, and every control Tab gave the focus to (twice round)."""
    controls = page.evaluate(_CONTROLS_JS)
    page.locator("body").focus()
    seen: set[int] = set()
    for _ in range(2 * len(controls) + 5):
        page.keyboard.press("Tab")
        seen.add(page.evaluate(_FOCUSED_JS))
    return controls, seen


def _assert_every_control_reached(page: Page, where: str) -> None:
    controls, seen = _tab_through(page)
    assert len(controls) >= 3, f"{where}: only {len(controls)} controls"
    missed = [page.evaluate(_NAME_JS, i) for i in controls if i not in seen]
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
