"""The recording's chunks in the database (server/trials/chunks.py), on SQLite and PostgreSQL.

A recorder with a :class:`ChunkUploader` sink writes its file first and the database after;
the chunks put together are the file byte for byte; a database that fails is retried from the
local file and nothing says complete before every chunk is in; a tampered chunk is an error
naming the trial and the chunk; a trial still running, or a recording complete nowhere, is
unavailable with the reason.
"""

from __future__ import annotations

import threading
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select, update
from sqlalchemy.exc import OperationalError

from controller.control.station import CHANNELS
from server.db.engine import Database
from server.db.models import RecordingChunk, RecordingStore, Trial
from server.exports.portable import PortableError, export_archive
from server.trials.chunks import (
    ChunkUploader,
    RecordingCorruptError,
    RecordingUnavailableError,
    catch_up,
    locate_recording,
    read_stored,
    store_file,
)
from server.trials.recording import TrialRecorder, read_recording, sha256_file
from tests.server.conftest import Api
from tests.server.test_protocols_api import PRBS
from tests.server.test_trials_api import _protocol

NAMES = tuple(n for n, _ in CHANNELS)


class _Source:
    """A ring that yields ``per_read`` new samples at each read, ``total`` in all."""

    channel_names = NAMES

    def __init__(self, total: int, per_read: int = 100) -> None:
        self.total, self.per_read, self.next = total, per_read, 0

    def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
        n = min(self.per_read, self.total - self.next)
        ticks = np.arange(self.next, self.next + n, dtype=np.int64)
        self.next += n
        samples = np.random.default_rng(int(ticks[0]) if n else 0).normal(size=(n, len(NAMES)))
        samples[:, NAMES.index("utc_s")] = 1.7e9 + ticks * 1e-3
        return ticks, samples, 0


def _trial(api: Api, status: str = "running") -> Trial:
    s = api.session()
    p = _protocol(api, PRBS)
    with api.services.db.writer() as db:
        t = Trial(
            session_id=s["id"],
            protocol_id=p["id"],
            run=1,
            status=status,
            started_by=api.user("operator").id,
            mode="torque",
            limits={},
            n_samples=2000,
            recording_path=f"recordings/{s['id']}/rec.arrows",
        )
        db.add(t)
        db.commit()
        db.expunge(t)
    return t


def _record(
    api: Api, t: Trial, n: int, sink: Any = None, sink_wait_s: float = 5.0
) -> TrialRecorder:
    path = Path(api.services.settings.data_dir) / t.recording_path
    rec = TrialRecorder(_Source(n), path, t.id, sink=sink, sink_wait_s=sink_wait_s)
    while rec.drain_once() is False and rec.stats.samples + rec._pending_n < n:
        pass
    rec.stop()
    return rec


def _end(api: Api, t: Trial, sha: str) -> None:
    """Store the trial's outcome as the manager would (ended, with its file's checksum)."""
    with api.services.db.writer() as s:
        s.execute(
            update(Trial)
            .where(Trial.id == t.id)
            .values(status="completed", recording_sha256=sha, recording_complete=False)
        )
        s.commit()
    t.status, t.recording_sha256 = "completed", sha


def _fresh(db: Database, trial_id: str) -> Trial:
    with db.reader() as s:
        t = s.get(Trial, trial_id)
        assert t is not None
        s.expunge(t)
        return t


def test_the_chunks_are_the_file_byte_for_byte(api: Api) -> None:
    db = api.services.db
    t = _trial(api)
    up = ChunkUploader(db, t.id, Path(api.services.settings.data_dir) / t.recording_path)
    rec = _record(api, t, 2300, sink=up)
    assert rec.stats.complete and rec.stats.stored and up.stats.failures == 0
    path = rec.path
    with db.reader() as s:
        stored = s.get(RecordingStore, t.id)
        assert stored is not None and stored.complete
        assert stored.sha256 == sha256_file(path) and stored.bytes == path.stat().st_size
        assert stored.rows == 2300
        chunks = list(
            s.execute(
                select(RecordingChunk)
                .where(RecordingChunk.trial_id == t.id)
                .order_by(RecordingChunk.seq)
            ).scalars()
        )
        # the schema, one chunk per batch of 500 (5: 2300 rows), the end-of-stream marker
        assert [c.rows for c in chunks] == [0, 500, 500, 500, 500, 300, 0]
        assert [c.first_row for c in chunks[1:6]] == [0, 500, 1000, 1500, 2000]
        assert read_stored(s, t.id) == path.read_bytes()
    _end(api, t, rec.stats.sha256 or "")
    assert up.wait(1.0)
    deadline = time.monotonic() + 5
    while not _fresh(db, t.id).recording_complete and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _fresh(db, t.id).recording_complete

    # the local file gone: the database's copy is read, and it is the same recording
    want = read_recording(path)
    path.unlink()
    with db.reader() as s:
        got = locate_recording(s, api.services.settings.data_dir, _fresh(db, t.id))
    assert got.source == "database" and got.sha256 == rec.stats.sha256
    back = got.read()
    assert np.array_equal(back.ticks, want.ticks)
    assert np.array_equal(back.channels["q_q4"], want.channels["q_q4"])


def test_a_failing_database_is_retried_from_the_file_and_not_complete_before(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = api.services.db
    t = _trial(api)
    up = ChunkUploader(db, t.id, Path(api.services.settings.data_dir) / t.recording_path)
    real = db.writer
    failing = {"on": True, "calls": 0}

    def writer() -> Any:
        if failing["on"] and threading.current_thread().name.startswith("chunks-"):
            failing["calls"] += 1
            raise OperationalError("INSERT", {}, Exception("the database is unreachable"))
        return real()

    monkeypatch.setattr(db, "writer", writer)
    rec = _record(api, t, 1200, sink=up, sink_wait_s=0.3)
    # the file is complete and intact; the database is not: not reported complete
    assert rec.stats.error is None and not rec.stats.stored and not rec.stats.complete
    assert up.stats.failures >= 1 and failing["calls"] >= 1
    assert "unreachable" in (up.stats.last_error or "")
    with db.reader() as s:
        assert s.get(RecordingStore, t.id) is None
    _end(api, t, rec.stats.sha256 or "")
    with db.reader() as s, pytest.raises(RecordingUnavailableError):
        rec.path.rename(rec.path.with_suffix(".away"))
        try:
            locate_recording(s, api.services.settings.data_dir, _fresh(db, t.id))
        finally:
            rec.path.with_suffix(".away").rename(rec.path)
    failing["on"] = False  # the database is back: the queued chunks go in, read from the file
    assert up.wait(15.0), up.stats
    with db.reader() as s:
        assert read_stored(s, t.id, expected_sha256=rec.stats.sha256) == rec.path.read_bytes()
    deadline = time.monotonic() + 5
    while not _fresh(db, t.id).recording_complete and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _fresh(db, t.id).recording_complete


def test_a_tampered_chunk_is_an_error_naming_the_trial_and_the_chunk(api: Api) -> None:
    db = api.services.db
    t = _trial(api)
    up = ChunkUploader(db, t.id, Path(api.services.settings.data_dir) / t.recording_path)
    rec = _record(api, t, 1000, sink=up)
    assert rec.stats.complete
    _end(api, t, rec.stats.sha256 or "")
    rec.path.unlink()
    with db.writer() as s:
        c = s.get(RecordingChunk, (t.id, 2))
        assert c is not None
        c.payload = c.payload[:50] + bytes([c.payload[50] ^ 1]) + c.payload[51:]
        s.commit()
    with db.reader() as s, pytest.raises(RecordingCorruptError) as err:
        locate_recording(s, api.services.settings.data_dir, _fresh(db, t.id))
    assert f"chunk 2 of the recording of trial {t.id}" in str(err.value)
    # a chunk missing: named too
    with db.writer() as s:
        s.delete(s.get(RecordingChunk, (t.id, 1)))
        s.commit()
    with db.reader() as s, pytest.raises(RecordingCorruptError, match="lacks chunk 1"):
        read_stored(s, t.id)


def test_a_running_trial_or_a_recording_complete_nowhere_is_unavailable(api: Api) -> None:
    db = api.services.db
    data = api.services.settings.data_dir
    t = _trial(api)
    with db.reader() as s, pytest.raises(RecordingUnavailableError, match="is running"):
        locate_recording(s, data, t)
    rec = _record(api, t, 600)  # no sink: nothing in the database
    _end(api, t, rec.stats.sha256 or "")
    rec.path.unlink()
    with db.reader() as s, pytest.raises(RecordingUnavailableError) as err:
        locate_recording(s, data, _fresh(db, t.id))
    assert not isinstance(err.value, RecordingCorruptError)
    assert t.id in str(err.value) and "not complete in the database (no chunk)" in str(err.value)


def test_a_changed_local_file_is_not_used_and_store_file_catches_up(api: Api) -> None:
    db = api.services.db
    data = api.services.settings.data_dir
    t = _trial(api)
    rec = _record(api, t, 1700)  # recorded while nothing copied it (a server killed, say)
    sha = rec.stats.sha256 or ""
    _end(api, t, sha)
    assert store_file(db, t.id, rec.path, sha)
    assert store_file(db, t.id, rec.path, sha)  # again: nothing to add
    assert _fresh(db, t.id).recording_complete
    original = rec.path.read_bytes()
    rec.path.write_bytes(original[:-7] + b"garbage")  # the local disk damaged it
    with db.reader() as s:
        got = locate_recording(s, data, _fresh(db, t.id))
    assert got.source == "database" and got.data == original
    with pytest.raises(ValueError, match="not the trial"):
        store_file(db, t.id, rec.path, sha)


def test_catch_up_at_start_stores_this_disks_recordings(api: Api) -> None:
    db = api.services.db
    data = Path(api.services.settings.data_dir)
    t = _trial(api)
    rec = _record(api, t, 900)  # a server killed before its uploader was done
    assert catch_up(db, data) == []  # still running: nothing final to store
    _end(api, t, rec.stats.sha256 or "")
    assert catch_up(db, data) == [t.id]
    assert catch_up(db, data) == []
    with db.reader() as s:
        assert read_stored(s, t.id) == rec.path.read_bytes()


def test_limpact_export_takes_a_recording_this_disk_lost_from_the_database(
    api: Api, tmp_path: Path
) -> None:
    db = api.services.db
    data = Path(api.services.settings.data_dir)
    t = _trial(api)
    up = ChunkUploader(db, t.id, data / t.recording_path)
    rec = _record(api, t, 800, sink=up)
    sha = rec.stats.sha256 or ""
    _end(api, t, sha)
    original = rec.path.read_bytes()
    rec.path.unlink()
    result = export_archive(
        db=db, key=api.services.audit_key, data_dir=data, out=tmp_path / "a.zip"
    )
    assert result.recordings == 1 and not result.missing_recordings
    with zipfile.ZipFile(tmp_path / "a.zip") as zf:
        assert zf.read(f"recordings/{t.id}.arrows") == original
    with db.writer() as s:  # a chunk changed: the export stops, naming the trial and chunk
        c = s.get(RecordingChunk, (t.id, 1))
        assert c is not None
        c.payload = bytes([c.payload[0] ^ 1]) + c.payload[1:]
        s.commit()
    with pytest.raises(PortableError, match=f"chunk 1 of the recording of trial {t.id}"):
        export_archive(db=db, key=api.services.audit_key, data_dir=data, out=tmp_path / "b.zip")
    assert sha256_file(tmp_path / "a.zip")
