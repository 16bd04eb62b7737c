"""Bad input in every form of the console, in a real browser: the field is marked
(``aria-invalid="true"``), its error (tied to it by ``aria-describedby``, so a screen reader
reads it with the field) names the bad value and what is allowed, nothing is stored half-way
(checked through the API), and once the value is corrected the form goes through and the error
is gone. Last, a lost connection during a submit: the server is killed, the form says so and
keeps what was typed, and after the restart the same form goes through without a reload.

The login form is the one form whose error names no value and no range, on purpose: a wrong
user name or password marks both fields with "wrong user name or password", without saying which
of the two is wrong (that would tell a stranger which user names exist).

Forms tested elsewhere: the new patient's height (test_workflow_browser.py), the protocol editor
with its block form (amplitude) and the new user (user name, test_admin_pages_browser.py), the
two new passwords that differ at the first login (test_first_login_browser.py).

Forms with no free input that can be bad, so no test here:

- the protocol library's filters: a text to search for (any text is a valid search, shown as
  "0 of n shown") and selects.
- the export of a session (ExportStep): a checkbox and a button.
- the run step's reset of a latched fault: its button stays disabled until the reason has the
  3 characters the server asks for (the hint tied to the field says so), so no bad reason can be
  sent; the abort's reason is optional free text of a button, not a form.

Screenshots of the field errors go to /tmp/shots-forms/.
"""

from __future__ import annotations

import re
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Locator, Page, expect

from tests.server.live import FIT, PATIENT, stretch_protocol, wait_for
from tests.web.conftest import Console
from tests.web.test_results_browser import _run as run_trial
from tests.web.test_smoke_browser import login

SHOTS = Path("/tmp/shots-forms")


def shot(page: Page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def api(console: Console) -> httpx.Client:
    """The server's own clinician client (re-made by a restart of the server)."""
    return console.server.api()


def tag() -> str:
    return secrets.token_hex(3).upper()


def assert_field_error(field: Locator, *texts: str | re.Pattern[str]) -> None:
    """The field is marked invalid and its accessible description (the elements its
    aria-describedby names) has every one of ``texts``."""
    expect(field).to_have_attribute("aria-invalid", "true")
    for text in texts:
        pattern = text if isinstance(text, re.Pattern) else re.compile(re.escape(text))
        expect(field).to_have_accessible_description(pattern)


def assert_no_field_error(field: Locator) -> None:
    expect(field).not_to_have_attribute("aria-invalid", "true")


def new_patient(console: Console, code: str) -> dict[str, Any]:
    return dict(console.server.post("/patients", json={**PATIENT, "code": code}))


@pytest.fixture
def errors(page: Page) -> Iterator[list[str]]:
    """The browser console's errors after the test's login (a CSP violation is one)."""
    found: list[str] = []
    page.on("console", lambda m: found.append(m.text) if m.type == "error" else None)
    yield found


def unexpected(errors: list[str]) -> list[str]:
    """The console errors but the failed requests the tests provoke (4xx refusals; the
    connection refused, and the stream's, while the server is down) and the 401 of the first
    load's "who am I"."""
    provoked = re.compile(
        r"Failed to load resource: (the server responded with a status of 4(01|04|09|22)"
        r"|net::ERR_CONNECTION_REFUSED)"
        r"|WebSocket connection to .* failed"
    )
    return [e for e in errors if not provoked.search(e)]


@pytest.fixture(scope="module")
def trial(console: Console) -> dict[str, str]:
    """A completed short trial (for the replay and the signal window)."""
    return run_trial(console, f"BI-T-{tag()}", stretch_protocol(f"bad input {tag()}", 3.0))


# --- the login ---------------------------------------------------------------------------------
def test_login_marks_both_fields_and_logs_nobody_in(
    page: Page, console: Console, errors: list[str]
) -> None:
    page.goto(console.url + "/")
    name, password = page.get_by_label("User name"), page.get_by_label("Password")
    name.fill("viewer")
    password.fill("not-the-password")
    page.get_by_role("button", name="Log in").click()
    for field in (name, password):
        assert_field_error(field, "wrong user name or password")
    assert page.request.get(console.url + "/api/v1/auth/me").status == 401  # no login
    password.fill(console.passwords["viewer"])
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()
    assert page.request.get(console.url + "/api/v1/auth/me").json()["username"] == "viewer"
    assert unexpected(errors) == [], errors


# --- patients: an edit ---------------------------------------------------------------------
def test_patient_edit_refuses_a_birth_year_and_keeps_the_record(
    page: Page, console: Console, errors: list[str]
) -> None:
    code = f"BI-P-{tag()}"
    p = new_patient(console, code)
    login(page, console, "clinician")
    page.goto(console.url + "/#/patients")
    page.get_by_label("Search (code or diagnosis)").fill(code)
    page.get_by_role("button", name=f"Edit {code}").click()
    year = page.get_by_label("Birth year")
    year.fill("1850")
    page.get_by_label("Diagnosis", exact=True).fill("changed with the bad year")
    page.get_by_role("button", name="Save changes").click()
    assert_field_error(year, "1850", "1900")
    expect(page.get_by_role("alert")).to_contain_text("Nothing was saved")
    shot(page, "patient-edit-birth-year")
    stored = api(console).get(f"/patients/{p['id']}").json()
    assert (stored["birth_year"], stored["diagnosis"]) == (1960, "ischaemic stroke"), stored
    year.fill("1958")
    page.get_by_role("button", name="Save changes").click()
    expect(page.get_by_role("status").filter(has_text="saved")).to_contain_text(code)
    stored = api(console).get(f"/patients/{p['id']}").json()
    assert (stored["birth_year"], stored["diagnosis"]) == (1958, "changed with the bad year")
    assert unexpected(errors) == [], errors


# --- patients: a new one's code -------------------------------------------------------------
def test_new_patient_refuses_a_code_in_words_and_stores_nothing(
    page: Page, console: Console, errors: list[str]
) -> None:
    before = api(console).get("/patients").json()["count"]
    login(page, console, "clinician")
    page.goto(console.url + "/#/patients")
    page.get_by_role("button", name="New patient").click()
    typed = {"Birth year": "1962", "Body mass (kg)": "68", "Height (m)": "1.66"}
    for label, value in typed.items():
        page.get_by_label(label, exact=True).fill(value)
    code = page.get_by_label("Code (pseudonym)", exact=True)
    code.fill("a")  # "a" is also in what is allowed (a-z): the value is still named
    page.get_by_role("button", name="Create patient").click()
    allowed = "3-32 characters: letters A-Z or a-z, digits, '.', '_' or '-', starting with a"
    assert_field_error(code, "“a”: not valid; allowed: " + allowed)
    expect(code).not_to_have_accessible_description(re.compile("should match pattern|A-Za-z0-9"))
    expect(page.get_by_role("alert")).to_contain_text("Nothing was saved")
    shot(page, "patient-new-code")
    assert api(console).get("/patients").json()["count"] == before
    good = f"BI-N-{tag()}"
    code.fill(good)
    page.get_by_role("button", name="Create patient").click()
    expect(page.get_by_role("status").filter(has_text="created")).to_contain_text(good)
    assert api(console).get("/patients").json()["count"] == before + 1
    assert unexpected(errors) == [], errors


# --- the first login's new password ---------------------------------------------------------
def test_first_login_refuses_a_short_new_password(
    page: Page, console: Console, errors: list[str]
) -> None:
    name = f"bi.{tag().lower()}"
    admin = httpx.post(
        f"{console.server.base}/auth/token",
        data={"username": "admin", "password": console.passwords["admin"]},
    ).json()["access_token"]
    auth = {"Authorization": f"Bearer {admin}"}
    made = httpx.post(
        f"{console.server.base}/users",
        json={"username": name, "role": "operator", "password": "one-time-pass-123"},
        headers=auth,
    ).json()
    page.goto(console.url + "/")
    page.get_by_label("User name").fill(name)
    page.get_by_label("Password", exact=True).fill("one-time-pass-123")
    page.get_by_role("button", name="Log in").click()
    new = page.get_by_label("New password", exact=True)
    new.fill("short")
    page.get_by_label("Repeat the new password").fill("short")
    page.get_by_role("button", name="Change the password and continue").click()
    # the length, never the password itself, and the least length allowed
    assert_field_error(new, "(5 characters)", re.compile(r"at least \d+ characters"))
    expect(new).not_to_have_accessible_description(re.compile("short"))
    shot(page, "first-login-short-password")
    after = httpx.get(f"{console.server.base}/users/{made['id']}", headers=auth).json()
    assert after["must_change_password"] is True  # not changed
    assert (
        httpx.post(
            f"{console.server.base}/auth/token", data={"username": name, "password": "short"}
        ).status_code
        == 401
    )
    new.fill("a-long-enough-password-1")
    page.get_by_label("Repeat the new password").fill("a-long-enough-password-1")
    page.get_by_role("button", name="Change the password and continue").click()
    expect(page.get_by_role("navigation", name="Main")).to_be_visible()
    after = httpx.get(f"{console.server.base}/users/{made['id']}", headers=auth).json()
    assert after["must_change_password"] is False
    assert unexpected(errors) == [], errors


# --- the audit log's filters ------------------------------------------------------------------
def test_audit_filter_refuses_a_user_name_and_shows_no_stale_rows(
    page: Page, console: Console, errors: list[str]
) -> None:
    login(page, console, "clinician")
    page.get_by_role("link", name="Audit log").click()
    rows = page.locator("table.rows tbody tr")
    expect(rows.first).to_be_visible()
    user = page.get_by_label("User name")
    user.fill("dr smith")
    page.get_by_role("button", name="Filter").click()
    assert_field_error(
        user,
        "“dr smith”: not valid; allowed: only letters A-Z or a-z, digits,",
        "up to 64 letters, digits and _ . : -",
    )
    expect(page.get_by_role("alert")).to_contain_text("A filter is not valid")
    expect(rows).to_have_count(0)  # not the unfiltered rows as if they matched
    shot(page, "audit-user-name")
    user.fill("clinician")
    page.get_by_role("button", name="Filter").click()
    expect(page.get_by_text(re.compile(r"Rows 1–\d+ of \d+, newest first"))).to_be_visible()
    assert_no_field_error(user)
    expect(page.get_by_role("alert")).to_have_count(0)
    users = set(page.locator("table.rows tbody td:nth-child(3)").all_inner_texts())
    assert users == {"clinician"}, users
    assert unexpected(errors) == [], errors


# --- the 3D view's replay ---------------------------------------------------------------------
def test_viewer_refuses_a_trial_id_and_stays_live(
    page: Page, console: Console, trial: dict[str, str], errors: list[str]
) -> None:
    page.set_viewport_size({"width": 1000, "height": 700})  # software WebGL: keep it small
    login(page, console, "viewer")
    page.goto(console.url + "/#/viewer")
    page.get_by_label("Replay a trial").check()
    field = page.get_by_label("Trial id")
    for bad, said in (("run 2", "“run 2” is not a trial id"), (str(_other_uuid()), "No trial")):
        field.fill(bad)
        page.get_by_role("button", name="Replay").click()
        assert_field_error(field, said, "the id of a recorded trial", "36 characters")
        if said == "No trial":
            shot(page, "viewer-trial-id")
        assert api(console).get("/viewer").json()["mode"] == "live"  # the view did not switch
    field.fill(trial["id"])
    page.get_by_role("button", name="Replay").click()
    expect(page.get_by_role("status").filter(has_text="Replaying trial")).to_contain_text(
        trial["id"]
    )
    assert_no_field_error(field)
    wait_for(lambda: api(console).get("/viewer").json()["mode"] == "replay", 15.0, "the replay")
    api(console).post("/viewer/live")
    assert unexpected(errors) == [], errors


def _other_uuid() -> str:
    """A well-formed trial id that no trial has."""
    return "00000000-0000-4000-8000-" + secrets.token_hex(6)


# --- the results page's signal window ---------------------------------------------------------
def test_signal_window_refuses_an_end_before_its_start(
    page: Page, console: Console, trial: dict[str, str], errors: list[str]
) -> None:
    login(page, console, "viewer")
    page.goto(console.url + f"/#/results/{trial['id']}")
    status = page.locator("p.window")
    expect(status).to_contain_text("Whole trial")
    start, end = page.get_by_label("From (s)"), page.get_by_label("To (s)")
    start.fill("2")
    end.fill("1")
    page.get_by_role("button", name="Show this window").click()
    assert_field_error(end, "t1_s=1", re.compile(r"allowed 2 < t1_s <= [\d.]+ s"))
    assert_no_field_error(start)
    expect(status).to_contain_text("Whole trial")  # the plots still show what they showed
    shot(page, "signals-window")
    end.fill("2.5")
    page.get_by_role("button", name="Show this window").click()
    expect(status).to_contain_text("Window 2.000–2.500 s at full resolution")
    assert_no_field_error(end)
    expect(page.locator("#err-signals-to")).to_have_count(0)
    assert unexpected(errors) == [], errors


# --- open a session ---------------------------------------------------------------------------
def test_new_session_refuses_long_notes_and_opens_none(
    page: Page, console: Console, errors: list[str]
) -> None:
    code = f"BI-S-{tag()}"
    p = new_patient(console, code)
    login(page, console, "operator")
    page.goto(console.url + "/#/sessions/new")
    page.get_by_label("Find the patient").fill(code)
    expect(page.get_by_label("Patient", exact=True).locator("option")).to_have_count(1)
    notes = page.get_by_label("Notes")
    notes.fill("x" * 4001)
    page.get_by_role("button", name="Open the session").click()
    assert_field_error(notes, "“xxxx", "at most 4000 characters", "Up to 4000 characters")
    expect(page.get_by_role("alert")).to_contain_text("No session was opened")
    assert api(console).get("/sessions", params={"patient_id": p["id"]}).json()["count"] == 0
    notes.fill("bad-input test")
    page.get_by_role("button", name="Open the session").click()
    expect(page).to_have_url(re.compile(r"#/sessions/[0-9a-f-]{36}/patient$"))
    got = api(console).get("/sessions", params={"patient_id": p["id"]}).json()
    assert [s["notes"] for s in got["data"]] == ["bad-input test"], got
    assert unexpected(errors) == [], errors


# --- the fit --------------------------------------------------------------------------------
@pytest.mark.parametrize("button", ["Preview the settings", "Record the fit"])
def test_fit_refuses_an_upper_arm_the_device_cannot_take(
    page: Page, console: Console, button: str, errors: list[str]
) -> None:
    p = new_patient(console, f"BI-F-{tag()}")
    sid = console.server.post("/sessions", json={"patient_id": p["id"]})["id"]
    login(page, console, "operator")
    page.goto(console.url + f"/#/sessions/{sid}/fit")
    for key, value in FIT.items():
        if key.endswith("_mm"):
            label = {
                "upper_arm_length_mm": "Upper-arm length (mm)",
                "forearm_length_mm": "Forearm length (mm)",
                "upper_arm_circumference_mm": "Upper-arm circumference (mm)",
                "forearm_circumference_mm": "Forearm circumference (mm)",
            }[key]
            page.get_by_label(label).fill(str(value))
    upper = page.get_by_label("Upper-arm length (mm)")
    upper.fill("400")
    page.get_by_role("button", name=button).click()
    assert_field_error(upper, "400", re.compile(r"261.338"))
    expect(page.get_by_role("alert")).to_contain_text("see the fields marked")
    if button == "Record the fit":
        shot(page, "fit-upper-arm")
    assert api(console).get(f"/sessions/{sid}/fits").json()["count"] == 0
    upper.fill("300")
    page.get_by_role("button", name=button).click()
    done = "preview, not recorded" if button.startswith("Preview") else "(recorded)"
    expect(page.get_by_role("heading", name=re.compile(re.escape(done)))).to_be_visible()
    assert_no_field_error(upper)
    expect(page.get_by_role("alert")).to_have_count(0)
    fits = api(console).get(f"/sessions/{sid}/fits").json()["count"]
    assert fits == (0 if button.startswith("Preview") else 1)
    assert unexpected(errors) == [], errors


# --- a skipped checklist step -------------------------------------------------------------------
def test_checklist_skip_needs_a_reason_of_three_characters(
    page: Page, console: Console, errors: list[str]
) -> None:
    srv = console.server
    p = new_patient(console, f"BI-C-{tag()}")
    sid = srv.post("/sessions", json={"patient_id": p["id"]})["id"]
    srv.post(f"/sessions/{sid}/fit", json=FIT)
    cl = srv.post(f"/sessions/{sid}/checklists", json={"kind": "don"})
    first = cl["steps"][0]
    login(page, console, "clinician")
    page.goto(console.url + f"/#/sessions/{sid}/don")
    page.get_by_role("button", name="Skip…").click()
    reason = page.get_by_label(re.compile(r"^Why is .* skipped\?"))
    reason.fill("ok")
    page.get_by_role("button", name="Skip the step").click()
    assert_field_error(reason, "“ok”", "at least 3 characters", "3 to 1000 characters")
    shot(page, "checklist-skip-reason")

    def step() -> dict[str, Any]:
        got = api(console).get(f"/sessions/{sid}/checklists").json()["data"][0]
        return dict(next(s for s in got["steps"] if s["key"] == first["key"]))

    assert step()["status"] == "pending"
    reason.fill("the beacon is broken; a second operator watches")
    page.get_by_role("button", name="Skip the step").click()
    expect(page.locator("ol.steps > li.skipped")).to_have_count(1)
    expect(page.get_by_text("Skip reason: the beacon is broken")).to_be_visible()
    assert step()["status"] == "skipped"
    assert unexpected(errors) == [], errors


# --- closing a session that was not doffed ------------------------------------------------------
def test_close_without_doff_needs_a_reason(page: Page, console: Console, errors: list[str]) -> None:
    sid = console.server.ready_session(f"BI-X-{tag()}")  # donned, never doffed
    login(page, console, "operator")
    page.goto(console.url + f"/#/sessions/{sid}/export")
    reason = page.get_by_label("Reason")
    page.get_by_role("button", name="Close the session").click()
    assert_field_error(reason, "no reason given", "allowed: a reason of 1 to 4000 characters")
    assert api(console).get(f"/sessions/{sid}").json()["status"] == "open"
    reason.fill("the patient left early; doffed on paper")
    page.get_by_role("button", name="Close the session").click()
    expect(page.get_by_text("The session was closed")).to_be_visible()
    after = api(console).get(f"/sessions/{sid}").json()
    assert after["status"] == "closed", after
    assert unexpected(errors) == [], errors


# --- a lost connection during a submit (last: it restarts the module's server) ---------------
def test_lost_connection_is_said_and_the_typed_form_goes_through_after(
    page: Page, console: Console, errors: list[str]
) -> None:
    code = f"BI-L-{tag()}"
    login(page, console, "clinician")
    expect(page.get_by_test_id("connection")).to_have_text("live", timeout=15_000)
    page.evaluate("() => { window.__noReload = 1; }")
    page.goto(console.url + "/#/patients")
    page.get_by_role("button", name="New patient").click()
    typed = {
        "Code (pseudonym)": code,
        "Birth year": "1962",
        "Body mass (kg)": "68",
        "Height (m)": "1.66",
        "Diagnosis": "haemorrhagic stroke",
    }
    for label, value in typed.items():
        page.get_by_label(label, exact=True).fill(value)
    console.server.kill()
    try:
        t0 = time.monotonic()
        page.get_by_role("button", name="Create patient").click()
        said = page.get_by_role("alert").filter(has_text="No answer from the console")
        expect(said).to_contain_text("What you typed is kept", timeout=5_000)
        dt = time.monotonic() - t0
        shot(page, "lost-connection")
        for label, value in typed.items():
            expect(page.get_by_label(label, exact=True)).to_have_value(value)
        expect(page.get_by_role("button", name="Create patient")).to_be_enabled()
    finally:
        console.server.start()
        console.server.reset_fault_if_latched()
    expect(page.get_by_test_id("connection")).to_have_text("live", timeout=20_000)
    page.get_by_role("button", name="Create patient").click()
    expect(page.get_by_role("status").filter(has_text="created")).to_contain_text(code)
    expect(said).to_have_count(0)
    got = api(console).get("/patients", params={"q": code}).json()
    assert got["count"] == 1 and got["data"][0]["height_m"] == 1.66, got
    assert page.evaluate("() => window.__noReload") == 1, "the page was reloaded"
    assert dt < 2.0, f"the lost connection was said after {dt:.2f} s"
    assert unexpected(errors) == [], errors
