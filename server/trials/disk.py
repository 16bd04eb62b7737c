"""Disk space for trials: what a recording needs, what is free, and a full disk told apart.

A trial writes to two places: its recording (``<data dir>/recordings``, which may be a disk of
its own) and the database (the SQLite file in the data directory, or PostgreSQL). Either may
fill up while a program plays. What this module gives the trial code:

* :func:`recording_bytes_needed` - an upper bound of a recording's size: every sample as the
  recorder writes it before compression (``tick`` int64, ``utc_s`` float64, the recorded
  channels float32), plus a tenth and a fixed margin for the Arrow framing of the batches;
* :func:`free_bytes` - the free space of the disk a directory is on (``statvfs``, a few us);
* :func:`is_disk_full` - whether an exception says the disk is full (``ENOSPC``, SQLite's
  ``SQLITE_FULL``, PostgreSQL's ``53100 disk_full``);
* :class:`OutcomeReserve` - a file of :data:`RESERVE_BYTES` kept in the data directory while
  the disk has room, and deleted when a trial's outcome cannot be stored for want of space: the
  outcome and its audit row then fit in the space it held.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import shutil
import threading
from pathlib import Path

from server.trials.recording import RECORDED_CHANNELS

__all__ = [
    "BYTES_PER_SAMPLE",
    "LOW_WATER_BYTES",
    "RESERVE_BYTES",
    "OutcomeReserve",
    "disk_full_text",
    "free_bytes",
    "is_disk_full",
    "recording_bytes_needed",
]

log = logging.getLogger(__name__)

#: Bytes of one recorded sample before compression: tick (int64), utc_s (float64), channels.
BYTES_PER_SAMPLE = 8 + 8 + 4 * len(RECORDED_CHANNELS)
#: Fixed margin of a recording's estimate: the stream's schema and each batch's framing.
RECORDING_MARGIN_BYTES = 256 * 1024
#: A running trial is stopped when either of its disks has less than this free: the recorder's
#: next batch (500 samples, ~100 kB) or the outcome's commit may no longer fit.
LOW_WATER_BYTES = 512 * 1024
#: Size of the outcome reserve (a trial's outcome, audit row and event take a few pages of the
#: SQLite write-ahead log; measured ~40 kB).
RESERVE_BYTES = 1024 * 1024
RESERVE_NAME = "outcome-reserve"

_PG_DISK_FULL = "53100"


def recording_bytes_needed(n_samples: int) -> int:
    """Upper bound (bytes) of the recording of a program of ``n_samples`` samples."""
    return int(n_samples * BYTES_PER_SAMPLE * 1.1) + RECORDING_MARGIN_BYTES


def free_bytes(path: str | os.PathLike[str]) -> int:
    """Free bytes (for this user) on the disk ``path`` is on; its nearest existing parent if
    ``path`` does not exist yet."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return int(shutil.disk_usage(p).free)


def is_disk_full(exc: BaseException) -> bool:
    """True if ``exc`` (or what it wraps) says that the disk is full."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if getattr(e, "errno", None) == errno.ENOSPC:
            return True
        if getattr(e, "sqlite_errorname", None) == "SQLITE_FULL":
            return True
        if getattr(e, "sqlstate", None) == _PG_DISK_FULL:
            return True
        text = str(e)
        if "No space left on device" in text or "database or disk is full" in text:
            return True
        e = getattr(e, "orig", None) or e.__cause__ or e.__context__
    return False


def disk_full_text(where: str, path: str | os.PathLike[str]) -> str:
    """``"the <where> disk is full (N bytes free on <path>)"``."""
    try:
        free = f"{free_bytes(path)} bytes free"
    except OSError:
        free = "free space unknown"
    return f"the {where} disk is full ({free} on {path})"


class OutcomeReserve:
    """A file that holds :data:`RESERVE_BYTES` of the data directory's disk for outcomes."""

    def __init__(self, data_dir: str | os.PathLike[str], size: int = RESERVE_BYTES) -> None:
        self.path = Path(data_dir) / RESERVE_NAME
        self.size = int(size)
        self._lock = threading.Lock()

    @property
    def held(self) -> bool:
        """The reserve's space is held (the file is there, whole)."""
        try:
            return self.path.stat().st_size >= self.size
        except OSError:
            return False

    def fill(self) -> bool:
        """Take the reserve again if the disk has room for it and more; True if it is held."""
        with self._lock:
            if self.size <= 0 or self.held:
                return self.size <= 0 or self.held
            try:
                if free_bytes(self.path.parent) < 2 * self.size:
                    return False
                with open(self.path, "wb") as f:
                    # real blocks, not a sparse file: tmpfs and ext4 count these as used
                    os.posix_fallocate(f.fileno(), 0, self.size)
                return True
            except OSError as exc:
                log.warning("could not take the outcome reserve %s: %s", self.path, exc)
                with contextlib.suppress(OSError):
                    self.path.unlink()
                return False

    def release(self) -> bool:
        """Give the reserve's space back to the disk; True if there was any to give."""
        with self._lock:
            try:
                self.path.unlink()
            except FileNotFoundError:
                return False
            log.warning("released the outcome reserve %s (the data disk is full)", self.path)
            return True
