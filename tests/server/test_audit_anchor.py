"""The audit chain's anchor (server/domain/anchor.py): a cut tail is caught by ``limpact audit
verify`` (the real CLI, a subprocess) on a real database, SQLite and PostgreSQL.

The attacker has write access to the database and the data directory's secret: they delete the
newest rows and set ``audit_head`` to the new last row, or go on to sign new rows with the key.
Without an anchor both chains verify; the tests show that here first.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from server.app import create_app
from server.cli import main as cli_main
from server.core.config import Settings
from server.db.engine import Database
from server.domain import audit
from server.domain.anchor import AnchorWriter, anchor_key, read_anchors
from tests.server.conftest import Api, make_settings
from tests.server.test_cli import _free_port, _serve, _wait_health

ROOT = Path(__file__).resolve().parents[2]


def _limpact(settings: Settings, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """``python -m server ARGS`` (``limpact ARGS``) on the test's data directory and database."""
    clean = {k: v for k, v in os.environ.items() if not k.startswith("LIMPACT_")}
    clean |= {"LIMPACT_DATA_DIR": str(settings.data_dir), "LIMPACT_DATABASE_URL": _url(settings)}
    return subprocess.run(
        [sys.executable, "-m", "server", *args],
        cwd=ROOT,
        env=clean | env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@dataclass
class _Run:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def limpact_here(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> Callable[..., _Run]:
    """``server.cli.main`` in this process (a subprocess costs seconds of imports): the same
    arguments and environment as :func:`_limpact`."""

    def run(settings: Settings, *args: str, **env: str) -> _Run:
        with monkeypatch.context() as m:
            for name in [k for k in os.environ if k.startswith("LIMPACT_")]:
                m.delenv(name)
            m.setenv("LIMPACT_DATA_DIR", str(settings.data_dir))
            m.setenv("LIMPACT_DATABASE_URL", _url(settings))
            for name, value in env.items():
                m.setenv(name, value)
            capsys.readouterr()
            code = cli_main(list(args))
            out, err = capsys.readouterr()
        return _Run(code, out, err)

    return run


def _url(settings: Settings) -> str:
    assert settings.database_url is not None
    return settings.database_url


def _run_a_day(settings: Settings, *, closes: int = 2) -> Api:
    """A server's life through its lifespan: start, sessions opened and closed, a patient
    created after the last close, stop. Returns the (stopped) Api."""
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        api = Api(client=client, services=app.state.services)
        for _ in range(closes):
            s = api.session()
            r = client.post(
                f"/api/v1/sessions/{s['id']}/close",
                json={"reason": "doffed outside the console"},
                headers=api.as_role("operator"),
            )
            assert r.status_code == 200, r.text
        api.patient()  # rows after the last close: only the stop anchor covers them
    app.state.services.db.close()
    return api


def _lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _head(db: Database) -> tuple[int, str]:
    with db.reader() as s:
        seq, h = s.execute(text("SELECT last_seq, last_hash FROM audit_head WHERE id = 1")).one()
    return int(seq), str(h)


def _open_the_table(c: Any, dialect: str) -> None:
    """Lift the append-only triggers, as the database's owner can."""
    if dialect == "sqlite":
        c.execute(text("DROP TRIGGER IF EXISTS audit_log_no_update"))
        c.execute(text("DROP TRIGGER IF EXISTS audit_log_no_delete"))
    else:
        c.execute(text("ALTER TABLE audit_log DISABLE TRIGGER audit_log_append_only"))


def _cut(db: Database, n: int) -> int:
    """Delete the newest ``n`` rows and set the head to the new last row (its hash is stored in
    the row: no key needed for this part). Returns the new last seq."""
    with db.engine.begin() as c:
        _open_the_table(c, db.dialect)
        last = int(c.execute(text("SELECT max(seq) FROM audit_log")).scalar_one())
        c.execute(text("DELETE FROM audit_log WHERE seq > :s"), {"s": last - n})
        seq, row_hash = c.execute(
            text("SELECT seq, row_hash FROM audit_log ORDER BY seq DESC LIMIT 1")
        ).one()
        c.execute(
            text("UPDATE audit_head SET last_seq = :s, last_hash = :h WHERE id = 1"),
            {"s": seq, "h": row_hash},
        )
    return int(seq)


def _chain_ok_without_anchor(db: Database, key: bytes) -> bool:
    with db.reader() as s:
        return audit.verify(session=s, key=key).ok


@pytest.fixture
def db(settings: Settings) -> Iterator[Database]:
    database = Database.open(_url(settings))
    yield database
    database.close()


def test_the_server_anchors_at_start_each_session_close_and_stop(
    settings: Settings, db: Database
) -> None:
    api = _run_a_day(settings)
    lines = _lines(settings.audit_anchor_path)
    assert [a["why"] for a in lines] == [
        "server.start",
        "session.close",
        "session.close",
        "server.stop",
    ]
    assert (lines[-1]["seq"], lines[-1]["hash"]) == _head(db)
    assert lines[-1]["seq"] > lines[-2]["seq"]  # the patient created after the last close
    assert oct(settings.audit_anchor_path.stat().st_mode & 0o777) == "0o600"
    found = read_anchors(settings.audit_anchor_path, api.services.anchor.key)
    assert len(found.anchors) == 4 and not found.bad_lines
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "audit trail ok:" in r.stdout and "4 anchor(s) agree" in r.stdout
    assert f"seq {lines[-1]['seq']} (hash {lines[-1]['hash']})" in r.stdout
    assert "warning" not in r.stderr


def test_a_cut_tail_with_a_rewritten_head_is_reported(settings: Settings, db: Database) -> None:
    api = _run_a_day(settings)
    stop = _lines(settings.audit_anchor_path)[-1]
    end = _cut(db, 3)
    assert end == stop["seq"] - 3
    assert _chain_ok_without_anchor(db, api.services.audit_key)  # the head alone cannot tell
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 1, r.stdout
    assert (
        f"audit cut: the tail of the chain was cut: 3 anchored row(s) are missing "
        f"(seq {end + 1}-{stop['seq']};" in r.stdout
    )
    assert f"the last anchor names seq {stop['seq']} with hash {stop['hash']}" in r.stdout
    assert f"anchored {stop['at']} (server.stop;" in r.stdout
    assert f"the chain now ends at seq {end}" in r.stdout
    assert "audit trail BROKEN: 1 problem(s)" in r.stdout
    # The API's verify says the same.
    app = create_app(settings, monitor=False, migrate=False)  # no lifespan: nothing anchored
    client = TestClient(app)
    try:
        api = Api(client=client, services=app.state.services)
        body = client.get("/api/v1/audit/verify", headers=api.as_role("admin")).json()
    finally:
        app.state.services.db.close()
    assert body["ok"] is False and body["anchors"] == 4 and body["warnings"] == []
    # (the admin this asks with was created after the cut, at seq end + 1)
    assert [(p["kind"], p["seq"]) for p in body["problems"]] == [("cut", end + 2)]


def test_a_cut_tail_signed_over_with_the_key_is_reported_as_rewritten(
    settings: Settings, db: Database
) -> None:
    api = _run_a_day(settings)
    anchors = _lines(settings.audit_anchor_path)
    stop = anchors[-1]
    end = _cut(db, 3)
    past = sorted(a["seq"] for a in anchors if a["seq"] > end)  # closes and the stop
    key = audit.audit_key(settings.secret())  # the attacker read the data directory's secret
    with db.writer() as s:  # forged rows past the anchored seq, made the server's way
        for i in range(5):
            audit.append(session=s, key=key, user=None, action="x.forged", target_type=f"t{i}")
        s.commit()
    assert _head(db)[0] == end + 5 > stop["seq"]
    assert _chain_ok_without_anchor(db, api.services.audit_key)
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 1, r.stdout
    assert f"audit rewritten: the chain was rewritten: row seq {past[0]} (" in r.stdout
    assert f"signed again with the key ({len(past)} anchored row(s) disagree)" in r.stdout
    assert "audit cut" not in r.stdout  # the chain is longer than any anchor now


def test_an_edited_anchor_line_is_reported(settings: Settings, db: Database) -> None:
    _run_a_day(settings)
    path = settings.audit_anchor_path
    lines = path.read_text().splitlines()
    close, stop = json.loads(lines[-2]), json.loads(lines[-1])
    end = _cut(db, stop["seq"] - close["seq"])  # the rows only the stop anchor covers
    stop["seq"], stop["hash"] = end, _head(db)[1]  # hide the cut, without the anchor key
    lines[-1] = json.dumps(stop)
    path.write_text("\n".join(lines) + "\n")
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 1, r.stdout
    assert (
        f"audit anchor: line 4 of the anchor {path}: its signature does not match (the line was "
        "edited, or signed with another key)" in r.stdout
    )
    assert "audit trail BROKEN: 1 problem(s)" in r.stdout  # the other three agree


def test_a_missing_anchor_is_a_warning_and_a_cut_then_goes_unseen(
    settings: Settings, db: Database, limpact_here: Callable[..., _Run]
) -> None:
    _run_a_day(settings)
    settings.audit_anchor_path.unlink()
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 0, r.stdout
    assert "audit trail ok:" in r.stdout
    assert "limpact: warning: no anchor; a cut tail cannot be detected" in r.stderr
    r = limpact_here(settings, "audit", "verify", "--require-anchor")
    assert r.returncode == 1 and "NOT ANCHORED" in r.stdout
    _cut(db, 3)  # documented: with the anchor gone, a cut tail is not seen
    r = limpact_here(settings, "audit", "verify")
    assert r.returncode == 0 and "no anchor; a cut tail cannot be detected" in r.stderr


def test_a_changed_middle_row_is_still_named(settings: Settings, db: Database) -> None:
    _run_a_day(settings)
    middle = _head(db)[0] // 2
    with db.engine.begin() as c:
        _open_the_table(c, db.dialect)
        c.execute(text("UPDATE audit_log SET reason = 'edited' WHERE seq = :s"), {"s": middle})
    r = _limpact(settings, "audit", "verify")
    assert r.returncode == 1, r.stdout
    assert f"audit changed: row seq {middle} " in r.stdout
    assert "audit cut" not in r.stdout and "audit rewritten" not in r.stdout


def test_an_export_manifest_and_a_session_bundle_serve_as_anchors(
    settings: Settings, db: Database, tmp_path: Path, limpact_here: Callable[..., _Run]
) -> None:
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app) as client:
        api = Api(client=client, services=app.state.services)
        s = api.session()
        r = client.post(
            f"/api/v1/sessions/{s['id']}/export", json={}, headers=api.as_role("clinician")
        )
        assert r.status_code == 200, r.text
        bundle = tmp_path / "bundle.zip"
        bundle.write_bytes(r.content)
    app.state.services.db.close()
    with zipfile.ZipFile(bundle) as zf:
        bundle_head = json.loads(zf.read("sourcedata/session.json"))["audit"]
    archive = tmp_path / "export.zip"
    r = limpact_here(settings, "export", "--out", str(archive))
    assert r.returncode == 0, r.stderr
    with zipfile.ZipFile(archive) as zf:
        manifest_head = json.loads(zf.read("manifest.json"))["audit"]
    seq, head_hash = manifest_head["source_head_seq"], manifest_head["source_head_hash"]
    assert f"audit head at export: seq {seq}, hash {head_hash}" in r.stdout
    assert bundle_head["head_seq"] < seq  # the bundle's export row came after
    settings.audit_anchor_path.unlink()  # the attacker removed the anchor file too
    end = _cut(db, _head(db)[0] - bundle_head["head_seq"] + 1)
    r = limpact_here(settings, "audit", "verify", "--anchor-from", str(archive))
    assert r.returncode == 1, r.stdout
    assert f"missing (seq {end + 1}-{seq};" in r.stdout
    assert f"names seq {seq} with hash {head_hash}, anchored" in r.stdout
    assert f"(limpact export; {archive})" in r.stdout
    r = limpact_here(settings, "audit", "verify", "--anchor-from", str(bundle))
    assert r.returncode == 1, r.stdout
    assert f"1 anchored row(s) are missing (seq {bundle_head['head_seq']};" in r.stdout
    assert f"anchored {bundle_head['at']} (session export; {bundle})" in r.stdout
    r = limpact_here(settings, "audit", "verify", "--anchor-from", str(tmp_path / "none.zip"))
    assert r.returncode == 2 and "--anchor-from" in r.stderr and "cannot be read" in r.stderr


def test_the_anchor_and_its_key_can_live_apart_from_the_data(
    tmp_path: Path, db_url: str, limpact_here: Callable[..., _Run]
) -> None:
    elsewhere = tmp_path / "other-disk"
    elsewhere.mkdir()
    key_file = elsewhere / "anchor.key"
    key_file.write_text("k" * 40 + "\n")
    key_file.chmod(0o644)
    apart = {
        "audit_anchor": elsewhere / "anchor.jsonl",
        "audit_anchor_key_file": key_file,
    }
    settings = make_settings(tmp_path / "data", db_url, **apart)
    settings.secret()  # the installation's key, as its first server made it (a shared database)
    env = {"LIMPACT_AUDIT_ANCHOR": str(elsewhere / "anchor.jsonl")}
    r = limpact_here(
        settings, "audit", "verify", LIMPACT_AUDIT_ANCHOR_KEY_FILE=str(key_file), **env
    )
    assert r.returncode == 2
    assert f"{key_file} (LIMPACT_AUDIT_ANCHOR_KEY_FILE) has mode 644; allowed: 600" in r.stderr
    key_file.chmod(0o600)
    _run_a_day(settings, closes=1)
    assert not (settings.data_dir / "audit_anchor.jsonl").exists()
    assert len(_lines(elsewhere / "anchor.jsonl")) == 3
    r = limpact_here(
        settings, "audit", "verify", LIMPACT_AUDIT_ANCHOR_KEY_FILE=str(key_file), **env
    )
    assert r.returncode == 0 and "3 anchor(s) agree" in r.stdout, r.stdout + r.stderr
    # Without the key file, the lines do not verify with the secret's key; --anchor-key-file
    # names it on the command line instead.
    r = limpact_here(settings, "audit", "verify", **env)
    assert r.returncode == 1 and r.stdout.count("its signature does not match") == 3
    r = limpact_here(settings, "audit", "verify", "--anchor-key-file", str(key_file), **env)
    assert r.returncode == 0, r.stdout + r.stderr
    gone = elsewhere / "missing.key"
    r = limpact_here(settings, "audit", "verify", "--anchor-key-file", str(gone), **env)
    assert r.returncode == 2 and f"{gone} (--anchor-key-file) does not exist" in r.stderr


def test_an_unwritable_anchor_is_logged_and_the_close_still_answers(
    tmp_path: Path, db_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    settings = make_settings(
        tmp_path / "data", db_url, audit_anchor=tmp_path / "not-mounted" / "anchor.jsonl"
    )
    with caplog.at_level("ERROR", logger="server.services"):
        _run_a_day(settings, closes=1)
    assert not (tmp_path / "not-mounted").exists()  # never created beside a mount point
    notes = [r.getMessage() for r in caplog.records if "was not anchored" in r.getMessage()]
    assert [n.split(" (")[1].split(")")[0] for n in notes] == [
        "server.start",
        "session.close",
        "server.stop",
    ]


def test_the_anchor_timer_writes_while_the_server_runs(tmp_path: Path, db_url: str) -> None:
    settings = make_settings(tmp_path / "data", db_url, audit_anchor_interval_s=1.0)
    app = create_app(settings, monitor=False, migrate=False)
    with TestClient(app):
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            if any(a["why"] == "interval" for a in _lines(settings.audit_anchor_path)):
                break
            time.sleep(0.1)
    app.state.services.db.close()
    whys = [a["why"] for a in _lines(settings.audit_anchor_path)]
    assert whys[0] == "server.start" and "interval" in whys and whys[-1] == "server.stop"


def test_a_torn_line_and_lines_of_another_writer_are_told_apart(tmp_path: Path) -> None:
    path = tmp_path / "anchor.jsonl"
    key = anchor_key("s" * 40)
    w = AnchorWriter(path, key)
    w.write(seq=3, head_hash="a" * 64, why="server.start")
    AnchorWriter(path, anchor_key("o" * 40)).write(seq=4, head_hash="b" * 64, why="x")
    with path.open("a") as f:
        f.write('{"v":1,"seq":5,"ha')  # a write cut short
    found = read_anchors(path, key)
    assert [(a.seq, a.why) for a in found.anchors] == [(3, "server.start")]
    assert [n for n, _ in found.bad_lines] == [2, 3]
    assert "signature does not match" in found.bad_lines[0][1]
    assert "not a JSON object" in found.bad_lines[1][1]


def test_limpact_serve_anchors_at_start_and_on_sigterm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    port = _free_port()
    anchor = tmp_path / "anchor.jsonl"
    monkeypatch.setenv("LIMPACT_AUDIT_ANCHOR", str(anchor))  # _serve passes the environment on
    monkeypatch.delenv("LIMPACT_DATABASE_URL", raising=False)
    proc = _serve(tmp_path / "data", port, "--no-controller")
    try:
        _wait_health(f"http://127.0.0.1:{port}", proc)
        assert [a["why"] for a in _lines(anchor)] == ["server.start"]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)  # uvicorn re-raises the signal
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = _lines(anchor)
    assert [a["why"] for a in lines] == ["server.start", "server.stop"]
    assert lines[1]["seq"] >= lines[0]["seq"] > 0


def test_a_session_bundle_from_before_issue_14_still_serves_as_an_anchor(tmp_path: Path) -> None:
    """Bundles kept session.json at their root before they were valid BIDS; now it is in
    sourcedata/. Both are read; a bundle with neither is refused, naming the new place."""
    from server.cli import _archive_anchor

    head = {"head_seq": 7, "head_hash": "ab" * 32, "at": "2026-12-01T10:00:00+00:00"}
    for member in ("session.json", "sourcedata/session.json"):
        path = tmp_path / f"{member.replace('/', '_')}.zip"
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr(member, json.dumps({"audit": head}))
        a = _archive_anchor(path)
        assert (a.seq, a.head_hash, a.at, a.why) == (7, "ab" * 32, head["at"], "session export")
    empty = tmp_path / "empty.zip"
    with zipfile.ZipFile(empty, "w") as zf:
        zf.writestr("README", "")
    with pytest.raises(ValueError, match=r"nor sourcedata/session\.json"):
        _archive_anchor(empty)


def test_verify_since_anchor_streams_from_it_finds_a_change_after_it_and_shows_progress(
    settings: Settings, db: Database, limpact_here: Callable[..., _Run]
) -> None:
    _run_a_day(settings)  # anchors at start, each close and the stop
    anchored = _head(db)[0]
    key = audit.audit_key(settings.secret())
    with db.writer() as s:  # the next day's rows, not anchored yet
        for i in range(30):
            audit.append(session=s, key=key, user=None, action="test.row", target_type="t",
                         target_id=str(i))  # fmt: skip
        s.commit()
    before, after = anchored // 2, anchored + 17
    with db.engine.begin() as c:
        _open_the_table(c, db.dialect)
        for seq in (before, after):
            c.execute(text("UPDATE audit_log SET reason = 'edited' WHERE seq = :s"), {"s": seq})
    r = limpact_here(settings, "audit", "verify", "--since-anchor", "--progress-every", "0")
    assert r.returncode == 1, r.stdout
    assert f"audit changed: row seq {after} " in r.stdout
    assert f"row seq {before} " not in r.stdout  # before the anchor: not read again
    assert "problem(s) in 30 rows" in r.stdout  # only the rows after the anchor were read
    assert "limpact: verified 30 of 30 rows (100.0 %)" in r.stderr
    full = limpact_here(settings, "audit", "verify", "--quiet")
    assert full.returncode == 1 and f"row seq {before} " in full.stdout
    assert f"row seq {after} " in full.stdout and "limpact: verified" not in full.stderr


def test_verify_since_an_anchor_whose_row_was_rewritten_says_so(
    settings: Settings, db: Database, limpact_here: Callable[..., _Run]
) -> None:
    _run_a_day(settings)
    newest = _head(db)[0]
    with db.engine.begin() as c:
        _open_the_table(c, db.dialect)
        c.execute(text("UPDATE audit_log SET reason = 'edited' WHERE seq = :s"), {"s": newest})
    r = limpact_here(settings, "audit", "verify", "--since-anchor")
    assert r.returncode == 1, r.stdout
    assert f"audit rewritten: row seq {newest} " in r.stdout and "starting anchor" in r.stdout


def test_verify_reports_progress_in_batches(settings: Settings, db: Database) -> None:
    _run_a_day(settings)
    head = _head(db)[0]
    seen: list[tuple[int, int]] = []
    with db.reader() as s:
        report = audit.verify(
            session=s,
            key=audit.audit_key(settings.secret()),
            batch=3,
            progress=lambda done, total: seen.append((done, total)),
        )
    assert report.ok and report.rows == head
    assert seen[-1] == (head, head) and [d for d, _ in seen[:-1]] == list(range(3, head + 1, 3))
