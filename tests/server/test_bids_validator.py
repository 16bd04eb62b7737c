"""The session bundle is valid BIDS: a real export (the API, a real simulated controller, a
completed trial) unzipped and checked by the official validator (``bids-validator-deno``, a
test dependency, run as a subprocess with its bundled schema: no network), its manifest by
``sha256sum -c``, and its Parquet's units and sampling rate."""

from __future__ import annotations

import collections
import hashlib
import io
import json
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from controller.control.station import CHANNELS
from server.core.config import Settings
from server.db.models import Protocol, Trial
from server.exports.bids import MANIFEST_NAME, SESSION_JSON, ExportTrial, export_session
from server.exports.bundle import _task_description
from server.trials.recording import TrialRecorder
from tests.server.conftest import Api
from tests.server.test_protocols_api import PRBS
from tests.server.test_trials_api import _finish, _protocol, _ready_session, _start, live_stack
from tests.server.trials.test_recording import _fake_recording

# The warnings the validator still gives, each for a fact the console does not hold (it may
# never invent one). Anything else, or more of them, fails the test.
ACCEPTED_WARNINGS = {
    # dataset_description.json
    ("JSON_KEY_RECOMMENDED", "HEDVersion"),  # no HED tags are used
    ("JSON_KEY_RECOMMENDED", "SourceDatasets"),  # raw data: it comes from no other dataset
    # _motion.json: the console has no setting for the institution, no serial number of the
    # exoskeleton (the station name is the software's), and records no instructions given to
    # the patient nor artefacts observed on them
    ("SIDECAR_KEY_RECOMMENDED", "InstitutionName"),
    ("SIDECAR_KEY_RECOMMENDED", "InstitutionAddress"),
    ("SIDECAR_KEY_RECOMMENDED", "InstitutionalDepartmentName"),
    ("SIDECAR_KEY_RECOMMENDED", "DeviceSerialNumber"),
    ("SIDECAR_KEY_RECOMMENDED", "Instructions"),
    ("SIDECAR_KEY_RECOMMENDED", "SubjectArtefactDescription"),
}
# Before the bundle was made valid (issue 14): 3 errors, 27 warnings.
MAX_WARNINGS = len(ACCEPTED_WARNINGS)


def _validator() -> str:
    here = Path(sys.executable).parent / "bids-validator-deno"
    found = str(here) if here.exists() else shutil.which("bids-validator-deno")
    assert found, "bids-validator-deno is a test dependency: pip install -e '.[test]'"
    return found


def validate(root: Path) -> list[dict[str, Any]]:
    """The validator's issues for the dataset at ``root`` (every row of every TSV read)."""
    r = subprocess.run(
        [_validator(), str(root), "--format", "json", "--max-rows", "-1", "--no-color"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
    )
    # exit code 0: valid; 16: errors found; anything else: the validator did not run
    assert r.returncode in (0, 16), (r.returncode, r.stderr[-2000:])
    issues: list[dict[str, Any]] = json.loads(r.stdout)["issues"]["issues"]
    return issues


def _by_severity(issues: list[dict[str, Any]], severity: str) -> list[tuple[str, str, str]]:
    return sorted(
        (i["code"], i.get("subCode") or "", i.get("location") or "")
        for i in issues
        if i["severity"] == severity
    )


@pytest.fixture
def bundle(settings: Settings, tmp_path: Path) -> Iterator[tuple[Path, dict[str, Any]]]:
    """A session exported over the API after a completed trial (with the CSV), unzipped."""
    with live_stack(settings) as live:
        s = _ready_session(live)
        p = _protocol(live, PRBS)
        t = _finish(live, _start(live, s["id"], p["id"]).json()["id"])
        assert t["status"] == "completed", (t["status"], t["reason"], t["trip"])
        r = live.client.post(
            f"/api/v1/sessions/{s['id']}/export",
            json={"csv": True},
            headers=live.as_role("clinician"),
        )
        assert r.status_code == 200, r.text
        users = {role: u.username for role, u in live.users.items()}
    root = tmp_path / "bundle"
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        zf.extractall(root)
    yield root, {"trial": t, "users": users}


def test_the_exported_bundle_passes_the_bids_validator(
    bundle: tuple[Path, dict[str, Any]],
) -> None:
    root, _ = bundle
    issues = validate(root)
    assert _by_severity(issues, "error") == []
    warnings = _by_severity(issues, "warning")
    unexpected = [w for w in warnings if (w[0], w[1]) not in ACCEPTED_WARNINGS]
    assert unexpected == [], unexpected
    assert len(warnings) <= MAX_WARNINGS, collections.Counter(w[:2] for w in warnings)


def test_the_bundle_keeps_its_record_manifest_and_metadata(
    bundle: tuple[Path, dict[str, Any]],
) -> None:
    root, got = bundle
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    # the manifest at the root lists every other file: sha256sum checks the unzipped bundle
    manifest = (root / MANIFEST_NAME).read_text().splitlines()
    assert sorted(line.split("  ", 1)[1] for line in manifest) == [
        f for f in files if f != MANIFEST_NAME
    ]
    r = subprocess.run(
        ["sha256sum", "--check", "--strict", MANIFEST_NAME],
        cwd=root,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert (root / ".bidsignore").read_text().split() == [MANIFEST_NAME]
    # the session's record, in sourcedata/ now (nothing at the root but BIDS's files)
    record = json.loads((root / SESSION_JSON).read_text())
    assert record["trials"][0]["status"] == "completed" and record["audit"]["head_seq"] > 0
    assert not (root / "session.json").exists()
    description = json.loads((root / "dataset_description.json").read_text())
    assert description["License"] and description["GeneratedBy"][0]["Version"]
    assert set(description["Authors"]) == {got["users"]["operator"], got["users"]["clinician"]}
    participants = json.loads((root / "participants.json").read_text())
    header = (root / "participants.tsv").read_text().splitlines()[0].split("\t")
    assert set(header) == set(participants)
    (sidecar,) = root.rglob("*_motion.json")
    meta = json.loads(sidecar.read_text())
    assert meta["Manufacturer"] and meta["ManufacturersModelName"].startswith("LIMPACT")
    assert meta["TaskDescription"] == PRBS["description"]
    assert meta["JNTANGChannelCount"] + meta["MISCChannelCount"] == meta["MotionChannelCount"]
    # the Parquet: every recorded channel with its unit, and the sampling rate
    (parquet,) = root.rglob("*_recording.parquet")
    schema = pq.read_schema(parquet)
    smeta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    assert float(smeta["sampling_frequency_hz"]) == 1000.0
    units = json.loads(smeta["units"])
    want = {"tick": "tick", "utc_s": "s", **{n: u for n, u in CHANNELS if n in units}}
    assert units == want and units["q_q1"] == "rad" and units["tau_meas_q4"] == "N m"
    for name in schema.names:
        assert (schema.field(name).metadata or {})[b"unit"].decode() == units[name]
    table = pq.read_table(parquet)
    utc = table.column("utc_s").to_numpy()
    effective = (table.num_rows - 1) / (utc[-1] - utc[0])  # below 1000 if the loop fell behind
    assert meta["SamplingFrequencyEffective"] == pytest.approx(effective, abs=1e-3)
    assert table.num_rows == got["trial"]["samples_recorded"]
    digest = hashlib.sha256(parquet.read_bytes()).hexdigest()
    assert f"{digest}  {parquet.relative_to(root)}" in manifest


def test_a_bundle_without_a_known_sex_or_birth_year_and_with_two_runs_is_valid(
    tmp_path: Path,
) -> None:
    """The console's sex 'unknown' is BIDS's n/a (it is no level of BIDS's), a missing year
    too; two runs of two tasks; one author."""
    rec = _fake_recording(tmp_path)
    out = export_session(
        tmp_path / "bundle.zip",
        subject="P-008",
        session="s2",
        trials=[
            ExportTrial(1, "elbow prbs", rec, [(0.5, 1.0, "torque_prbs 1.1")], {}, "PRBS"),
            ExportTrial(2, "shoulder stretch", rec, task_description="ramp_and_hold on q1"),
        ],
        session_metadata={"operator": "op1"},
        participant={"sex": "unknown", "year_of_birth": None},
        authors=["op1"],
    )
    root = tmp_path / "bundle"
    with zipfile.ZipFile(out["path"]) as zf:
        zf.extractall(root)
    assert (root / "participants.tsv").read_text().splitlines()[1].endswith("\tn/a\tn/a")
    issues = validate(root)
    assert _by_severity(issues, "error") == []
    codes = {(w[0], w[1]) for w in _by_severity(issues, "warning")}
    # one author only: the validator asks whether that is everyone (it is, here)
    assert codes - ACCEPTED_WARNINGS == {("TOO_FEW_AUTHORS", "")}


def test_a_protocol_without_a_description_is_described_by_its_blocks() -> None:
    body = {"blocks": [{"kind": "torque_prbs", "joints": ["q4"]}, {"kind": "rest", "joints": []}]}
    bare = Protocol(name="elbow prbs", version=2, description="", body=body)
    assert _task_description(bare) == (
        "protocol 'elbow prbs' v2: torque_prbs on q4; rest on no joint"
    )
    bare.description = "  torque PRBS on the elbow "
    assert _task_description(bare) == "torque PRBS on the elbow"
    assert _task_description(None) == ""


def test_a_trial_with_an_empty_recording_is_listed_not_exported(api: Api, tmp_path: Path) -> None:
    """BIDS allows no empty _motion.tsv (EMPTY_FILE): a trial stopped before its first sample
    is in sourcedata/session.json with the reason, not in the dataset, which stays valid."""
    s = api.session()
    p = _protocol(api, PRBS)
    data = Path(api.services.settings.data_dir)
    silent = data / "recordings" / s["id"] / "empty.arrows"
    TrialRecorder(_Silent(), silent, "empty").stop()
    full = data / "recordings" / s["id"] / "full.arrows"
    shutil.copy(_fake_recording(tmp_path), full)
    operator = api.user("operator")
    with api.services.db.writer() as db:
        for run, path in ((1, silent), (2, full)):
            db.add(
                Trial(
                    session_id=s["id"],
                    protocol_id=p["id"],
                    run=run,
                    status="aborted" if run == 1 else "completed",
                    started_by=operator.id,
                    mode="torque",
                    limits={},
                    n_samples=2500,
                    recording_path=str(path.relative_to(data)),
                )
            )
        db.commit()
    r = api.client.post(
        f"/api/v1/sessions/{s['id']}/export", json={}, headers=api.as_role("clinician")
    )
    assert r.status_code == 200, r.text
    root = tmp_path / "bundle"
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        zf.extractall(root)
    trials = {t["run"]: t for t in json.loads((root / SESSION_JSON).read_text())["trials"]}
    assert not trials[1]["in_bundle"] and "no samples" in trials[1]["export_error"]
    assert trials[2]["in_bundle"]
    assert [m.name.split("_run-")[1] for m in root.rglob("*_motion.tsv")] == ["2_motion.tsv"]
    assert _by_severity(validate(root), "error") == []


class _Silent:
    channel_names = tuple(n for n, _ in CHANNELS)

    def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        return np.empty(0, dtype=np.int64), np.empty((0, len(self.channel_names))), 0
