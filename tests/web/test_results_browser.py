"""The Results page in a real browser: a PRBS trial run through the API, its list entry, its
Bode diagram (gain, phase, coherence on a logarithmic frequency axis) and a drag-zoom on a
signal plot that asks the server for that window at full resolution; a stretch trial's tracking
errors. Screenshots go to /tmp/shots-fc/."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Page, expect

from tests.server.live import prbs_protocol, stretch_protocol, wait_for
from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

SHOTS = Path("/tmp/shots-fc")


def _recover(console: Console) -> None:
    """After a trip: reset the fault, bring the arm back into range (unpowered after the trip,
    the shoulder may have sunk below it), wait until the station is ready again."""
    server = console.server
    with contextlib.suppress(AssertionError, TimeoutError):
        server.reset_fault_if_latched()
    with contextlib.suppress(AssertionError, TimeoutError):
        server.return_to_range()
    with contextlib.suppress(TimeoutError):
        wait_for(
            lambda: (s := server.status())["safety_state"] in ("OFF", "IDLE") and not s["faults"],
            10.0,
            "the station ready again",
        )


def _run(console: Console, code: str, protocol: dict[str, Any]) -> dict[str, str]:
    """Run ``protocol`` in a new session to its end; the trial's id and run. A trial the safety
    layer trips on the loaded, shared machine (a late tick of the not-real-time simulator:
    OVERRUN_STREAK) is run again after :func:`_recover`, at most three times; every trip is
    named if all four fail."""
    server = console.server
    client = server.api()
    sid = server.ready_session(code)
    pid = server.post("/protocols", json=protocol)["id"]
    trips: list[str] = []
    for attempt in range(4):
        if attempt:
            _recover(console)
        r = client.post(f"/sessions/{sid}/trials", json={"protocol_id": pid})
        if r.status_code != 201:
            trips.append(f"start refused: {r.status_code} {r.text[:300]}")
            continue
        tid = str(r.json()["id"])

        def ended(tid: str = tid) -> bool:
            return client.get(f"/trials/{tid}").json()["status"] not in ("starting", "running")

        wait_for(ended, 120.0, "the end of the trial")
        t = client.get(f"/trials/{tid}").json()
        if t["status"] == "completed":
            return {"id": tid, "run": str(t["run"])}
        trips.append(f"{t['status']}: {t['reason']} {t['faults']}")
    raise AssertionError(f"no run of {protocol['name']!r} completed: {trips}")


@pytest.fixture(scope="module")
def trials(console: Console) -> dict[str, dict[str, str]]:
    SHOTS.mkdir(parents=True, exist_ok=True)
    prbs = prbs_protocol("results prbs", 9.0)
    # 1 ms bits, so that the band reaches the loop's bandwidth (the helper's are 4 ms)
    prbs["blocks"][0] |= {"bit_period_s": 0.001, "periods": 8}
    out = {"prbs": _run(console, "RES-PRBS", prbs)}
    out["stretch"] = _run(console, "RES-STRETCH", stretch_protocol("results stretch", 5.0))
    return out


def _errors(page: Page) -> list[str]:
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    return errors


def test_the_results_list_links_to_a_trials_results(
    page: Page, console: Console, trials: dict[str, dict[str, str]]
) -> None:
    login(page, console, "viewer")  # (its first load's 401 of "who am I" is no error)
    errors = _errors(page)
    page.goto(console.url + "/#/results")
    run = trials["prbs"]["run"]
    link = page.get_by_role("link", name=f"Open results of results prbs run {run}")
    expect(link).to_be_visible()
    page.screenshot(path=str(SHOTS / "results-list.png"), full_page=True)
    link.click()
    expect(page.get_by_role("heading", name=f"Results: results prbs v1, run {run}")).to_be_visible()
    assert page.url.endswith(f"#/results/{trials['prbs']['id']}")
    assert errors == [], errors


def test_a_prbs_trial_shows_its_bode_diagram_and_zooms_at_full_resolution(
    page: Page, console: Console, trials: dict[str, dict[str, str]]
) -> None:
    login(page, console, "viewer")  # (its first load's 401 of "who am I" is no error)
    errors = _errors(page)
    page.goto(console.url + f"/#/results/{trials['prbs']['id']}")
    frf = page.get_by_role("article", name="Frequency response of q4")
    expect(frf).to_be_visible(timeout=15_000)
    # three plots, each a canvas; the legends name what they show
    for title in ("Gain, q4", "Phase, q4", "Coherence, q4"):
        chart = frf.get_by_role("img", name=title)
        expect(chart.locator("canvas")).to_have_count(1)
    legend = frf.locator(".u-legend").all_inner_texts()
    text = " ".join(legend)
    for word in ("gain (dB)", "phase (deg)", "coherence", "−3 dB bandwidth", "−90° bandwidth"):
        assert word in text, (word, text)
    expect(frf).to_contain_text("−3 dB bandwidth")
    # a logarithmic frequency axis: the cursor in the middle of the plot reads the geometric
    # mean of the band (~22 Hz for 1-500 Hz), not the arithmetic one (~250 Hz)
    gain = frf.get_by_role("img", name="Gain, q4")
    over = gain.locator(".u-over")
    over.scroll_into_view_if_needed()
    box = over.bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    x_value = gain.locator(".u-legend .u-series").first.locator(".u-value").inner_text()
    assert 10.0 < float(x_value) < 50.0, x_value
    frf.scroll_into_view_if_needed()
    frf.screenshot(path=str(SHOTS / "frf.png"))

    status = page.locator(".window")
    expect(status).to_contain_text("min/max-decimated")
    page.screenshot(path=str(SHOTS / "prbs-trial.png"), full_page=True)
    over = page.get_by_role("img", name="Torque q4").locator(".u-over")
    over.scroll_into_view_if_needed()
    box = over.bounding_box()
    assert box is not None
    with page.expect_response(lambda r: "/signals" in r.url and "t0_s=" in r.url) as got:
        y = box["y"] + box["height"] / 2
        page.mouse.move(box["x"] + box["width"] * 0.40, y)
        page.mouse.down()
        page.mouse.move(box["x"] + box["width"] * 0.45, y, steps=5)
        page.mouse.up()
    body = got.value.json()
    assert got.value.status == 200
    assert not body["decimated"] and body["rows_total"] == len(body["t_s"]) < 2000
    assert body["t_s"][1] - body["t_s"][0] == pytest.approx(0.001, abs=1e-6)
    expect(status).to_contain_text("at full resolution")
    time.sleep(0.3)  # the redraw
    page.get_by_role("img", name="Torque q4").screenshot(path=str(SHOTS / "zoomed.png"))
    page.get_by_role("button", name="Show the whole trial").click()
    expect(status).to_contain_text("Whole trial")
    # by keyboard: a typed window
    page.get_by_label("From (s)").fill("2")
    page.get_by_label("To (s)").fill("2.5")
    with page.expect_response(lambda r: "/signals" in r.url and "t0_s=2" in r.url) as got:
        page.get_by_label("To (s)").press("Enter")
    body = got.value.json()
    assert not body["decimated"] and body["rows_total"] == 501
    expect(status).to_contain_text("Window 2.000–2.500 s at full resolution")
    assert errors == [], errors


def test_a_stretch_trial_shows_its_tracking_errors(
    page: Page, console: Console, trials: dict[str, dict[str, str]]
) -> None:
    login(page, console, "viewer")  # (its first load's 401 of "who am I" is no error)
    errors = _errors(page)
    page.goto(console.url + f"/#/results/{trials['stretch']['id']}")
    table = page.get_by_role(
        "table", name="Reference against measured angle over the played program"
    )
    expect(table).to_be_visible(timeout=15_000)
    expect(table.get_by_role("row")).to_have_count(5)
    expect(table).to_contain_text("mrad")
    expect(page.get_by_role("img", name="Angle q4").locator("canvas")).to_have_count(1)
    page.screenshot(path=str(SHOTS / "stretch-trial.png"), full_page=True)
    assert errors == [], errors
