"""Refresh ``docs/screenshots/``: every page of the console, the 3D view and a trip, taken in
Debian's chromium from a real ``limpact serve`` with its simulated controller.

    .venv/bin/python -m tests.web.screenshots [--out docs/screenshots]

It makes the data the pages show through the API (a patient, a session with its fit and don
checklist, a short PRBS trial played to the end), then logs in as the admin and takes each
page at 1400 x 900. The last picture is a trip: an e-stop pressed from the banner.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import Page, sync_playwright

from tests.server.live import LiveServer, prbs_protocol, wait_for
from tests.web.conftest import CHROMIUM, CHROMIUM_ARGS, ROOT, WEB_DIST


def _shot(page: Page, out: Path, name: str, hash_path: str, settle_s: float = 1.5) -> Path:
    page.goto(page.url.split("#")[0] + hash_path)
    page.get_by_role("main").wait_for()
    page.wait_for_timeout(settle_s * 1000.0)
    path = out / f"{name}.png"
    page.screenshot(path=str(path))
    print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}", flush=True)
    return path


def take(out: Path) -> list[Path]:
    """Take every picture into ``out``; the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    with tempfile.TemporaryDirectory(prefix="limpact-shots-") as work:
        server = LiveServer(Path(work))
        password = server.add_user("admin", "admin")
        server.start()
        try:
            sid = server.ready_session("P-0042")
            proto = server.post("/protocols", json=prbs_protocol("Elbow PRBS 3 N m", 6.0))
            trial = server.post(f"/sessions/{sid}/trials", json={"protocol_id": proto["id"]})
            wait_for(
                lambda: (
                    server.api().get(f"/trials/{trial['id']}").json()["status"]
                    in ("completed", "failed", "aborted")
                ),
                60.0,
                "the trial's end",
            )
            url = f"http://127.0.0.1:{server.port}/"
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
                )
                page = browser.new_page(viewport={"width": 1400, "height": 900})
                page.goto(url)
                written.append(out / "login.png")
                page.get_by_label("User name").wait_for()
                page.screenshot(path=str(written[-1]))
                page.get_by_label("User name").fill("admin")
                page.get_by_label("Password").fill(password)
                page.get_by_role("button", name="Log in").click()
                page.get_by_role("navigation", name="Main").wait_for()
                for name, where in [
                    ("overview", "#/"),
                    ("patients", "#/patients"),
                    ("sessions", "#/sessions"),
                    ("session-fit", f"#/sessions/{sid}/fit"),
                    ("session-don", f"#/sessions/{sid}/don"),
                    ("session-protocol", f"#/sessions/{sid}/protocol"),
                    ("session-run", f"#/sessions/{sid}/run"),
                    ("protocols", "#/protocols"),
                    ("protocol-editor", "#/protocols/new"),
                    ("results", f"#/results/{trial['id']}"),
                    ("station", "#/station"),
                    ("viewer", "#/viewer"),
                    ("users", "#/users"),
                    ("audit", "#/audit"),
                ]:
                    written.append(_shot(page, out, name, where, 3.0 if "view" in name else 1.5))
                # a trip: the banner's STOP
                page.goto(url + "#/station")
                page.get_by_role("button", name="STOP").first.click()
                time.sleep(1.0)
                written.append(out / "trip.png")
                page.screenshot(path=str(written[-1]))
                browser.close()
        finally:
            server.stop()
    return written


def main(argv: list[str] | None = None) -> int:
    """Take the pictures; print each path."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    args = p.parse_args(argv)
    if not CHROMIUM.exists():
        p.error(f"no chromium at {CHROMIUM}: apt-get install -y chromium")
    if not (WEB_DIST / "index.html").is_file():
        p.error(f"no console build in {WEB_DIST}: run `npm ci && npm run build` in web/")
    take(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
