"""The clinical workflow in a real browser, as a clinician, on the simulated controller.

A patient is created (a bad height first: the error shows at the field and nothing is
stored), a session opened, fitted (mm), donned step by step, a short stretch protocol picked,
validated and dry-run (with its plot), run to completion (the progress reaches 100 %), doffed,
exported (the zip arrives through the download link) and closed. A reload in the middle lands
on the same step with the server's state. Screenshots of every step go to /tmp/shots-fb/.
"""

from __future__ import annotations

import re
import secrets
import time
import zipfile
from pathlib import Path

from playwright.sync_api import Page, expect

from tests.server.live import stretch_protocol
from tests.web.conftest import Console
from tests.web.test_smoke_browser import login

SHOTS = Path("/tmp/shots-fb")


def shot(page: Page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def confirm_all(page: Page, kind: str) -> None:
    """Confirm every step of the open checklist, one after the other."""
    page.get_by_role("button", name=f"Start the {kind} checklist").click()
    steps = page.locator("ol.steps > li")
    expect(steps.first).to_be_visible()
    n = steps.count()
    assert n >= 3, f"the {kind} checklist has only {n} steps"
    for i in range(n):
        page.get_by_role("button", name=re.compile("^Confirm")).click()
        expect(page.locator("ol.steps > li.confirmed")).to_have_count(i + 1)
    expect(page.get_by_text(f"The {kind} checklist is complete.")).to_be_visible()


def start_trial(page: Page) -> None:
    """Start the trial in the run step; on the way, bring the arm back into range and reset a
    latched fault as the run step offers (the simulated arm sinks while unpowered, and on this
    shared machine a return or a trial may trip on OVERRUN_STREAK)."""
    start = page.get_by_role("button", name="Start the trial")
    progress = page.get_by_text("Trial progress: ")
    refused = page.get_by_role("alert").filter(has_text="The start was refused")
    back_or_not = page.get_by_role("status").filter(
        has_text=re.compile("The arm is back inside|The return has not ended")
    )
    ret = page.get_by_role("button", name="Bring the arm back into range")
    reset = page.get_by_role("button", name="Reset the fault")
    for attempt in range(8):
        if ret.is_visible():
            ret.click()
            expect(back_or_not).to_be_visible(timeout=30_000)
        elif start.is_enabled():
            start.click()
            expect(progress.or_(refused)).to_be_visible(timeout=20_000)
            if progress.is_visible():
                return
            expect(refused).to_contain_text("return_to_range")
            shot(page, f"07b-run-refused-{attempt}")
        elif reset.is_visible():
            page.get_by_label("Why the fault may be reset").fill("a trip on a loaded test machine")
            reset.click()
            done = page.get_by_text(re.compile("The fault is reset|The reset was refused"))
            expect(done).to_be_visible(timeout=15_000)
        else:
            expect(start.or_(ret).or_(reset)).to_be_visible()
            page.wait_for_timeout(500)  # the readiness is polled every 2 s
    raise AssertionError("the trial did not start")


def test_clinician_runs_a_session_end_to_end(page: Page, console: Console) -> None:
    t0 = time.monotonic()
    api = console.server.api()
    tag = secrets.token_hex(3)
    code = f"FB-{tag}"
    proto = console.server.post("/protocols", json=stretch_protocol(f"fb stretch {tag}", 3.0))
    login(page, console, "clinician")
    errors: list[str] = []  # after the login: the first load's GET /auth/me is a 401
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    # The login's end in view: with 100 s left the countdown line shows.
    page.evaluate(
        "() => { const e = JSON.parse(sessionStorage.getItem('limpact.expiry'));"
        " e.expiresAtMs = Date.now() + 100000;"
        " sessionStorage.setItem('limpact.expiry', JSON.stringify(e)); }"
    )
    page.reload()
    expect(page.get_by_role("status").filter(has_text="Your session ends in")).to_contain_text(
        re.compile(r"ends in (2 min|\d+ s)")
    )

    # --- a patient: a bad height (cm typed for m) is refused at the field, nothing stored
    page.goto(console.url + "/#/patients")
    page.get_by_role("button", name="New patient").click()
    page.get_by_label("Code (pseudonym)").fill(code)
    page.get_by_label("Birth year").fill("1961")
    page.get_by_label("Sex").select_option("female")
    page.get_by_label("Body mass (kg)").fill("71.5")
    page.get_by_label("Height (m)").fill("172")
    page.get_by_label("Diagnosis", exact=True).fill("ischaemic stroke")
    page.get_by_role("button", name="Create patient").click()
    height_error = page.locator("#err-p-height")
    expect(height_error).to_contain_text("2.3")
    expect(page.get_by_label("Height (m)")).to_have_attribute("aria-invalid", "true")
    shot(page, "01-patient-field-error")
    assert api.get("/patients", params={"q": code}).json()["count"] == 0
    page.get_by_label("Height (m)").fill("1.72")
    page.get_by_role("button", name="Create patient").click()
    expect(page.get_by_role("status").filter(has_text="created")).to_contain_text(code)
    stored = api.get("/patients", params={"q": code}).json()
    assert stored["count"] == 1 and stored["data"][0]["height_m"] == 1.72
    page.get_by_label("Search (code or diagnosis)").fill(code)
    expect(page.locator("table.list tbody tr")).to_have_count(1)
    shot(page, "02-patients")

    # --- open a session
    page.goto(console.url + "/#/sessions/new")
    page.get_by_label("Find the patient").fill(code)
    patient = page.get_by_label("Patient", exact=True)
    expect(patient.locator("option")).to_have_count(1)
    option = patient.locator("option").first
    expect(option).to_contain_text(code)
    patient.select_option(option.get_attribute("value"))
    page.get_by_role("button", name="Open the session").click()
    expect(page).to_have_url(re.compile(r"#/sessions/[0-9a-f-]{36}/patient$"))
    sid = page.url.split("#/sessions/")[1].split("/")[0]
    expect(page.get_by_role("heading", name="Patient", exact=True)).to_be_visible()
    shot(page, "03-session-patient")

    # --- fit in mm: preview, record
    page.get_by_role("button", name="Next: fit").click()
    page.get_by_label("Upper-arm length (mm)").fill("300")
    page.get_by_label("Forearm length (mm)").fill("240")
    page.get_by_label("Upper-arm circumference (mm)").fill("100")
    page.get_by_label("Forearm circumference (mm)").fill("80")
    page.get_by_role("button", name="Preview the settings").click()
    expect(page.get_by_role("heading", name=re.compile("preview, not recorded"))).to_be_visible()
    assert api.get(f"/sessions/{sid}/fits").json()["count"] == 0  # a preview records nothing
    page.get_by_role("button", name="Record the fit").click()
    expect(page.get_by_text("The fit is recorded.")).to_be_visible()
    expect(page.get_by_role("cell", name=re.compile(r"^\d+ mm$")).first).to_be_visible()
    shot(page, "04-fit")
    assert api.get(f"/sessions/{sid}/fits").json()["count"] == 1

    # --- a reload lands on the same step, with the server's state (the fit step done)
    page.reload()
    expect(page).to_have_url(re.compile(rf"#/sessions/{sid}/fit$"))
    expect(page.get_by_role("heading", name=re.compile(r"Settings \(recorded\)"))).to_be_visible()
    expect(page.get_by_role("link", name=re.compile(r"Fit\s*done"))).to_be_visible()
    expect(page.get_by_label("Upper-arm length (mm)")).to_have_value("300")

    # --- don checklist, every step with who and when
    page.get_by_role("button", name="Next: don checklist").click()
    confirm_all(page, "don")
    expect(page.locator("ol.steps .who").first).to_contain_text("done by clinician at")
    shot(page, "05-don")

    # --- protocol: pick, validate, dry-run (table and plot)
    page.get_by_role("button", name="Next: protocol").click()
    page.get_by_label("Protocol version").select_option(proto["id"])
    page.get_by_role("button", name="Validate against the patient").click()
    expect(page.get_by_text("✓ Valid")).to_be_visible()
    page.get_by_role("button", name="Dry-run in the simulator").click()
    expect(page.get_by_text("completed without a trip")).to_be_visible(timeout=30_000)
    expect(page.locator("figure.plot canvas").first).to_be_visible()
    expect(page.locator("figure.plot figcaption").first).to_contain_text("the patient's limits")
    shot(page, "06-protocol")

    # --- run to completion on the simulator
    page.get_by_role("button", name="Next: run this protocol").click()
    expect(page).to_have_url(re.compile(rf"#/sessions/{sid}/run\?protocol={proto['id']}$"))
    expect(page.get_by_role("button", name="Start the trial")).to_be_enabled(timeout=15_000)
    shot(page, "07-run-ready")
    runs = 0
    for _ in range(2):
        runs += 1
        start_trial(page)
        # a final verdict only (not the running trial's line)
        verdict = page.get_by_role("status").filter(
            has_text=re.compile(rf"Trial {runs}: (completed|tripped|aborted|failed|interrupted)\b")
        )
        expect(verdict).to_be_visible(timeout=40_000)
        if "completed" in verdict.inner_text():
            break
        # On this shared 2-core machine the simulated controller may miss its deadlines: a
        # trip on OVERRUN_STREAK alone (the run step shows it) is run again, once.
        shot(page, f"08b-run-tripped-{runs}")
        expect(verdict).to_contain_text(re.compile(r"tripped.*OVERRUN_STREAK"))
    expect(page.get_by_text("Trial progress: 100 %")).to_be_visible()
    expect(page.get_by_role("status").filter(has_text="completed")).to_be_visible()
    shot(page, "08-run-done")
    trials = api.get(f"/sessions/{sid}/trials").json()["data"]
    assert len(trials) == runs and trials[-1]["status"] == "completed", trials
    assert all(t["faults"] == ["OVERRUN_STREAK"] for t in trials[:-1]), trials

    # --- doff
    page.get_by_role("button", name="Next: doff checklist").click()
    confirm_all(page, "doff")
    shot(page, "09-doff")

    # --- export: the bundle through the download link, then close
    page.get_by_role("button", name="Next: export").click()
    page.get_by_role("button", name="Export the session").click()
    link = page.get_by_role("link", name=re.compile(r"^Save .+\.zip$"))
    expect(link).to_be_visible(timeout=60_000)
    expect(page.get_by_text(re.compile(r"^Received [\d.]+ (kB|MiB)"))).to_be_visible()
    with page.expect_download() as info:
        link.click()
    download = info.value
    assert download.suggested_filename.endswith(".zip")
    path = Path(download.path())
    assert path.stat().st_size > 10_000, path.stat().st_size
    assert zipfile.is_zipfile(path)
    with zipfile.ZipFile(path) as z:
        assert any(n.endswith(".parquet") for n in z.namelist()), z.namelist()[:20]
    shot(page, "10-export")
    page.get_by_role("button", name="Close the session").click()
    expect(page.get_by_text("The session was closed")).to_be_visible()
    expect(page.get_by_role("link", name=re.compile(r"Export & close\s*done"))).to_be_visible()
    for step in ("Fit", "Don", "Protocol", "Run", "Doff"):  # the stepper: all done
        expect(page.get_by_role("link", name=re.compile(rf"^\d?\W*{step}\s*done"))).to_be_visible()
    shot(page, "11-closed")
    assert api.get(f"/sessions/{sid}").json()["status"] == "closed"

    page.goto(console.url + "/#/sessions")
    expect(page.get_by_role("row").filter(has_text=code)).to_contain_text("closed")
    shot(page, "12-sessions")
    # No CSP violation and no failed request but the ones this test provokes: the 422 of the bad
    # height, and the 409 of a start refused for an arm out of range (if it happened).
    expected = re.compile(r"Failed to load resource: .* status of 4(22|09)")
    assert [e for e in errors if not expected.search(e)] == [], errors
    assert sum("status of 422" in e for e in errors) == 1, errors
    assert time.monotonic() - t0 < 120.0
