"""The 3D view in a real browser: the console's #/viewer page frames viser's page (proxied at
/viewer/), its canvas renders, and the pose moves while a trial moves the arm; then the same
trial replays through the page's form. Screenshots go to /tmp/shots-viewer/.

The viewer's own figures (scene updates per second, its CPU use) come from its ``--stats``
lines in ``<data>/viewer/viewer.log`` and are printed (``pytest -s``).
"""

from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image
from playwright.sync_api import Locator, Page, expect

from tests.server.live import stretch_protocol, wait_for
from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

SHOTS = Path("/tmp/shots-viewer")


def _pixels(element: Locator, name: str) -> np.ndarray:
    png = element.screenshot(path=str(SHOTS / name), timeout=30_000)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    """The fraction of the arm's part of the view whose colour changed: the frame's labels (the
    joint readouts on the left, the status text on top) are left out, since they change when a
    trial starts whether or not the arm moves."""
    rows, cols = a.shape[0], a.shape[1]
    region = (slice(rows // 4, rows), slice(int(cols * 0.42), cols))
    return float(np.mean(np.any(np.abs(a[region] - b[region]) > 24, axis=2)))


def _stats(console: Console) -> list[dict[str, float]]:
    log = (console.server.data / "viewer" / "viewer.log").read_text().splitlines()
    return [json.loads(line) for line in log if line.startswith("{")]


def test_the_3d_view_renders_and_follows_the_arm(page: Page, console: Console) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.set_viewport_size({"width": 1100, "height": 800})  # software WebGL: keep it small
    login(page, console, "viewer")
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(console.url + "/#/viewer")
    frame_el = page.locator('iframe[title^="3D view"]')
    expect(frame_el).to_be_visible(timeout=30_000)
    canvas = page.frame_locator('iframe[title^="3D view"]').locator("canvas").first
    expect(canvas).to_be_visible(timeout=60_000)
    expect(page.get_by_role("link", name="Open in its own tab")).to_have_attribute(
        "href", "/viewer/"
    )

    srv = console.server
    sid = srv.ready_session("VIEW-B1")
    time.sleep(8.0)  # the first frames (software rendering), the fit's lengths and limits
    before = _pixels(frame_el, "live-before.png")
    proto = srv.post("/protocols", json=stretch_protocol("view stretch", 8.0))
    trial = srv.start_trial(sid, proto["id"])
    wait_for(
        lambda: srv.api().get(f"/trials/{trial['id']}").json()["status"] == "running",
        30.0,
        "the trial to run",
    )
    # The program first moves the arm to its start pose (>= 1 s) and holds it 0.5 s; then the
    # elbow ramps out 20 deg, holds 0.5 s and comes back every 1.67 s. Shots are taken until one
    # shows the arm moved, for as long as the trial runs: a fixed schedule of shots once fell
    # wholly in the lead-in on a loaded machine (all five showed the elbow at 79-80 deg).
    moved, k = 0.0, 0
    deadline = time.monotonic() + 20.0
    while moved <= 0.005 and time.monotonic() < deadline:
        time.sleep(0.3)
        k += 1
        shot = _pixels(frame_el, f"live-during-{k}.png")
        moved = max(moved, _changed_fraction(before, shot))
        if srv.api().get(f"/trials/{trial['id']}").json()["status"] not in ("running",):
            break
    _pixels(frame_el, "viewer.png")
    print(f"pixels changed while the arm moves: {moved:.3f} (after {k} shots)")
    assert moved > 0.005, moved  # the arm (a few % of the image) moved

    done = wait_for(
        lambda: (
            (t := srv.api().get(f"/trials/{trial['id']}").json())["status"]
            not in ("running", "starting")
            and t
        ),
        60.0,
        "the trial's end",
    )
    # completed; or tripped (OVERRUN_STREAK: the non-real-time test controller on a shared
    # 2-core machine beside chromium's software WebGL): either way there is a recording
    assert done["status"] in ("completed", "tripped"), done
    assert done["samples_recorded"], done
    watched = [s for s in _stats(console) if s["clients"] > 0]
    print("viewer figures while watched:", watched[-4:])
    assert watched and max(s["updates_per_s"] for s in watched) > 10.0, watched
    assert max(s["cpu_pct"] for s in watched) < 90.0, watched

    # the replay of the same trial, through the page's own form
    page.get_by_label("Replay a trial").check()
    page.get_by_label("Trial id").fill(trial["id"])
    page.get_by_role("button", name="Replay").click()
    expect(page.locator('iframe[title*="replay"]')).to_be_visible(timeout=30_000)
    inner = page.frame_locator('iframe[title^="3D view"]')
    expect(inner.locator("canvas").first).to_be_visible(timeout=60_000)
    expect(inner.get_by_text("time (s)").first).to_be_visible(timeout=30_000)
    time.sleep(2.0)
    page.locator('iframe[title^="3D view"]').screenshot(
        path=str(SHOTS / "replay.png"), timeout=30_000
    )
    page.get_by_label("Live station").check()
    wait_for(lambda: srv.api().get("/viewer").json()["mode"] == "live", 10.0, "live again")
    csp = [e for e in errors if "Content Security Policy" in e or "Refused" in e]
    assert csp == [], csp
