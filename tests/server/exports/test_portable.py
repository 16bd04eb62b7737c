"""``limpact export`` / ``limpact import`` (server/exports/portable/) on SQLite and PostgreSQL.

A source installation is filled through the API (patients, sessions, fits, don checklists,
notes) plus protocol and trial rows written directly with real recordings
(:class:`server.trials.recording.TrialRecorder`); archives are checked row by row and byte by byte
after a round trip, and every refusal is checked to leave the target as it was.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
import struct
import sys
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr
from sqlalchemy import func, select

from controller.control.station import CHANNELS
from server.app import create_app
from server.core.security import Passwords
from server.db.engine import Database
from server.db.models import (
    AuditEntry,
    Base,
    Protocol,
    RecordingChunk,
    RecordingStore,
    Trial,
    User,
    utcnow,
)
from server.domain import audit
from server.domain.checklists import DON_TEMPLATE
from server.exports.bids import SESSION_JSON
from server.exports.portable import (
    IMPORTED_PASSWORD_HASH,
    TABLES,
    PortableError,
    Progress,
    export_archive,
    import_archive,
)
from server.trials import chunks
from server.trials.chunks import read_stored, stored_state
from server.trials.recording import TrialRecorder
from tests.server.conftest import (
    FIT,
    PG,
    Api,
    _empty_postgres,
    drop_postgres_database,
    make_settings,
    new_postgres_database,
)

NAMES = [n for n, _ in CHANNELS]
TARGET_SECRET = "target-installation-secret-" + "x" * 20
TARGET_KEY = audit.audit_key(TARGET_SECRET)


# -- fixtures ------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def postgres_target_base(postgres_server: str) -> Iterator[str]:
    """A second PostgreSQL database (the target of an import), migrated, for the session."""
    url = new_postgres_database(postgres_server, "_target")
    yield url
    drop_postgres_database(postgres_server, url)


@pytest.fixture
def target_url(
    db_url: str, tmp_path: Path, sqlite_template: Path, request: pytest.FixtureRequest
) -> str:
    """An empty migrated database of the same kind as ``db_url``."""
    if db_url.startswith("sqlite"):
        path = tmp_path / "target.db"
        shutil.copy(sqlite_template, path)
        return f"sqlite:///{path}"
    url: str = request.getfixturevalue("postgres_target_base")
    _empty_postgres(url)
    return url


@pytest.fixture
def target(target_url: str) -> Iterator[Database]:
    db = Database.open(target_url)
    yield db
    db.close()


# -- a populated source --------------------------------------------------------------------------


class _FakeSource:
    """One batch of ``n`` samples, then nothing (what TrialRecorder drains)."""

    channel_names = tuple(NAMES)

    def __init__(self, n: int, phase: float) -> None:
        self.n, self.phase, self.done = n, phase, False

    def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        if self.done:
            return np.empty(0, dtype=np.int64), np.empty((0, len(NAMES))), 0
        self.done = True
        ticks = np.arange(self.n, dtype=np.int64)
        s = np.zeros((self.n, len(NAMES)))
        t = ticks / 1000.0
        for j in range(4):
            s[:, NAMES.index(f"q_q{j + 1}")] = 0.5 + 0.1 * np.sin(
                2 * np.pi * (j + 1) * t + self.phase
            )
        s[:, NAMES.index("utc_s")] = 1.7e9 + t
        return ticks, s, 0


def _record(data_dir: Path, rel: str, trial_id: str, n: int, phase: float) -> tuple[str, int]:
    rec = TrialRecorder(_FakeSource(n, phase), data_dir / rel, trial_id)
    rec.drain_once()
    stats = rec.stop()
    assert stats.sha256 is not None
    return stats.sha256, stats.bytes


def _populate(api: Api, data_dir: Path) -> dict[str, Any]:
    """Two patients with a session each (fit, don checklist, a note, two trials with
    recordings); a custom protocol made by ``admin``."""
    admin = api.user("admin", name="admin")
    op = api.as_role("operator")
    operator = api.users["operator"]
    with api.services.db.writer() as s:
        builtin = s.execute(select(Protocol).where(Protocol.builtin.is_(True))).scalars().first()
        assert builtin is not None
        custom = Protocol(
            name="custom-steps",
            version=1,
            description="made for the test",
            kind="torque",
            body={"name": "custom-steps", "blocks": [{"kind": "rest", "duration_s": 1.0}]},
            duration_s=1.0,
            locked=True,
            created_by=admin.id,
        )
        s.add(custom)
        s.commit()
        protocol_ids = [builtin.id, custom.id]
    out: dict[str, Any] = {"patients": [], "sessions": [], "trials": {}, "admin_id": admin.id}
    for i in range(2):
        p = api.patient(notes=f"patient {i}")
        sess = api.session(p["id"])
        sid = sess["id"]
        r = api.client.post(f"/api/v1/sessions/{sid}/fit", json=FIT, headers=op)
        assert r.status_code == 201, r.text
        r = api.client.post(f"/api/v1/sessions/{sid}/checklists", json={"kind": "don"}, headers=op)
        assert r.status_code == 201, r.text
        cl = r.json()
        for step in DON_TEMPLATE.steps:
            url = f"/api/v1/sessions/{sid}/checklists/{cl['id']}/steps/{step.key}/confirm"
            assert api.client.post(url, json={}, headers=op).status_code == 200
        r = api.client.post(
            f"/api/v1/sessions/{sid}/events",
            json={"kind": "note", "text": f"note {i} \u00e9"},
            headers=op,
        )
        assert r.status_code == 201, r.text
        with api.services.db.writer() as s:
            for run, protocol_id in enumerate(protocol_ids, start=1):
                t = Trial(
                    session_id=sid,
                    protocol_id=protocol_id,
                    run=run,
                    status="completed",
                    reason="the program played to its end",
                    faults=[],
                    started_by=operator.id,
                    started_at=utcnow(),
                    ended_at=utcnow(),
                    seed=7 * run,
                    mode="torque",
                    limits={"torque_limit_nm": [10.0, 10.0, 5.0, 8.0], "power_limit_w": 20.0},
                    events=[{"onset_s": 0.0, "duration_s": 0.3, "kind": "rest", "label": "r"}],
                    n_samples=300 + 50 * run,
                    recording_path="",
                )
                s.add(t)
                s.flush()
                t.recording_path = f"recordings/{sid}/{t.id}.arrows"
                sha, size = _record(data_dir, t.recording_path, t.id, t.n_samples, i + 0.1 * run)
                t.samples_recorded = t.n_samples
                t.lost_samples = 0
                t.recording_complete = True
                t.recording_sha256 = sha
                t.recording_bytes = size
                out["trials"][t.id] = (sid, t.recording_path)
            s.commit()
        out["patients"].append(p)
        out["sessions"].append(sid)
    return out


def _dump(db: Database) -> dict[str, list[dict[str, Any]]]:
    """Every row of every exported table, by primary key."""
    out: dict[str, list[dict[str, Any]]] = {}
    with db.engine.connect() as c:
        for name in TABLES:
            t = Base.metadata.tables[name]
            rows = c.execute(select(t).order_by(*t.primary_key.columns)).mappings()
            out[name] = [dict(r) for r in rows]
    return out


def _files(root: Path) -> dict[str, bytes]:
    base = root / "recordings"
    if not base.exists():
        return {}
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(base.rglob("*")) if p.is_file()
    }


def _originals(db: Database) -> list[dict[str, Any]]:
    with db.reader() as s:
        rows = s.execute(
            select(AuditEntry).where(AuditEntry.action == "audit.imported").order_by(AuditEntry.seq)
        ).scalars()
        return [json.loads(r.after_json or "null") for r in rows]


def _last_entry(db: Database, action: str) -> AuditEntry:
    with db.reader() as s:
        q = select(AuditEntry).where(AuditEntry.action == action)
        entry = s.execute(q.order_by(AuditEntry.seq.desc())).scalars().first()
    assert entry is not None, f"no audit row {action}"
    return entry


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _rewrite(
    src: Path,
    dst: Path,
    change: Callable[[dict[str, bytes]], None],
    *,
    fix_checksums: bool,
) -> None:
    """Copy an archive, changing its members; with ``fix_checksums`` the manifest is made to
    match the changed members (a consistent archive with bad content)."""
    with zipfile.ZipFile(src) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    change(members)
    if fix_checksums:
        manifest = json.loads(members["manifest.json"])
        for name in manifest["members"]:
            data = members[name]
            manifest["members"][name] = {
                "sha256": hashlib.sha256(data).hexdigest(),
                "bytes": len(data),
            }
        members["manifest.json"] = json.dumps(manifest).encode()
    with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def _jsonl(data: bytes) -> list[dict[str, Any]]:
    return [json.loads(line) for line in data.decode().splitlines() if line]


def _to_jsonl(rows: list[dict[str, Any]]) -> bytes:
    return "".join(json.dumps(r) + "\n" for r in rows).encode()


@pytest.fixture
def source(api: Api) -> tuple[Api, Path, dict[str, Any]]:
    data_dir = api.services.settings.data_dir
    return api, data_dir, _populate(api, data_dir)


# -- tests ---------------------------------------------------------------------------------------


def test_round_trip_copies_every_row_and_every_recording_byte(
    source: tuple[Api, Path, dict[str, Any]], target: Database, tmp_path: Path
) -> None:
    api, data_dir, _ = source
    db, key = api.services.db, api.services.audit_key
    before = _dump(db)
    seen: list[Progress] = []
    out = tmp_path / "all.zip"
    result = export_archive(db=db, key=key, data_dir=data_dir, out=out, progress=seen.append)
    assert result.sha256 == _sha(out) and result.bytes == out.stat().st_size
    assert result.counts["patients"] == 2 and result.counts["trials"] == 4
    assert result.recordings == 4 and not result.missing_recordings and result.source_chain_ok
    assert out.stat().st_mode & 0o077 == 0  # patient data: owner only
    assert Progress("exporting", "trials", 4, 4, "rows") in seen
    last = [p for p in seen if p.item == "recordings"][-1]
    assert last.unit == "bytes" and last.done == last.total == result.recording_bytes > 0
    exported = _last_entry(db, "database.export")
    assert exported.target_id == result.sha256
    assert json.loads(exported.after_json or "{}")["counts"] == result.counts

    target_dir = tmp_path / "target-data"
    imported = import_archive(db=target, key=TARGET_KEY, data_dir=target_dir, archive=out)
    assert imported.archive_sha256 == result.sha256 and imported.recordings == 4
    after = _dump(target)
    for name in TABLES:
        if name in ("audit_log", "users"):
            continue
        assert after[name] == before[name], name
    strip = [{k: v for k, v in u.items() if k != "password_hash"} for u in before["users"]]
    assert [{k: v for k, v in u.items() if k != "password_hash"} for u in after["users"]] == strip
    assert {u["password_hash"] for u in after["users"]} == {IMPORTED_PASSWORD_HASH}
    assert _files(target_dir) == _files(data_dir) and len(_files(target_dir)) == 4

    # The target's own chain verifies; the original rows are kept verbatim and still verify
    # with the source's key, in their original chain.
    with target.reader() as s:
        assert audit.verify(session=s, key=TARGET_KEY).ok
    originals = _originals(target)
    assert [o["source_seq"] for o in originals] == [r["seq"] for r in before["audit_log"]]
    prev = audit.GENESIS_HASH
    for o in originals:
        e = AuditEntry(**{k: o[k] for k in o if k not in ("source_seq", "row_hash")})
        assert audit.row_hash(key, e) == o["row_hash"] and e.prev_hash == prev
        prev = o["row_hash"]
    assert audit.row_hash(TARGET_KEY, e) != o["row_hash"]  # why they are not re-used as they are
    summary = json.loads(_last_entry(target, "database.import").after_json or "{}")
    assert _last_entry(target, "database.import").target_id == result.sha256
    assert summary["source"]["audit_head_hash"] == prev  # the source's head at export
    assert summary["counts"] == result.counts and summary["users_created"]


@pytest.fixture
def other_kind(db_url: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Database]:
    """An empty database of the other kind (SQLite for a PostgreSQL source, and back); where
    there is no PostgreSQL (no LIMPACT_TEST_POSTGRES_URL and no server binaries: tests/server/
    conftest.py), a second SQLite file: the archive still has to move between two databases."""
    if db_url.startswith("sqlite") and PG.kind != "none":
        url: str = request.getfixturevalue("postgres_target_base")
        _empty_postgres(url)
    else:
        shutil.copy(request.getfixturevalue("sqlite_template"), tmp_path / "other.db")
        url = f"sqlite:///{tmp_path / 'other.db'}"
    db = Database.open(url)
    yield db
    db.close()


def test_an_archive_moves_between_sqlite_and_postgresql(
    source: tuple[Api, Path, dict[str, Any]], other_kind: Database, tmp_path: Path
) -> None:
    api, data_dir, _ = source
    before = _dump(api.services.db)
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    import_archive(db=other_kind, key=TARGET_KEY, data_dir=tmp_path / "t", archive=out)
    after = _dump(other_kind)
    for name in TABLES:
        if name not in ("audit_log", "users"):
            assert after[name] == before[name], name
    assert [u["id"] for u in after["users"]] == [u["id"] for u in before["users"]]
    with other_kind.reader() as s:
        assert audit.verify(session=s, key=TARGET_KEY).ok


def test_patient_filter_exports_only_that_patients_rows(
    source: tuple[Api, Path, dict[str, Any]], target: Database, tmp_path: Path
) -> None:
    api, data_dir, made = source
    db, key = api.services.db, api.services.audit_key
    keep, drop = made["patients"]
    everything = _dump(db)
    out = tmp_path / "one.zip"
    code = keep["code"].lower()  # codes match case-insensitively
    result = export_archive(db=db, key=key, data_dir=data_dir, out=out, patient_codes=[code])
    with zipfile.ZipFile(out) as zf:
        tables = {n: _jsonl(zf.read(f"tables/{n}.jsonl")) for n in TABLES}
        manifest = json.loads(zf.read("manifest.json"))
        recordings = sorted(n for n in zf.namelist() if n.startswith("recordings/"))
    assert manifest["filter"] == {"patients": [keep["code"]]}
    assert [p["id"] for p in tables["patients"]] == [keep["id"]]
    sid = made["sessions"][0]
    assert {s["id"] for s in tables["clinical_sessions"]} == {sid}
    for name in ("fits", "checklists", "session_events", "trials"):
        assert tables[name] and {r["session_id"] for r in tables[name]} == {sid}, name
    checklist_ids = {c["id"] for c in tables["checklists"]}
    assert len(tables["checklist_steps"]) == len(DON_TEMPLATE.steps)
    assert {st["checklist_id"] for st in tables["checklist_steps"]} == checklist_ids
    kept_trials = {t for t, (s, _) in made["trials"].items() if s == sid}
    assert {t["id"] for t in tables["trials"]} == kept_trials
    assert recordings == sorted(f"recordings/{t}.arrows" for t in kept_trials)
    assert {p["id"] for p in tables["protocols"]} == {t["protocol_id"] for t in tables["trials"]}
    # users: the operator (sessions, trials, steps) and admin (the custom protocol), nobody else
    referenced = {api.users["operator"].id, made["admin_id"]}
    assert {u["id"] for u in tables["users"]} == referenced
    assert all("password_hash" not in u for u in tables["users"])
    exported_ids = {r["id"] for n in TABLES if n != "audit_log" for r in tables[n]}
    assert tables["audit_log"] and {a["target_id"] for a in tables["audit_log"]} <= exported_ids
    assert not any(drop["id"] in json.dumps(a) for a in tables["audit_log"])
    assert result.counts == {n: len(tables[n]) for n in TABLES}

    import_archive(db=target, key=TARGET_KEY, data_dir=tmp_path / "t", archive=out)
    after = _dump(target)
    assert after["patients"] == [p for p in everything["patients"] if p["id"] == keep["id"]]
    assert after["trials"] == [t for t in everything["trials"] if t["id"] in kept_trials]
    assert len(_files(tmp_path / "t")) == 2

    with pytest.raises(PortableError, match="patient code 'NOPE-1' is not in the database"):
        export_archive(
            db=db, key=key, data_dir=data_dir, out=tmp_path / "x.zip", patient_codes=["NOPE-1"]
        )
    assert not (tmp_path / "x.zip").exists()


def test_import_into_a_non_empty_installation_is_refused_and_changes_nothing(
    source: tuple[Api, Path, dict[str, Any]], tmp_path: Path
) -> None:
    api, data_dir, _ = source
    db, key = api.services.db, api.services.audit_key
    out = tmp_path / "all.zip"
    export_archive(db=db, key=key, data_dir=data_dir, out=out)
    before, files = _dump(db), _files(data_dir)
    with pytest.raises(PortableError, match=r"not empty \(it has 2 patients, 2 clinical_sessions"):
        import_archive(db=db, key=key, data_dir=data_dir, archive=out)
    assert _dump(db) == before and _files(data_dir) == files


def test_a_corrupted_archive_is_refused_naming_the_member(
    source: tuple[Api, Path, dict[str, Any]], target: Database, tmp_path: Path
) -> None:
    api, data_dir, made = source
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    empty = _dump(target)

    def refused(archive: Path, match: str) -> None:
        with pytest.raises(PortableError, match=match):
            import_archive(db=target, key=TARGET_KEY, data_dir=tmp_path / "t", archive=archive)
        assert _dump(target) == empty and not (tmp_path / "t" / "recordings").exists()

    # a member's content changed, the manifest not: its checksum does not match
    bad = tmp_path / "bad.zip"

    def edit_patient(m: dict[str, bytes]) -> None:
        m["tables/patients.jsonl"] = m["tables/patients.jsonl"].replace(b"patient 0", b"patient X")

    _rewrite(out, bad, edit_patient, fix_checksums=False)
    refused(bad, r"archive member 'tables/patients.jsonl' is corrupted: .* the manifest says")

    # bytes flipped inside a stored recording (the zip's own CRC catches it first)
    raw = bytearray(out.read_bytes())
    trial_id = next(iter(made["trials"]))
    with zipfile.ZipFile(out) as zf:
        info = zf.getinfo(f"recordings/{trial_id}.arrows")
    assert info.compress_type == zipfile.ZIP_STORED  # recordings are not deflated again
    local = info.header_offset
    name_len, extra_len = struct.unpack("<HH", raw[local + 26 : local + 30])
    raw[local + 30 + name_len + extra_len + 100] ^= 0xFF
    flipped = tmp_path / "flipped.zip"
    flipped.write_bytes(bytes(raw))
    refused(flipped, rf"archive member 'recordings/{trial_id}.arrows' is corrupted")

    def drop_member(m: dict[str, bytes]) -> None:
        del m["tables/fits.jsonl"]

    _rewrite(out, bad, drop_member, fix_checksums=False)
    refused(bad, "archive member 'tables/fits.jsonl' is listed in the manifest but missing")

    def newer(m: dict[str, bytes]) -> None:
        manifest = json.loads(m["manifest.json"])
        manifest["schema_revision"] = "9999"
        m["manifest.json"] = json.dumps(manifest).encode()

    _rewrite(out, bad, newer, fix_checksums=False)
    refused(bad, "schema revision '9999', newer than .* upgrade the server")

    def future_format(m: dict[str, bytes]) -> None:
        manifest = json.loads(m["manifest.json"])
        manifest["format_version"] = 2
        m["manifest.json"] = json.dumps(manifest).encode()

    _rewrite(out, bad, future_format, fix_checksums=False)
    refused(bad, "format_version 2; this server reads versions 1-1")

    cut = tmp_path / "cut.zip"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size // 2])
    refused(cut, "is not a zip archive")


def _bad_recording_checksum(m: dict[str, bytes]) -> None:
    trials = _jsonl(m["tables/trials.jsonl"])
    trials[-1]["recording_sha256"] = "0" * 64  # the last one copied: the others are on disk
    m["tables/trials.jsonl"] = _to_jsonl(trials)


def _duplicate_step_position(m: dict[str, bytes]) -> None:
    steps = _jsonl(m["tables/checklist_steps.jsonl"])
    steps[1]["position"] = steps[0]["position"]
    steps[1]["checklist_id"] = steps[0]["checklist_id"]
    m["tables/checklist_steps.jsonl"] = _to_jsonl(steps)


def _escaping_path(m: dict[str, bytes]) -> None:
    trials = _jsonl(m["tables/trials.jsonl"])
    manifest = json.loads(m["manifest.json"])
    trials[0]["recording_path"] = "../outside.arrows"
    for r in manifest["recordings"]:
        if r["trial_id"] == trials[0]["id"]:
            r["recording_path"] = "../outside.arrows"
    m["tables/trials.jsonl"] = _to_jsonl(trials)
    m["manifest.json"] = json.dumps(manifest).encode()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (_bad_recording_checksum, r"the recording of trial .* has SHA-256 .* but the trial says"),
        (_duplicate_step_position, "the archive's rows do not fit the database"),
        (_escaping_path, "recording_path '../outside.arrows'; allowed: a relative path"),
    ],
    ids=["recording-checksum", "constraint", "path-escape"],
)
def test_a_failure_mid_import_leaves_the_target_unchanged(
    source: tuple[Api, Path, dict[str, Any]],
    target: Database,
    tmp_path: Path,
    change: Callable[[dict[str, bytes]], None],
    match: str,
) -> None:
    api, data_dir, _ = source
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    bad = tmp_path / "bad.zip"
    _rewrite(out, bad, change, fix_checksums=True)  # consistent checksums, bad content
    with target.writer() as s:  # a target with an admin and an audit trail of its own
        s.add(User(username="admin", role="admin", password_hash="x"))
        audit.append(session=s, key=TARGET_KEY, user=None, action="test.own", target_type="t")
        s.commit()
    before = _dump(target)
    target_dir = tmp_path / "t"
    with pytest.raises(PortableError, match=match):
        import_archive(db=target, key=TARGET_KEY, data_dir=target_dir, archive=bad)
    assert _dump(target) == before
    assert _files(target_dir) == {}  # the recordings copied before the failure are removed
    assert _chunk_rows(target) == []  # and nothing of them is in the database
    with target.reader() as s:
        assert s.execute(select(func.count()).select_from(RecordingStore)).scalar_one() == 0
    assert not (tmp_path / "outside.arrows").exists()
    with target.reader() as s:
        assert audit.verify(session=s, key=TARGET_KEY).ok


def test_export_stops_at_a_recording_that_does_not_match_its_trial(
    source: tuple[Api, Path, dict[str, Any]], tmp_path: Path
) -> None:
    api, data_dir, made = source
    trial_id, (_, rel) = next(iter(made["trials"].items()))
    path = data_dir / rel
    damaged = bytearray(path.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    path.write_bytes(bytes(damaged))
    out = tmp_path / "all.zip"
    with pytest.raises(PortableError, match=f"the recording of trial {trial_id} .* restore it"):
        export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    assert list(tmp_path.glob("*all.zip*")) == []
    with api.services.db.reader() as s:
        n = s.execute(select(AuditEntry).where(AuditEntry.action == "database.export")).first()
    assert n is None


def test_a_missing_recording_is_listed_and_its_trial_still_travels(
    source: tuple[Api, Path, dict[str, Any]], target: Database, tmp_path: Path
) -> None:
    api, data_dir, made = source
    trial_id, (_, rel) = next(iter(made["trials"].items()))
    (data_dir / rel).unlink()
    out = tmp_path / "all.zip"
    result = export_archive(
        db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out
    )
    assert [(m.trial_id, m.recording_path) for m in result.missing_recordings] == [(trial_id, rel)]
    assert result.recordings == 3
    import_archive(db=target, key=TARGET_KEY, data_dir=tmp_path / "t", archive=out)
    assert trial_id in {t["id"] for t in _dump(target)["trials"]}
    assert len(_files(tmp_path / "t")) == 3 and not (tmp_path / "t" / rel).exists()


def test_cli_export_and_import_exit_codes_progress_and_user_mapping(
    source: tuple[Api, Path, dict[str, Any]],
    target_url: str,
    db_url: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from controller.cli import main as limpact  # `limpact export|import` forwards to server.cli
    from server.cli import main

    api, data_dir, made = source
    for name, value in (("TIME_COST", "1"), ("MEMORY_KIB", "8"), ("PARALLELISM", "1")):
        monkeypatch.setenv(f"LIMPACT_ARGON2_{name}", value)
    monkeypatch.setenv("LIMPACT_DATABASE_URL", db_url)
    out = tmp_path / "all.zip"
    assert limpact(["export", "--out", str(out), "--data-dir", str(data_dir)]) == 0
    cap = capsys.readouterr()
    assert "exporting trials 4/4" in cap.err and "exporting recordings" in cap.err
    assert f"to {out}" in cap.out and _sha(out) in cap.out
    assert main(["export", "--out", str(out), "--data-dir", str(data_dir)]) == 2
    assert "exists; allowed: a file name not in use" in capsys.readouterr().err
    args = ["export", "--out", str(tmp_path / "x.zip"), "--patient", "zz-9", "--data-dir"]
    assert main([*args, str(data_dir)]) == 2
    assert capsys.readouterr().err.count("\n") == 1

    # The target: a new installation where `user add admin` ran (it stores the built-in
    # protocols, as `serve` does, and has its own admin).
    monkeypatch.setenv("LIMPACT_DATABASE_URL", target_url)
    # A command on a shared database never makes a key (docs/installation.md): give it one.
    monkeypatch.setenv("LIMPACT_SECRET_KEY", "target-installation-secret-" + "x" * 20)
    target_dir = tmp_path / "target-data"
    monkeypatch.setattr(sys, "stdin", io.StringIO("target-admin-pass\n"))
    assert main(["user", "add", "admin", "--role", "admin", "--data-dir", str(target_dir)]) == 0
    capsys.readouterr()
    assert limpact(["import", str(out), "--data-dir", str(target_dir)]) == 0
    cap = capsys.readouterr()
    assert "verifying archive" in cap.err and "importing trials 4/4" in cap.err
    assert "copying recordings" in cap.err and "importing audit_log" in cap.err
    assert "storing recordings" in cap.err
    assert "4 recordings stored in the database for every station" in cap.out
    assert "mapped to the existing accounts: admin" in cap.out
    assert "set them with: limpact user passwd NAME" in cap.out
    assert main(["audit", "verify", "--data-dir", str(target_dir)]) == 0
    assert "audit trail ok" in capsys.readouterr().out

    db = Database.open(target_url)
    try:
        with db.reader() as s:
            admin = s.execute(select(User).where(User.username == "admin")).scalar_one()
            custom = s.execute(select(Protocol).where(Protocol.name == "custom-steps")).scalar_one()
            operator = s.get(User, api.users["operator"].id)
        assert admin.id != made["admin_id"] and custom.created_by == admin.id
        assert Passwords(time_cost=1, memory_kib=8, parallelism=1).verify(
            admin.password_hash, "target-admin-pass"
        )  # the target's account is left as it was
        assert operator is not None and operator.password_hash == IMPORTED_PASSWORD_HASH
        target_protocols = {(r["name"], r["version"], r["id"]) for r in _dump(db)["protocols"]}
        source_protocols = {
            (r["name"], r["version"], r["id"]) for r in _dump(api.services.db)["protocols"]
        }
        assert target_protocols == source_protocols  # the built-ins were replaced by the archive's
    finally:
        db.close()
    assert _files(target_dir) == _files(data_dir)

    # the same archive again: nothing imported twice, nothing left to store (exit 0)
    db = Database.open(target_url)
    rows, chunks = _dump(db), _chunk_rows(db)
    assert len({c[0] for c in chunks}) == 4
    assert main(["import", str(out), "--data-dir", str(target_dir)]) == 0
    assert "was imported here before: nothing imported again; stored 0 of its 4" in (
        capsys.readouterr().out
    )
    assert _dump(db) == rows and _chunk_rows(db) == chunks
    # another archive is refused: exit 2, one line, nothing changed
    one = tmp_path / "one.zip"
    export_archive(
        db=api.services.db,
        key=api.services.audit_key,
        data_dir=data_dir,
        out=one,
        patient_codes=[made["patients"][0]["code"]],
    )
    assert main(["import", str(one), "--data-dir", str(target_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("limpact: error: the target installation is not empty")
    assert _dump(db) == rows and err.count("\n") == 1
    db.close()
    assert main(["import", str(tmp_path / "nope.zip"), "--data-dir", str(target_dir)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_the_package_re_exports_each_direction() -> None:
    import server.exports.portable as portable
    from server.exports.portable import export, importer, manifest

    assert portable.export_archive is export.export_archive
    assert portable.import_archive is importer.import_archive
    assert portable.read_manifest is manifest.read_manifest
    for module in (manifest, export, importer):
        for name in module.__all__:
            assert getattr(portable, name) is getattr(module, name)
    assert set(portable.__all__) == {*manifest.__all__, *export.__all__, *importer.__all__}


# -- issue 16: an imported installation's recordings, for every station -------------------------


def _archived_recordings(archive: Path) -> dict[str, bytes]:
    """trial id -> the recording's bytes, as the archive holds them."""
    with zipfile.ZipFile(archive) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        return {r["trial_id"]: zf.read(r["member"]) for r in manifest["recordings"]}


def _chunk_rows(db: Database) -> list[tuple[str, int, int, int]]:
    """(trial, seq, byte offset, bytes) of every stored chunk."""
    with db.reader() as s:
        rows = s.execute(
            select(
                RecordingChunk.trial_id,
                RecordingChunk.seq,
                RecordingChunk.byte_offset,
                func.length(RecordingChunk.payload),
            ).order_by(RecordingChunk.trial_id, RecordingChunk.seq)
        ).all()
    return [(t, int(q), int(o), int(n)) for t, q, o, n in rows]


@contextlib.contextmanager
def _station(data_dir: Path, url: str) -> Iterator[Api]:
    """Another station of the target installation: its own data directory, the same database
    and installation key (no monitor: no catch-up of local files at its start)."""
    settings = make_settings(data_dir, url, secret_key=SecretStr(TARGET_SECRET))
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        yield Api(client=client, services=app.state.services)
    app.state.services.db.close()


def test_an_imported_recording_is_in_the_database_for_every_station(
    source: tuple[Api, Path, dict[str, Any]], target_url: str, tmp_path: Path
) -> None:
    """Imported at station A, read at station B (same database, a data directory without the
    files): the results' signals, the session export and B's own portable export have the
    recordings with the archive's bytes. On SQLite (one station) the chunks are there too."""
    api, data_dir, made = source
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    archived = _archived_recordings(out)
    assert set(archived) == set(made["trials"]) and len(archived) == 4
    seen: list[Progress] = []
    db = Database.open(target_url)
    try:
        result = import_archive(
            db=db,
            key=TARGET_KEY,
            data_dir=tmp_path / "station-a",
            archive=out,
            progress=seen.append,
        )
        assert result.recordings == 4
    finally:
        db.close()

    station_b = tmp_path / "station-b"
    with _station(station_b, target_url) as b:
        headers = b.as_role("clinician")
        for tid in archived:
            r = b.client.get(f"/api/v1/trials/{tid}/signals", headers=headers)
            assert r.status_code == 200, r.text
        for sid in made["sessions"]:
            r = b.client.post(f"/api/v1/sessions/{sid}/export", json={}, headers=headers)
            assert r.status_code == 200, r.text
            with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
                listed = json.loads(zf.read(SESSION_JSON))["trials"]
            assert len(listed) == 2
            for t in listed:
                assert t["recording_source"] == "database", t
                want = hashlib.sha256(archived[t["trial_id"]]).hexdigest()
                assert t["recording_sha256"] == want and t["recording_sha256_verified"], t
        again = tmp_path / "from-b.zip"
        export_archive(db=b.services.db, key=TARGET_KEY, data_dir=station_b, out=again)
        assert _archived_recordings(again) == archived
    assert not (station_b / "recordings").exists()  # B read them all from the database
    db = Database.open(target_url)
    try:
        with db.reader() as s:
            for tid, blob in archived.items():
                assert stored_state(s, tid)[1:] == (len(blob), True), tid
                sha = hashlib.sha256(blob).hexdigest()
                assert read_stored(s, tid, expected_sha256=sha) == blob
    finally:
        db.close()
    stored = [p for p in seen if p.action == "storing" and p.item == "recordings"]
    assert stored and stored[-1].done == stored[-1].total == sum(map(len, archived.values()))


def test_an_import_killed_while_it_stores_recordings_is_finished_by_running_it_again(
    source: tuple[Api, Path, dict[str, Any]],
    target: Database,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    api, data_dir, _ = source
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    archived = _archived_recordings(out)
    order = list(archived)  # the order the import stores them in
    # several chunks per recording, several transactions per recording
    monkeypatch.setattr(chunks, "FILE_CHUNK_BYTES", 4096)
    monkeypatch.setattr(chunks, "MAX_CHUNKS_PER_COMMIT", 2)
    size = len(archived[order[1]])
    assert size > 3 * 4096, size
    real = chunks.ChunkUploader._store
    calls = 0

    def killed(self: chunks.ChunkUploader, batch: list[Any]) -> None:
        nonlocal calls
        calls += 1
        if calls == 5:  # the first recording takes three commits, the second's second one dies
            raise KeyboardInterrupt
        real(self, batch)

    monkeypatch.setattr(chunks.ChunkUploader, "_store", killed)
    with pytest.raises(KeyboardInterrupt):
        import_archive(db=target, key=TARGET_KEY, data_dir=tmp_path / "a", archive=out)
    monkeypatch.setattr(chunks.ChunkUploader, "_store", real)
    rows = _dump(target)
    assert len(rows["trials"]) == 4  # the import's rows were committed before the chunks
    with target.reader() as s:
        assert [stored_state(s, t) for t in order] == [
            (stored_state(s, order[0])[0], len(archived[order[0]]), True),
            (2, 2 * 4096, False),  # cut short: not complete, so no station reads it
            (0, 0, False),
            (0, 0, False),
        ]
    with _station(tmp_path / "b", target.engine.url.render_as_string(False)) as b:
        r = b.client.get(f"/api/v1/trials/{order[1]}/signals", headers=b.as_role("viewer"))
        assert r.status_code == 409 and "2 chunk(s), 8192 bytes, so far" in r.text, r.text
    rows = _dump(target)  # with B's viewer

    # run again, at another station (its data directory has not the files: from the archive)
    seen: list[Progress] = []
    other = tmp_path / "b"
    again = import_archive(
        db=target, key=TARGET_KEY, data_dir=other, archive=out, progress=seen.append
    )
    assert again.resumed and again.recordings_stored == 3 and again.recordings == 4
    assert _dump(target) == rows  # nothing imported twice
    assert [p.name for p in other.iterdir() if p.name.startswith(".import-")] == []
    assert seen[-1] == Progress("storing", "recordings", again.recording_bytes,
                                again.recording_bytes, "bytes")  # fmt: skip
    stored = _chunk_rows(target)
    with target.reader() as s:
        for tid, blob in archived.items():
            mine = [c for c in stored if c[0] == tid]
            assert [c[1] for c in mine] == list(range(len(mine)))  # no gap, no duplicate
            assert [c[2] for c in mine] == [sum(c[3] for c in mine[:k]) for k in range(len(mine))]
            assert sum(c[3] for c in mine) == len(blob)
            assert read_stored(s, tid, expected_sha256=hashlib.sha256(blob).hexdigest()) == blob
    # and once more: nothing left to do, nothing changed
    third = import_archive(db=target, key=TARGET_KEY, data_dir=tmp_path / "a", archive=out)
    assert third.resumed and third.recordings_stored == 0
    assert _chunk_rows(target) == stored and _dump(target) == rows


def test_a_file_left_by_a_killed_import_is_kept_when_it_is_the_archives(
    source: tuple[Api, Path, dict[str, Any]], target: Database, tmp_path: Path
) -> None:
    """A kill before the import's commit rolls its rows back but leaves the files it copied:
    one with exactly the archive's bytes does not stop the next run; any other file does."""
    api, data_dir, made = source
    out = tmp_path / "all.zip"
    export_archive(db=api.services.db, key=api.services.audit_key, data_dir=data_dir, out=out)
    target_dir = tmp_path / "t"
    (tid, (_, rel)), (tid2, (_, rel2)) = list(made["trials"].items())[:2]
    for r in (rel, rel2):
        (target_dir / r).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(data_dir / r, target_dir / r)
    damaged = bytearray((target_dir / rel2).read_bytes())
    damaged[-10] ^= 0xFF
    (target_dir / rel2).write_bytes(bytes(damaged))
    with pytest.raises(PortableError, match=f"exists already \\(recording of trial {tid2}\\)"):
        import_archive(db=target, key=TARGET_KEY, data_dir=target_dir, archive=out)
    (target_dir / rel2).unlink()
    result = import_archive(db=target, key=TARGET_KEY, data_dir=target_dir, archive=out)
    assert result.recordings == 4 and result.recordings_stored == 4
    assert _files(target_dir) == _files(data_dir)
    with target.reader() as s:
        assert stored_state(s, tid)[2]
