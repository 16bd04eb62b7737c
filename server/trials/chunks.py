"""A trial's recording in the database, chunk by chunk, for every station of the installation.

The recorder (:mod:`server.trials.recording`) writes its local Arrow IPC stream file first: that
file is the crash-safe copy, written and flushed batch by batch whatever the database does.
:class:`ChunkUploader` then copies the file's new bytes into ``recording_chunks`` (one row per
recorder batch: the Arrow messages exactly as they are in the file, already zstd-compressed by
Arrow, with their SHA-256) on a thread of its own, several chunks per transaction, so the
recorder's drain loop never waits for the database. When the database cannot be written the
chunks stay queued and are read again from the local file at the next try (backing off up to
:data:`RETRY_MAX_S`). The ``recordings`` row says what is stored; it is marked ``complete`` only
when the recorder has closed its file, every chunk is in, and the stored bytes put together
have the file's SHA-256. The concatenated chunks *are* the local file, byte for byte, so the
checksum a station exports is the one the recording station computed.

:func:`store_file` stores what is missing of a finished recording from its local file (a server
that was killed, or a database that was down longer than the uploader waited), and
:func:`locate_recording` is what every reader uses: the local file if present and intact, else
the database's chunks, each checked against its SHA-256 (:class:`RecordingCorruptError` names
the trial and the chunk); :class:`RecordingUnavailableError` says why neither will do (the
trial is still running, or its recording is complete nowhere). See docs/recordings.md.
"""

from __future__ import annotations

import hashlib
import io
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Literal

from sqlalchemy import func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.db.engine import Database
from server.db.models import UNFINISHED, RecordingChunk, RecordingStore, Trial, utcnow
from server.trials.recording import Recording, read_recording, sha256_file

__all__ = [
    "FORMAT",
    "RETRY_MAX_S",
    "ChunkUploader",
    "LocatedRecording",
    "RecordingCorruptError",
    "RecordingUnavailableError",
    "catch_up",
    "locate_recording",
    "read_stored",
    "store_file",
    "stored_state",
]

log = logging.getLogger(__name__)

#: What ``recordings.format`` says: the chunks put together are the recorder's file.
FORMAT = "arrow-ipc-stream+zstd"
#: Longest wait between two tries of a failed chunk write (s); the first waits RETRY_MIN_S.
RETRY_MIN_S = 0.2
RETRY_MAX_S = 5.0
#: How long the uploader keeps looking for the trial's stored outcome after the recording is
#: complete in the database, to mark ``trials.recording_complete`` (s).
OUTCOME_WAIT_S = 600.0
#: Chunks written in one transaction at most.
MAX_CHUNKS_PER_COMMIT = 16
#: Bytes of one chunk at most when a file is stored after the fact (:func:`store_file`).
FILE_CHUNK_BYTES = 1 << 20


class RecordingUnavailableError(Exception):
    """No complete copy of a trial's recording can be read (the message says why)."""

    def __init__(self, trial_id: str, status: str, why: str) -> None:
        super().__init__(why)
        self.trial_id = trial_id
        self.status = status


class RecordingCorruptError(RecordingUnavailableError):
    """A stored chunk (or the whole) does not have the SHA-256 it was stored with."""


@dataclass
class _Chunk:
    seq: int
    first_row: int
    rows: int
    start: int
    end: int


@dataclass
class UploadStats:
    """What an uploader did (figures for tests and the benchmark)."""

    chunks: int = 0
    bytes: int = 0
    commits: int = 0
    failures: int = 0
    commit_s: list[float] = field(default_factory=list)
    last_error: str | None = None


class ChunkUploader:
    """Copy a recorder's file into ``recording_chunks`` as it grows (see the module doc).

    Its thread starts with the first chunk. The recorder calls :meth:`chunk` after each flushed
    batch (a lock and an append: it never
    waits for the database) and :meth:`close` when its file is closed; :meth:`wait` tells
    whether everything is stored. :meth:`discard` drops a recording whose trial never started.
    """

    def __init__(
        self,
        db: Database,
        trial_id: str,
        path: str | Path,
        *,
        period_s: float = 0.25,
        outcome_wait_s: float = OUTCOME_WAIT_S,
        max_failures: int | None = None,
    ) -> None:
        self.db = db
        self.trial_id = trial_id
        self.path = Path(path)
        self.period_s = float(period_s)
        self.outcome_wait_s = float(outcome_wait_s)
        self.max_failures = max_failures  # None: try for as long as the process lives
        self.stats = UploadStats()
        self._cond = threading.Condition()
        self._pending: list[_Chunk] = []
        self._next_seq = 0
        self._last_end = 0
        self._final: tuple[str, int, int] | None = None  # sha256, rows, bytes
        self._discarded = False
        self._hash = hashlib.sha256()
        self._stored_rows = 0
        self.done = threading.Event()  # every chunk stored, the recording marked complete
        self.finished = threading.Event()  # the thread has ended (done, discarded or failed)
        self.error: str | None = None  # why it gave up (the stored bytes are not the file's)
        self._thread: threading.Thread | None = None
        self._sync = False  # store_file runs the loop itself

    # -- the recorder's side (its thread; never blocks on the database) ---------------------
    def start(self) -> ChunkUploader:
        """Start the uploader's thread (the first :meth:`chunk` does it too)."""
        with self._cond:
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name=f"chunks-{self.trial_id}", daemon=True
                )
                self._thread.start()
        return self

    def chunk(self, end: int, first_row: int, rows: int) -> None:
        """The file now holds ``end`` bytes; the new ones carry ``rows`` rows from ``first_row``."""
        with self._cond:
            if end > self._last_end:
                self._pending.append(_Chunk(self._next_seq, first_row, rows, self._last_end, end))
                self._next_seq += 1
                self._last_end = end
                self._cond.notify()
        if self._thread is None and not self._sync:
            self.start()

    def close(self, *, sha256: str, rows: int, size: int) -> None:
        """The recorder closed its file: ``size`` bytes, ``rows`` rows, this SHA-256."""
        self.chunk(size, rows, 0)  # the end-of-stream marker (and anything not yet queued)
        with self._cond:
            self._final = (sha256, int(rows), int(size))
            self._cond.notify()

    def discard(self) -> None:
        """The trial did not start: store nothing more (its rows go with the trial's)."""
        with self._cond:
            self._discarded = True
            self._pending.clear()
            self._cond.notify()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until the recording is complete in the database; True if it is."""
        return self.done.wait(timeout_s)

    # -- the uploader's thread ----------------------------------------------------------------
    def _run(self) -> None:
        backoff = RETRY_MIN_S
        try:
            while True:
                with self._cond:
                    if not self._pending and self._final is None and not self._discarded:
                        self._cond.wait(self.period_s)
                    if self._discarded:
                        return
                    batch = list(self._pending[:MAX_CHUNKS_PER_COMMIT])
                    final = self._final if len(batch) == len(self._pending) else None
                try:
                    if batch:
                        self._store(batch)
                        with self._cond:
                            del self._pending[: len(batch)]
                    if final is not None:
                        self._finalize(*final)
                        self.done.set()
                        self._mark_trial(final[0])
                        return
                    backoff = RETRY_MIN_S
                except _GiveUpError as exc:
                    self.error = str(exc)
                    log.error("recording of trial %s: %s", self.trial_id, exc)
                    return
                except Exception as exc:  # the database is away: try again from the file
                    self.stats.failures += 1
                    self.stats.last_error = f"{type(exc).__name__}: {exc}"
                    if self.max_failures is not None and self.stats.failures > self.max_failures:
                        self.error = self.stats.last_error
                        return
                    log.warning(
                        "recording of trial %s: %d chunk(s) not stored yet (%s); again in %.1f s",
                        self.trial_id, len(batch), self.stats.last_error, backoff,
                    )  # fmt: skip
                    time.sleep(backoff)
                    backoff = min(backoff * 2, RETRY_MAX_S)
        finally:
            self.finished.set()

    def _read(self, chunk: _Chunk) -> bytes:
        try:
            with open(self.path, "rb") as f:
                f.seek(chunk.start)
                data = f.read(chunk.end - chunk.start)
        except FileNotFoundError:
            raise _GiveUpError(
                f"its file {self.path} is gone before chunk {chunk.seq} was stored"
            ) from None
        if len(data) != chunk.end - chunk.start:
            raise _GiveUpError(f"its file {self.path} is shorter than chunk {chunk.seq} says")
        return data

    def _store(self, batch: list[_Chunk]) -> None:
        payloads = [self._read(c) for c in batch]  # from the local file, at every try
        t0 = time.perf_counter()
        with self.db.writer() as s:
            rec = s.get(RecordingStore, self.trial_id)
            if rec is None:
                if s.get(Trial, self.trial_id) is None:
                    raise _GiveUpError("its trial is not in the database (deleted)")
                rec = RecordingStore(trial_id=self.trial_id, format=FORMAT, chunks=0, rows=0)
                rec.bytes = 0
                rec.complete = False
                s.add(rec)
                s.flush()
            have = set(
                s.execute(
                    select(RecordingChunk.seq).where(
                        RecordingChunk.trial_id == self.trial_id,
                        RecordingChunk.seq.in_([c.seq for c in batch]),
                    )
                ).scalars()
            )  # a commit that succeeded although its caller saw an error
            for c, data in zip(batch, payloads, strict=True):
                if c.seq in have:
                    continue
                s.add(
                    RecordingChunk(
                        trial_id=self.trial_id,
                        seq=c.seq,
                        first_row=c.first_row,
                        rows=c.rows,
                        byte_offset=c.start,
                        payload=data,
                        sha256=hashlib.sha256(data).hexdigest(),
                    )
                )
            rec.chunks = batch[-1].seq + 1
            rec.rows = max(int(rec.rows), batch[-1].first_row + batch[-1].rows)
            rec.bytes = batch[-1].end
            rec.updated_at = utcnow()
            try:
                s.commit()
            except IntegrityError as exc:
                if s.get(Trial, self.trial_id) is None:
                    raise _GiveUpError("its trial is not in the database (deleted)") from exc
                raise
        self.stats.commit_s.append(time.perf_counter() - t0)
        self.stats.commits += 1
        for data in payloads:
            self._hash.update(data)
            self.stats.bytes += len(data)
        self.stats.chunks += len(batch)

    def _finalize(self, sha256: str, rows: int, size: int) -> None:
        if self._hash.hexdigest() != sha256 or self.stats.bytes != size:
            raise _GiveUpError(
                f"the stored chunks ({self.stats.bytes} bytes, SHA-256 {self._hash.hexdigest()}) "
                f"are not its file ({size} bytes, SHA-256 {sha256})"
            )
        with self.db.writer() as s:
            rec = s.get(RecordingStore, self.trial_id)
            if rec is None:
                raise _GiveUpError("its trial is not in the database (deleted)")
            rec.sha256 = sha256
            rec.rows = rows
            rec.bytes = size
            rec.complete = True
            rec.updated_at = utcnow()
            s.commit()

    def _mark_trial(self, sha256: str) -> None:
        """Once the trial's outcome is stored with this file's SHA-256, it says complete."""
        end = time.monotonic() + self.outcome_wait_s
        while time.monotonic() < end and not self._discarded:
            try:
                if _mark_trial_complete(self.db, self.trial_id, sha256):
                    return
            except Exception as exc:
                log.warning("trial %s: recording_complete not set yet: %s", self.trial_id, exc)
            time.sleep(0.5)


class _GiveUpError(Exception):
    """A chunk write that no retry can make succeed."""


def _mark_trial_complete(db: Database, trial_id: str, sha256: str) -> bool:
    """Set ``trials.recording_complete`` once the outcome is stored with ``sha256``; True when
    nothing is left to do (done, or the trial is gone or holds another file's checksum)."""
    with db.writer() as s:
        t = s.get(Trial, trial_id)
        if t is None or (t.recording_sha256 is not None and t.recording_sha256 != sha256):
            return True
        if t.status in UNFINISHED or t.recording_sha256 is None:
            return False  # the outcome is not stored yet
        if t.status == "interrupted":
            return True  # a cut-short recording stays incomplete, wherever it is
        s.execute(update(Trial).where(Trial.id == trial_id).values(recording_complete=True))
        s.commit()
    return True


def stored_state(s: Session, trial_id: str) -> tuple[int, int, bool]:
    """(chunks, bytes, complete) of a trial's recording in the database."""
    rec = s.get(RecordingStore, trial_id)
    if rec is None:
        return 0, 0, False
    return int(rec.chunks), int(rec.bytes), bool(rec.complete)


def store_file(db: Database, trial_id: str, path: str | Path, sha256: str | None = None) -> bool:
    """Store what the database lacks of the finished recording at ``path``; True when the
    recording is complete in the database afterwards (a server that was killed, or a database
    that was away longer than the uploader tried, catches up with this).

    ``sha256`` is the checksum the trial holds (default: the file's); a file that does not
    have it is not stored (it is not the trial's recording)."""
    p = Path(path)
    got = sha256_file(p)
    if sha256 is not None and got != sha256:
        raise ValueError(f"{p} has SHA-256 {got}, not the trial {trial_id}'s {sha256}")
    rows = read_recording(p).n_samples
    size = p.stat().st_size
    with db.reader() as s:
        chunks, stored, complete = stored_state(s, trial_id)
        # the stored bytes must be the file's: check them before adding to them
        h = hashlib.sha256()
        for (payload,) in s.execute(
            select(RecordingChunk.payload)
            .where(RecordingChunk.trial_id == trial_id)
            .order_by(RecordingChunk.seq)
        ):
            h.update(payload)
        stored_rows = s.execute(
            select(func.coalesce(func.sum(RecordingChunk.rows), 0)).where(
                RecordingChunk.trial_id == trial_id
            )
        ).scalar_one()
    if complete:
        return True
    with open(p, "rb") as f:
        head = f.read(stored)
    if hashlib.sha256(head).hexdigest() != h.hexdigest():
        raise ValueError(f"the chunks of trial {trial_id} in the database are not the file {p}")
    up = ChunkUploader(db, trial_id, p, outcome_wait_s=0.0, max_failures=2)
    up._sync = True
    up._next_seq, up._last_end, up._hash, up.stats.bytes = chunks, stored, h, stored
    offset = stored
    while offset < size:  # the tail in pieces; its rows are on the last one
        end = min(size, offset + FILE_CHUNK_BYTES)
        n = rows - int(stored_rows) if end == size else 0
        up.chunk(end, int(stored_rows), n)
        offset = end
    up.close(sha256=got, rows=rows, size=size)
    up._run()
    if up.done.is_set():
        _mark_trial_complete(db, trial_id, got)
    return up.done.is_set()


def catch_up(db: Database, data_dir: str | Path) -> list[str]:
    """Store in the database what is missing of every ended trial's recording whose file is in
    this data directory (run at start, after recovery: a server killed while it uploaded, or
    a database that was away); returns the trials now complete there. A file that does not
    have its trial's checksum is left alone (logged)."""
    with db.reader() as s:
        rows = s.execute(
            select(Trial.id, Trial.recording_path, Trial.recording_sha256)
            .outerjoin(RecordingStore, RecordingStore.trial_id == Trial.id)
            .where(
                Trial.status.not_in([str(u) for u in UNFINISHED]),
                Trial.recording_path != "",
                Trial.recording_sha256.is_not(None),
                (RecordingStore.trial_id.is_(None)) | (RecordingStore.complete.is_(False)),
            )
        ).all()
    done = []
    for trial_id, rel, sha in rows:
        file = Path(data_dir) / rel
        if not file.is_file():
            continue  # another station's, or lost here: nothing to add from this disk
        try:
            if store_file(db, trial_id, file, sha):
                done.append(trial_id)
        except Exception as exc:
            log.error("the recording of trial %s is not stored in the database: %s", trial_id, exc)
    if done:
        log.warning("stored the recordings of %d trial(s) in the database at start", len(done))
    return done


# ------------------------------------------------------------------------------ reading
@dataclass
class LocatedRecording:
    """Where a trial's complete recording was found, and its bytes' SHA-256."""

    trial_id: str
    source: Literal["file", "database"]
    sha256: str | None
    size: int
    path: Path | None = None
    data: bytes | None = None

    def open(self) -> BinaryIO:
        """The recording's bytes as a binary file."""
        if self.path is not None:
            return open(self.path, "rb")
        assert self.data is not None
        return io.BytesIO(self.data)

    def read(self) -> Recording:
        """The recording, read (see :func:`server.trials.recording.read_recording`)."""
        if self.path is not None:
            return read_recording(self.path)
        assert self.data is not None
        return read_recording(self.data, name=f"the database's recording of trial {self.trial_id}")

    @property
    def key(self) -> tuple[str, str, str | None, int]:
        """A key that changes when the bytes do (for caches)."""
        return (self.trial_id, self.source, self.sha256, self.size)


_SHA_CACHE: dict[tuple[str, int, int], str] = {}
_SHA_LOCK = threading.Lock()


def _file_sha256(path: Path) -> str:
    st = path.stat()
    k = (str(path), st.st_mtime_ns, st.st_size)
    with _SHA_LOCK:
        got = _SHA_CACHE.get(k)
    if got is None:
        got = sha256_file(path)
        with _SHA_LOCK:
            if len(_SHA_CACHE) > 4096:
                _SHA_CACHE.clear()
            _SHA_CACHE[k] = got
    return got


def locate_recording(s: Session, data_dir: str | Path, trial: Trial) -> LocatedRecording:
    """A trial's complete recording: the local file if present and intact, else the database's
    chunks, every one checked (see the module doc).

    Raises :class:`RecordingUnavailableError` (the trial is still running, it has no
    recording, or no complete copy is here or in the database) or
    :class:`RecordingCorruptError` (a stored chunk does not have its checksum)."""
    tid, status = trial.id, str(trial.status)
    if status in UNFINISHED:
        raise RecordingUnavailableError(
            tid, status, f"trial {tid} is {status}: its recording is complete once it has ended"
        )
    if not trial.recording_path:
        raise RecordingUnavailableError(
            tid, status, f"trial {tid} ({status}: {trial.reason}) has no recording"
        )
    file = Path(data_dir) / trial.recording_path
    want = trial.recording_sha256
    if file.is_file():
        got = _file_sha256(file) if want is not None else None
        if want is None or got == want:
            return LocatedRecording(tid, "file", want, file.stat().st_size, path=file)
        log.warning(
            "the recording file of trial %s (%s) has SHA-256 %s, not %s: reading the database's",
            tid, file, got, want,
        )  # fmt: skip
    blob = read_stored(
        s,
        tid,
        status=status,
        expected_sha256=want,
        where=f"this server's disk ({trial.recording_path})",
    )
    return LocatedRecording(tid, "database", hashlib.sha256(blob).hexdigest(), len(blob), data=blob)


def read_stored(
    s: Session,
    trial_id: str,
    *,
    status: str = "",
    expected_sha256: str | None = None,
    where: str = "this server's disk",
) -> bytes:
    """The bytes of a trial's recording put together from the database's chunks, every chunk
    and the whole checked against their SHA-256 (see :func:`locate_recording`)."""
    tid, want = trial_id, expected_sha256
    state = f" ({status})" if status else ""
    rec = s.get(RecordingStore, tid)
    if rec is None or not rec.complete:
        held = "no chunk" if rec is None else f"{rec.chunks} chunk(s), {rec.bytes} bytes, so far"
        raise RecordingUnavailableError(
            tid,
            status,
            f"the recording of trial {tid}{state} is not on {where} "
            f"and not complete in the database ({held})",
        )
    parts: list[bytes] = []
    offset = 0
    rows = s.execute(
        select(RecordingChunk).where(RecordingChunk.trial_id == tid).order_by(RecordingChunk.seq)
    ).scalars()
    for k, c in enumerate(rows):
        data = bytes(c.payload)
        if c.seq != k or c.byte_offset != offset:
            raise RecordingCorruptError(
                tid, status, f"the recording of trial {tid} in the database lacks chunk {k} "
                f"(found chunk {c.seq} at byte {c.byte_offset}, expected byte {offset})",
            )  # fmt: skip
        got = hashlib.sha256(data).hexdigest()
        if got != c.sha256:
            raise RecordingCorruptError(
                tid, status, f"chunk {c.seq} of the recording of trial {tid} in the database "
                f"has SHA-256 {got}, but it was stored with {c.sha256}",
            )  # fmt: skip
        parts.append(data)
        offset += len(data)
        s.expunge(c)
    blob = b"".join(parts)
    whole = hashlib.sha256(blob).hexdigest()
    if offset != rec.bytes or whole != rec.sha256 or (want is not None and whole != want):
        raise RecordingCorruptError(
            tid, status, f"the recording of trial {tid} in the database ({offset} bytes, SHA-256 "
            f"{whole}) is not the one recorded ({rec.bytes} bytes, SHA-256 {want or rec.sha256})",
        )  # fmt: skip
    return blob
