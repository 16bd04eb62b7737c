"""The safety banner in a real browser against a real server and its telemetry stream.

STOP by the button and by its shortcut (F2) shows the e-stop within 500 ms; a stopped
controller process (SIGSTOP) shows "Controller not responding" within 500 ms and clears after
SIGCONT and a reset; a server that goes away shows "Connection to the console lost" within 1 s
and clears by itself, without a reload, when the server is back.
"""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from pathlib import Path

import httpx
from playwright.sync_api import Locator, Page, expect

from tests.server.live import LiveServer, wait_for
from tests.web.conftest import Console

ESTOP_TEXT = re.compile(r"Emergency stop active|Fault ESTOP")


def login(page: Page, url: str, user: str, password: str) -> None:
    page.goto(url + "/")
    page.get_by_label("User name").fill(user)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()


def alarms(page: Page) -> Locator:
    return page.get_by_role("list", name="Active alarms")


#: Checks the alarm list every 10 ms in the page. Playwright's own ``expect`` polls after
#: 0.1, 0.35, 0.85 and 1.85 s, so it measured an alarm shown at 0.36 s as 0.85 s.
_SHOWN_JS = """([source]) => [...document.querySelectorAll('ul[aria-label="Active alarms"] li')]
    .some((li) => new RegExp(source).test(li.textContent) && li.getClientRects().length > 0)"""


def seconds_until_shown(
    page: Page, text: str | re.Pattern[str], t0: float, timeout_s: float = 5.0
) -> float:
    """Seconds from ``t0`` (``time.monotonic``) until an active alarm matching ``text`` (a
    plain text or a pattern) is visible, checked every 10 ms in the page itself."""
    source = text.pattern if isinstance(text, re.Pattern) else re.escape(text)
    page.wait_for_function(_SHOWN_JS, arg=[source], polling=10, timeout=timeout_s * 1000)
    return time.monotonic() - t0


def wait_live(page: Page) -> None:
    """The stream is up and the station is quiet (no high-priority alarm)."""
    expect(page.get_by_test_id("connection")).to_have_text("live", timeout=15_000)
    expect(alarms(page).locator(".alarm.high")).to_have_count(0, timeout=15_000)


def reset(console: Console) -> None:
    """Reset the test's e-stop. A reset leaves the arm unpowered, and on a server that has run
    for minutes the shoulder may have sunk close to its limit: the range stop then latches again
    within seconds, and the next reset goes through the return into range, which holds the arm
    powered inside the range."""
    for _ in range(3):
        console.server.reset_fault_if_latched()
        time.sleep(2.0)
        st = console.server.status()
        if st["safety_state"] not in ("FAULT", "ESTOP") and not st["faults"]:
            return


def test_banner_is_visible_and_sticky(page: Page, console: Console) -> None:
    login(page, console.url, "viewer", console.passwords["viewer"])
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    banner = page.get_by_role("banner", name="Safety banner")
    expect(banner).to_be_visible()
    stop = page.get_by_role("button", name=re.compile("^STOP"))
    expect(stop).to_be_visible()
    expect(stop).to_have_attribute("aria-keyshortcuts", "F2")
    wait_live(page)
    page.goto(console.url + "/#/station")
    page.mouse.wheel(0, 3000)
    expect(banner).to_be_in_viewport()  # sticky: still on screen after scrolling
    assert errors == [], errors  # no CSP violation, no failed request


def _press_and_time(page: Page, press: Callable[[], None]) -> float:
    t0 = time.monotonic()
    press()
    return seconds_until_shown(page, ESTOP_TEXT, t0)


def test_stop_button_and_shortcut_show_the_estop_in_500_ms(page: Page, console: Console) -> None:
    login(page, console.url, "viewer", console.passwords["viewer"])  # every role may STOP
    wait_live(page)
    try:
        stop = page.get_by_role("button", name=re.compile("^STOP"))
        dt_button = _press_and_time(page, lambda: stop.click())
        # what the server answered, in words
        expect(
            page.get_by_role("status").filter(has_text=re.compile(r"STOP (not )?delivered"))
        ).to_be_visible()
        reset(console)
        wait_live(page)
        # the shortcut works with the focus anywhere, here in the page body
        dt_key = _press_and_time(page, lambda: page.keyboard.press("F2"))
    finally:
        reset(console)
    wait_live(page)
    assert dt_button < 0.5, f"button: e-stop shown after {dt_button:.3f} s"
    assert dt_key < 0.5, f"F2: e-stop shown after {dt_key:.3f} s"


def test_stopped_controller_shows_not_responding_in_500_ms(page: Page, console: Console) -> None:
    token = httpx.post(
        f"{console.server.base}/auth/token",
        data={"username": "operator", "password": console.passwords["operator"]},
    ).json()["access_token"]
    status = httpx.get(
        f"{console.server.base}/status", headers={"Authorization": f"Bearer {token}"}
    ).json()
    pid = status["controller"]["pid"]
    assert isinstance(pid, int) and pid > 0, status
    login(page, console.url, "operator", console.passwords["operator"])
    wait_live(page)
    not_responding = alarms(page).get_by_text("Controller not responding")
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        dt = seconds_until_shown(page, "Controller not responding", t0)
        expect(not_responding).to_be_visible()
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_for(lambda: console.server.status()["alive"], 15.0, "the controller after SIGCONT")
    reset(console)
    expect(not_responding).to_have_count(0, timeout=5_000)
    assert dt < 0.5, f"'Controller not responding' shown after {dt:.3f} s"


def test_server_gone_shows_connection_lost_in_1_s_and_clears(page: Page, tmp_path: Path) -> None:
    server = LiveServer(tmp_path)
    password = server.add_user("viewer", "viewer")
    server.start()
    try:
        url = f"http://127.0.0.1:{server.port}"
        login(page, url, "viewer", password)
        wait_live(page)
        page.evaluate("() => { window.__noReload = 1; }")
        lost = alarms(page).get_by_text("Connection to the console lost")
        t0 = time.monotonic()
        server.kill()
        dt = seconds_until_shown(page, "Connection to the console lost", t0)
        expect(lost).to_be_visible()
        expect(page.get_by_test_id("connection")).to_have_text("LOST")
        server.start()
        server.reset_fault_if_latched()
        expect(lost).to_have_count(0, timeout=15_000)  # reconnected by itself
        expect(page.get_by_test_id("connection")).to_have_text("live")
        assert page.evaluate("() => window.__noReload") == 1, "the page was reloaded"
        assert dt < 1.0, f"'Connection to the console lost' shown after {dt:.3f} s"
    finally:
        server.stop()
