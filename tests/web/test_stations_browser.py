"""The Stations page: every station of the installation, read-only, for every role.

The console's own server registers its station; a second station's row is written beside it
through the same registry code (server/station/registry.py) a second server would run, on the
console's database, so the page shows two stations: one online, then the second stopped.
"""

from __future__ import annotations

import os
from pathlib import Path

from axe_playwright_python.sync_playwright import Axe
from playwright.sync_api import Page, expect

from server.core.config import Settings
from server.crud.stations import StationReport
from server.db.engine import Database
from server.station.registry import StationRegistry
from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

SHOTS = Path(os.environ.get("LIMPACT_SHOTS", "/tmp/shots-stations"))


def _other_station(console: Console) -> tuple[Database, StationRegistry]:
    settings = Settings(data_dir=console.server.data)
    db = Database.open(settings.sqlalchemy_url)
    report = StationReport(
        controller_alive=True,
        safety_state="ESTOP",
        mode="hold",
        latched_fault=True,
        faults=("ESTOP",),
        session_id=None,
        trial_id=None,
        operator_username="operator",
    )
    reg = StationRegistry(db, station="bench-2", backend="daq", report=lambda: report)
    assert reg.register()
    assert reg.refresh_once()
    reg.start()
    return db, reg


def test_stations_page_lists_every_station_read_only(page: Page, console: Console) -> None:
    errors: list[str] = []
    db, reg = _other_station(console)
    try:
        login(page, console, "viewer")  # the lowest role sees it
        # (the login page's own 401 from /auth/me before the login is not an error of the page)
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.get_by_role("link", name="Stations").click()
        expect(page.get_by_role("heading", name="Stations")).to_be_visible()
        own = page.get_by_role("row").filter(has_text=console.server.station)
        other = page.get_by_role("row").filter(has_text="bench-2")
        expect(own).to_contain_text("this console")
        expect(own).to_contain_text("Online")
        expect(other).to_contain_text("Online")
        expect(other).to_contain_text("ESTOP")
        expect(other).to_contain_text("fault latched")
        expect(page.get_by_text("2 of 2 stations online")).to_be_visible()
        # read-only: no button in the page itself (only the shell's log-out and banner)
        assert page.get_by_role("main").get_by_role("button").count() == 0
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "stations-two-online.png"), full_page=True)
        serious = [
            v["id"]
            for v in Axe().run(page).response["violations"]
            if v.get("impact") in ("serious", "critical")
        ]
        assert serious == []
        reg.stop()  # a clean stop: offline at the next refresh of the page (2 s)
        expect(other).to_contain_text("Offline (stopped)", timeout=6000)
        expect(page.get_by_text("1 of 2 stations online")).to_be_visible()
        page.screenshot(path=str(SHOTS / "stations-one-stopped.png"), full_page=True)
    finally:
        reg.stop()
        db.close()
    assert errors == []
