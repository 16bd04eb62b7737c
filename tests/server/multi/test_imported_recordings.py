"""Issue 16: a database imported with ``limpact import`` behaves as one installation.

Two real servers (no controllers) on one PostgreSQL. An archive made by ``limpact export`` of
another installation (four completed trials with their recordings) is imported with
``limpact import`` at station A's data directory. Station B (the same database, a data
directory without the files) reads every imported recording: the results' signals, the
session export (the BIDS bundle lists the archive's SHA-256, read from the database) and a
``limpact export`` taken at B hold the archive's bytes.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from pathlib import Path

from fastapi.testclient import TestClient

from server.app import create_app
from server.exports.bids import SESSION_JSON
from server.exports.portable import export_archive
from tests.server.conftest import Api, make_settings
from tests.server.exports.test_portable import _populate
from tests.server.live import ROOT, LiveServer


def _archive(tmp_path: Path, sqlite_template: Path) -> tuple[Path, dict[str, object]]:
    """An archive of a one-station SQLite installation with four recorded trials."""
    db_file = tmp_path / "source.db"
    shutil.copy(sqlite_template, db_file)
    settings = make_settings(tmp_path / "source", f"sqlite:///{db_file}")
    app = create_app(settings, monitor=False, migrate=False)
    out = tmp_path / "source.zip"
    with TestClient(app) as client:
        api = Api(client=client, services=app.state.services)
        made = _populate(api, settings.data_dir)
        export_archive(db=api.services.db, key=api.services.audit_key, data_dir=settings.data_dir,
                       out=out)  # fmt: skip
    app.state.services.db.close()
    return out, made


def _limpact(server: LiveServer, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "server", *args, "--data-dir", str(server.data)],
        cwd=ROOT,
        env=server.env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _recordings(archive: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(archive) as zf:
        manifest = json.loads(zf.read("manifest.json"))
        return {r["trial_id"]: zf.read(r["member"]) for r in manifest["recordings"]}


def test_an_archive_imported_at_one_station_is_read_at_another(
    stations: Callable[..., list[LiveServer]], tmp_path: Path, sqlite_template: Path
) -> None:
    archive, made = _archive(tmp_path, sqlite_template)
    archived = _recordings(archive)
    assert len(archived) == 4
    a, b = stations(2, controllers=0)
    imported = _limpact(a, "import", str(archive))
    assert imported.returncode == 0, imported.stderr
    assert len(list((a.data / "recordings").rglob("*.arrows"))) == 4
    assert list(b.data.rglob("*.arrows")) == []  # B has none of the files

    for tid in archived:
        r = b.api().get(f"/trials/{tid}/signals", params={"channels": "q"})
        assert r.status_code == 200, r.text
    sessions = made["sessions"]
    assert isinstance(sessions, list) and len(sessions) == 2
    for sid in sessions:
        r = b.api().post(f"/sessions/{sid}/export", json={})
        assert r.status_code == 200, r.text
        with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
            listed = json.loads(zf.read(SESSION_JSON))["trials"]
        assert len(listed) == 2
        for t in listed:
            want = hashlib.sha256(archived[t["trial_id"]]).hexdigest()
            assert t["recording_sha256"] == want and t["recording_sha256_verified"], t
            assert t["recording_source"] == "database", t
    again = tmp_path / "from-b.zip"
    exported = _limpact(b, "export", "--out", str(again))
    assert exported.returncode == 0, exported.stderr
    assert "warning" not in exported.stderr, exported.stderr
    assert _recordings(again) == archived  # byte for byte, from the database's chunks
    assert list(b.data.rglob("*.arrows")) == []
    assert "storing recordings" in imported.stderr
    assert "4 recordings stored in the database for every station" in imported.stdout
