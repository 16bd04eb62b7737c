#!/usr/bin/env python3
"""A whole LIMPACT session scripted against the REST API, as a researcher would write it.

Waits until the console is ready (``GET /api/v1/health/ready``: the server up and its
controller attached; at most ``--ready-timeout`` seconds, default 60), logs in, creates a
(pseudonymised) patient, opens a session, records the fit, completes the don checklist, creates
a torque PRBS protocol for the elbow, validates it against the patient's fitted limits,
dry-runs it on the patient's simulated arm, runs it on the station, follows its progress with a
progress bar, exports the session as a BIDS-Motion bundle into ``--out`` and prints the
bundle's path as its last line.

The account needs the clinician role (patients and exports are clinician business; clinicians
may do what operators do). Usage::

    python examples/scripted_session.py --base-url http://127.0.0.1:8000 \\
        --username carl --password-file ~/.limpact-pw --out ./exports

``--base-url``, ``--username`` and the password also come from ``LIMPACT_URL``,
``LIMPACT_USER`` and ``LIMPACT_PASSWORD``. Exit codes: 0 done, 1 the server refused a step or
was not ready in time (the reason is printed), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import httpx

API = "/api/v1"

PROTOCOL: dict[str, Any] = {
    "name": "scripted elbow PRBS",
    "description": "torque PRBS on the elbow (q4) for joint impedance; 3 N m, 4 ms bits",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q4"],
            "amplitude_nm": 3.0,
            "prbs_bits": 10,
            "bit_period_s": 0.004,
            "periods": 1,
            "fade_in_s": 0.25,
            "fade_out_s": 0.25,
            "rest_after_s": 1.0,
            "repetitions": 2,
        }
    ],
    "seed": 1,
}
FIT = {  # measured on the patient, mm and kg
    "upper_arm_length_mm": 300,
    "forearm_length_mm": 240,
    "upper_arm_circumference_mm": 100,
    "forearm_circumference_mm": 80,
    "weight_support_fraction": 0.5,
}


class StepFailedError(RuntimeError):
    """The server refused a step; the message says which and why."""


def _detail(r: httpx.Response) -> str:
    try:
        body = r.json()
    except ValueError:
        return r.text[:300]
    detail = body.get("detail", body) if isinstance(body, dict) else body
    if isinstance(detail, list):  # 422: one line per problem
        return "; ".join(
            f"{d.get('field', '?')}: {d.get('msg', '')}" for d in detail if isinstance(d, dict)
        )
    return str(detail)


class Console:
    """A thin client of the LIMPACT API that raises :class:`StepFailedError` on refusals."""

    def __init__(self, base_url: str, timeout_s: float = 60.0) -> None:
        self.http = httpx.Client(base_url=base_url.rstrip("/") + API, timeout=timeout_s)

    def login(self, username: str, password: str) -> None:
        r = self.http.post("/auth/token", data={"username": username, "password": password})
        self._check(r, "log in")
        self.http.headers["Authorization"] = f"Bearer {r.json()['access_token']}"

    def _check(self, r: httpx.Response, step: str) -> httpx.Response:
        if r.status_code >= 400:
            raise StepFailedError(f"{step}: HTTP {r.status_code}: {_detail(r)}")
        return r

    def get(self, path: str, step: str) -> Any:
        return self._check(self.http.get(path), step).json()

    def post(self, path: str, step: str, **kw: Any) -> Any:
        return self._check(self.http.post(path, **kw), step).json()


def wait_ready(console: Console, timeout_s: float) -> None:
    """Wait until the console answers ready, retrying while the server is not up yet (a script
    started beside ``limpact serve``); :class:`StepFailedError` with the last reason after
    ``timeout_s``."""
    end = time.monotonic() + timeout_s
    waiting = False
    while True:
        try:
            r = console.http.get("/health/ready", timeout=2.0)
        except httpx.TransportError as exc:
            why = f"the server does not answer yet ({exc})"
        else:
            if r.status_code == 200:
                if waiting:
                    say(f"console ready (controller {r.json()['controller']})")
                return
            if r.status_code == 404:
                raise StepFailedError(
                    "GET /api/v1/health/ready answers 404: not a LIMPACT console at this URL, "
                    "or an older one without a readiness route"
                )
            why = _detail(r)
        if time.monotonic() >= end:
            raise StepFailedError(f"the console was not ready within {timeout_s:g} s: {why}")
        if not waiting:
            say(f"waiting up to {timeout_s:g} s for the console to be ready: {why}")
            waiting = True
        time.sleep(0.25)


def progress_bar(fraction: float, label: str, width: int = 30) -> None:
    """Draw a one-line progress bar on stderr."""
    done = round(width * max(0.0, min(1.0, fraction)))
    bar = "#" * done + "-" * (width - done)
    end = "\n" if fraction >= 1.0 else ""
    sys.stderr.write(f"\r[{bar}] {100 * fraction:5.1f}% {label:<40.40}{end}")
    sys.stderr.flush()


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run(console: Console, out_dir: Path) -> Path:
    """The session; returns the bundle's path."""
    code = f"EX-{uuid.uuid4().hex[:6].upper()}"
    patient = console.post(
        "/patients",
        "create the patient",
        json={
            "code": code,
            "birth_year": 1961,
            "sex": "female",
            "body_mass_kg": 68.0,
            "height_m": 1.67,
            "affected_side": "left",
            "diagnosis": "ischaemic stroke",
        },
    )
    say(f"patient {code}")
    session = console.post("/sessions", "open the session", json={"patient_id": patient["id"]})
    sid = session["id"]
    say(f"session {sid}")
    fit = console.post(f"/sessions/{sid}/fit", "record the fit", json=FIT)
    s = fit["settings"]
    say(f"fit: upper arm {s['upper_arm_setting_mm']} mm, forearm {s['forearm_setting_mm']} mm")
    checklist = console.post(
        f"/sessions/{sid}/checklists", "start the don checklist", json={"kind": "don"}
    )
    for step in checklist["steps"]:
        console.post(
            f"/sessions/{sid}/checklists/{checklist['id']}/steps/{step['key']}/confirm",
            f"confirm '{step['title']}'",
            json={},
        )
    ready = console.get(f"/sessions/{sid}/readiness", "read the readiness")
    if not ready["ready"]:
        raise StepFailedError("the session is not ready: " + "; ".join(ready["blocking"]))
    say("don checklist complete; session ready")
    protocol = console.post("/protocols", "create the protocol", json=PROTOCOL)
    say(f"protocol {protocol['name']!r} v{protocol['version']} ({protocol['duration_s']:.1f} s)")
    console.post(
        "/protocols/validate",
        "validate the protocol against the patient's limits",
        params={"session_id": sid},
        json=PROTOCOL,
    )
    dry = console.post(
        f"/protocols/{protocol['id']}/dry-run", "dry-run the protocol", json={"session_id": sid}
    )
    if dry["would_trip"]:
        raise StepFailedError(f"the dry-run predicts a safety trip: {dry['trip']}")
    peaks = ", ".join(f"{j['joint']} {j['peak_torque_nm']:.1f} N m" for j in dry["joints"])
    say(f"dry-run: no trip; peak torques {peaks} ({dry['wall_time_s']:.1f} s)")
    trial = console.post(
        f"/sessions/{sid}/trials", "start the trial", json={"protocol_id": protocol["id"]}
    )
    while True:
        p = console.get(f"/trials/{trial['id']}/progress", "follow the trial")
        label = f"{p['current_block'] or ''} {p['time_left_s']:.1f} s left"
        if p["status"] != "running":
            progress_bar(p["percent"] / 100.0, p["status"])
            if p["percent"] < 100.0:
                sys.stderr.write("\n")
            break
        progress_bar(p["percent"] / 100.0, label)
        time.sleep(0.25)
    t = console.get(f"/trials/{trial['id']}", "read the trial")
    if t["status"] != "completed":
        raise StepFailedError(f"the trial ended {t['status']}: {t['reason']}")
    say(f"trial {t['run']}: {t['samples_recorded']} samples recorded, {t['lost_samples']} lost")
    r = console.http.post(f"/sessions/{sid}/export", json={"csv": False})
    console._check(r, "export the session")
    name = r.headers.get("content-disposition", "").split("filename=")[-1].strip('"')
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / (name or f"session-{sid}.zip")
    path.write_bytes(r.content)
    say(f"bundle: {len(r.content) / 1e6:.1f} MB, sha256 {r.headers.get('x-bundle-sha256')}")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--base-url", default=os.environ.get("LIMPACT_URL"))
    ap.add_argument("--username", default=os.environ.get("LIMPACT_USER"))
    ap.add_argument("--password-file", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("."))
    ap.add_argument(
        "--ready-timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="how long to wait for the console to be ready (default 60)",
    )
    args = ap.parse_args(argv)
    if not args.ready_timeout >= 0:  # also NaN
        ap.error(f"--ready-timeout {args.ready_timeout} is not allowed: give 0 or more seconds")
    if not args.base_url or not args.username:
        ap.error("--base-url (or LIMPACT_URL) and --username (or LIMPACT_USER) are needed")
    if args.password_file is not None:
        try:
            password = args.password_file.read_text().rstrip("\r\n")
        except OSError as exc:
            ap.error(f"--password-file {str(args.password_file)!r} cannot be read: {exc.strerror}")
    elif os.environ.get("LIMPACT_PASSWORD"):
        password = os.environ["LIMPACT_PASSWORD"]
    else:
        ap.error("give --password-file or set LIMPACT_PASSWORD")
    console = Console(args.base_url)
    try:
        wait_ready(console, args.ready_timeout)
        console.login(args.username, password)
        path = run(console, args.out)
    except StepFailedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except httpx.HTTPError as exc:
        print(f"error: cannot reach {args.base_url}: {exc}", file=sys.stderr)
        return 1
    print(path.resolve())
    return 0


if __name__ == "__main__":
    sys.exit(main())
