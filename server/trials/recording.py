"""Loss-free recording of a trial's 1 kHz samples into durable, crash-safe files.

Storage format: one Apache Arrow IPC *stream* file per trial (``<trial>.arrows``), chosen because
it is append-only and self-describing: every batch is written and flushed as it comes, so after
a kill -9 of the server the file is readable up to its last complete batch, and nothing has to
be rewritten at the end (Parquet, by contrast, writes its footer at close: a killed writer leaves
an unreadable file). Batches are compressed with zstd. Columns:

* ``tick`` (int64) - the controller's tick index, the time base;
* ``utc_s`` (float64) - UTC wall time of the sample;
* the recorded channels (float32): reference angles/velocities/torques, measured angles,
  velocities and spring torques, commanded torques, valve commands, chamber and supply
  pressures, safety state, mode, fault bits and the program index (:data:`RECORDED_CHANNELS`).

The schema's metadata carries each channel's unit, the trial id and the recording start. At
about 200 bytes per sample before compression a 30-minute recording stays under 400 MB.

:class:`TrialRecorder` drains the station's telemetry ring (``LinkClient.read_since``) on its own
thread, keeps every sample between the trial's first and last program sample, counts what the
ring lost (0 in a normal run: the ring holds 16 s and the recorder drains it every 50 ms), and at
the end writes a SHA-256 of the file. Samples are drained every 50 ms and written in batches of
half a second, so a killed server loses at most the last half second of a running trial.
:func:`read_recording` reads a file back, complete or cut short (a writer killed mid-batch
leaves a cut-off last batch, which is dropped and reported), or the same bytes put together from
the database. A recorder given a :class:`ChunkSink` (:class:`server.trials.chunks.ChunkUploader`)
tells it of every flushed batch, so that the database holds a copy of the file as it grows
(docs/recordings.md); the file is always written first.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from controller.control.station import CHANNELS

__all__ = [
    "RECORDED_CHANNELS",
    "ChunkSink",
    "Recording",
    "RecordingStats",
    "SampleSource",
    "TrialRecorder",
    "read_recording",
    "sha256_file",
]

log = logging.getLogger(__name__)

_GROUPS = (
    "ref_q",
    "ref_qd",
    "ref_tau",
    "q",
    "qd",
    "tau_meas",
    "tau_ref",
    "valve",
    "pressure_a",
    "pressure_b",
)
_SCALARS = (
    "supply_pressure",
    "safety_state",
    "mode",
    "faults_latched",
    "faults_active",
    "program_id",
    "program_index",
)
#: The channels a trial recording keeps (a subset of the station's telemetry).
RECORDED_CHANNELS: tuple[str, ...] = (
    tuple(f"{g}_q{j}" for g in _GROUPS for j in range(1, 5)) + _SCALARS
)
_UNITS = dict(CHANNELS)


class ChunkSink(Protocol):
    """Where the recorder says what it has flushed (:class:`server.trials.chunks.ChunkUploader`:
    the database copy). Called on the recorder's thread; must not block."""

    def chunk(self, end: int, first_row: int, rows: int) -> None: ...

    def close(self, *, sha256: str, rows: int, size: int) -> None: ...

    def wait(self, timeout_s: float | None = None) -> bool: ...

    def discard(self) -> None: ...


class SampleSource(Protocol):
    """What the recorder reads: the station's link client (or a stand-in in tests)."""

    @property
    def channel_names(self) -> tuple[str, ...]: ...

    def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]: ...


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _schema(trial_id: str, start_utc: float) -> pa.Schema:
    fields = [pa.field("tick", pa.int64()), pa.field("utc_s", pa.float64())]
    fields += [
        pa.field(name, pa.float32(), metadata={"unit": _UNITS[name]}) for name in RECORDED_CHANNELS
    ]
    return pa.schema(
        fields,
        metadata={
            "format": "limpact-trial-recording/1",
            "trial_id": trial_id,
            "start_utc_s": repr(start_utc),
            "sampling_frequency_hz": "1000",
        },
    )


@dataclass
class RecordingStats:
    """What a recorder wrote (also while it is still running)."""

    samples: int = 0
    lost: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    batches: int = 0
    sha256: str | None = None
    bytes: int = 0
    complete: bool = False
    error: str | None = None
    stored: bool = False  # every chunk is in the database too (with a sink)


class TrialRecorder:
    """Drain a station's ring into an Arrow IPC stream file for one trial.

    Parameters
    ----------
    source : SampleSource
        The station's link client.
    path : path
        The file to write (created; an existing file is refused).
    trial_id : str
        Stored in the file's metadata.
    start_after_tick : int
        Record samples with ticks after this one (the tick current when the trial was
        started; -1 for everything in the ring).
    stop_when : callable, optional
        ``stop_when(ticks, samples) -> bool``: called on every batch; when it returns True the
        recorder writes that batch and finishes (e.g. the program has ended).
    period_s : float
        How often the ring is drained.
    on_error : callable, optional
        ``on_error(exc)``: called on the recorder's thread the moment a drain or a write fails
        (a full disk: ``OSError`` ENOSPC), before the file is closed; the trial stops its
        program there. The recorder then finishes, with ``stats.error`` saying why.
    sink : ChunkSink, optional
        Told of every flushed batch and of the closed file (the database copy of the recording,
        :mod:`server.trials.chunks`). With a sink, ``stats.complete`` is True only once the sink
        says every chunk is stored (waiting at most ``sink_wait_s`` at the end).
    """

    def __init__(
        self,
        source: SampleSource,
        path: str | os.PathLike[str],
        trial_id: str,
        *,
        start_after_tick: int = -1,
        stop_when: Callable[[np.ndarray, np.ndarray], bool] | None = None,
        period_s: float = 0.05,
        batch_samples: int = 500,
        on_error: Callable[[BaseException], None] | None = None,
        sink: ChunkSink | None = None,
        sink_wait_s: float = 5.0,
    ) -> None:
        names = tuple(source.channel_names)
        missing = [c for c in RECORDED_CHANNELS if c not in names]
        if missing:
            raise ValueError(f"the station does not publish channels {missing}")
        # utc_s first, then the recorded channels: one fancy-index copy per drain
        self._sel = np.array([names.index("utc_s")] + [names.index(c) for c in RECORDED_CHANNELS])
        self.source = source
        self.path = Path(path)
        self.trial_id = trial_id
        self.stats = RecordingStats()
        self._last_tick = int(start_after_tick)
        self._stop_when = stop_when
        self._on_error = on_error
        self._sink = sink
        self._sink_wait_s = float(sink_wait_s)
        self._period_s = float(period_s)
        self._batch_samples = int(batch_samples)
        self._pending_ticks: list[np.ndarray] = []
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self._stop = threading.Event()
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # noqa: SIM115 - closed in _finish
        self._schema = _schema(trial_id, time.time())
        self._writer: ipc.RecordBatchStreamWriter | None = ipc.new_stream(
            self._file,
            self._schema,
            options=ipc.IpcWriteOptions(compression="zstd"),
        )
        # The schema reaches the OS now (Arrow writes it with the first batch, so an empty one
        # goes first): a recorder killed before its first samples leaves an empty but readable
        # stream, not an empty file.
        self._writer.write_batch(pa.RecordBatch.from_pylist([], schema=self._schema))
        self._file.flush()
        if self._sink is not None:
            self._sink.chunk(self._file.tell(), 0, 0)

    # -- running ------------------------------------------------------------------------
    def start(self) -> TrialRecorder:
        """Start draining on a background thread."""
        self._thread = threading.Thread(
            target=self._run, name=f"recorder-{self.trial_id}", daemon=True
        )
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.drain_once():
                    break
                self._stop.wait(self._period_s)
            self.drain_once()
        except Exception as exc:  # recorded and reported, never silently lost
            self.stats.error = f"{type(exc).__name__}: {exc}"
            if self._on_error is not None:
                try:
                    self._on_error(exc)
                except Exception:
                    log.exception("recorder %s: its error callback failed", self.trial_id)
            log.exception("recorder %s failed", self.trial_id)
        finally:
            self._finish()

    def drain_once(self) -> bool:
        """Read what is new in the ring and keep it; True when ``stop_when`` said so.

        Kept samples are written as one batch once half a second has gathered (and at the end).
        """
        with self._lock:
            if self._writer is None:
                return True
            ticks, samples, lost = self.source.read_since(self._last_tick)
            if self.stats.first_tick is not None or self._pending_n or ticks.size:
                self.stats.lost += int(lost)
            if ticks.size == 0:
                return False
            stop = bool(self._stop_when(ticks, samples)) if self._stop_when else False
            self._pending_ticks.append(ticks.astype(np.int64))
            self._pending.append(samples[:, self._sel])
            self._pending_n += int(ticks.size)
            self._last_tick = int(ticks[-1])
            if stop or self._pending_n >= self._batch_samples:
                self._write_pending()
            return stop

    def _write_pending(self) -> None:
        if not self._pending_n:
            return
        ticks = np.concatenate(self._pending_ticks)
        samples = np.concatenate(self._pending)
        self._pending_ticks.clear()
        self._pending.clear()
        self._pending_n = 0
        cols: list[pa.Array] = [pa.array(ticks), pa.array(samples[:, 0].astype(np.float64))]
        block = samples[:, 1:].astype(np.float32)
        cols += [pa.array(block[:, i]) for i in range(block.shape[1])]
        assert self._writer is not None
        self._writer.write_batch(pa.record_batch(cols, schema=self._schema))
        self._file.flush()  # in the OS after every batch: a killed process loses nothing more
        st = self.stats
        if self._sink is not None:  # the database copy follows, off this thread
            self._sink.chunk(self._file.tell(), st.samples, int(ticks.size))
        if st.first_tick is None:
            st.first_tick = int(ticks[0])
        st.last_tick = int(ticks[-1])
        st.samples += int(ticks.size)
        st.batches += 1

    def stop(self, timeout_s: float = 5.0) -> RecordingStats:
        """Drain what is left, close the file, checksum it; return the statistics."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        else:
            self._finish()
        self._done.wait(timeout_s)
        return self.stats

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait until the recorder has finished by itself (``stop_when``); True if it did."""
        return self._done.wait(timeout_s)

    def _finish(self) -> None:
        try:
            with self._lock:
                writer = self._writer
                if writer is not None:
                    try:
                        self._write_pending()
                        writer.close()
                        self._file.flush()
                        os.fsync(self._file.fileno())
                    finally:
                        self._writer = None
                        self._file.close()
                    self.stats.bytes = self.path.stat().st_size
                    self.stats.sha256 = sha256_file(self.path)
                    self.stats.complete = self.stats.error is None
                    sink = self._sink
                    if sink is not None:
                        sink.close(
                            sha256=self.stats.sha256, rows=self.stats.samples, size=self.stats.bytes
                        )
            # Complete only when the database holds it too (the sink goes on trying after
            # this; it marks the trial complete when it is done).
            if self._sink is not None and self.stats.complete:
                self.stats.stored = self._sink.wait(self._sink_wait_s)
                self.stats.complete = self.stats.stored
        except Exception as exc:  # the file could not be closed: say so, and end anyway
            log.exception("recorder %s could not finish its file", self.trial_id)
            if self.stats.error is None:
                self.stats.error = f"{type(exc).__name__}: {exc}"
            self.stats.complete = False
        finally:
            self._done.set()  # whoever waits for the recorder must never wait forever


@dataclass
class Recording:
    """A recording read back from disk."""

    path: Path
    ticks: np.ndarray
    utc_s: np.ndarray
    channels: dict[str, np.ndarray]
    units: dict[str, str]
    metadata: dict[str, str]
    truncated: bool  # True when the file ends in a cut-off batch (the writer was killed)
    batches: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.ticks.size)

    def gaps(self) -> int:
        """Samples missing inside the recording (ticks that should be there and are not)."""
        if self.ticks.size < 2:
            return 0
        return int(np.sum(np.diff(self.ticks) - 1))

    def group(self, name: str) -> np.ndarray:
        """(n, 4) array of a per-joint channel group such as ``"q"``."""
        return np.column_stack([self.channels[f"{name}_q{j}"] for j in range(1, 5)])


def read_recording(path: str | os.PathLike[str] | bytes, *, name: str = "") -> Recording:
    """Read a trial recording, also one whose writer was killed mid-batch.

    ``path`` is a file, or the recording's bytes (the database's chunks put together; ``name``
    then says where they are from, in errors)."""
    if isinstance(path, bytes):
        p = Path(name or "<recording bytes>")
        opened: Any = io.BytesIO(path)
    else:
        p = Path(path)
        opened = open(p, "rb")  # noqa: SIM115 - closed by the with below
    batches: list[pa.RecordBatch] = []
    truncated = False
    with opened as f:
        try:
            reader = ipc.open_stream(f)
        except (pa.ArrowInvalid, OSError) as exc:
            raise ValueError(f"{p} is not a readable trial recording: {exc}") from None
        schema = reader.schema
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError, EOFError):
                truncated = True  # a cut-off last batch: keep everything before it
                break
    meta = {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()}
    if not meta.get("format", "").startswith("limpact-trial-recording"):
        raise ValueError(f"{p} is an Arrow stream but not a LIMPACT trial recording")
    table = pa.Table.from_batches(batches, schema=schema)
    names = [n for n in schema.names if n not in ("tick", "utc_s")]
    units = {}
    for name in names:
        fmeta = schema.field(name).metadata or {}
        units[name] = fmeta.get(b"unit", b"").decode()
    return Recording(
        path=p,
        ticks=table.column("tick").to_numpy(),
        utc_s=table.column("utc_s").to_numpy(),
        channels={n: table.column(n).to_numpy() for n in names},
        units=units,
        metadata=meta,
        truncated=truncated,
        batches=len(batches),
    )
