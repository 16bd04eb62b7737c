"""Real faults for tests and benchmarks: a tmpfs of a chosen size, a disk filled to the last
byte, and the moment the controller's program stopped, read from its own telemetry.

Mounting needs root (``mount -t tmpfs``); every mount is undone when its block ends.
"""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from controller.control.safety import SafetyState
from controller.rt.link import LinkClient

__all__ = ["fill", "stopped_after", "tmpfs"]


@contextlib.contextmanager
def tmpfs(path: Path, size: str) -> Iterator[Path]:
    """A real tmpfs of ``size`` (``"3m"``) mounted on ``path``, unmounted afterwards."""
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size},mode=0700", "tmpfs", str(path)],
        check=True,
        capture_output=True,
    )
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False, capture_output=True)


def fill(directory: Path, name: str = "filler") -> tuple[Path, float]:
    """Append to ``directory/name`` until its disk is full, to the byte; return the file and
    the wall time (``time.time()``) from which the disk is full."""
    path = directory / name
    chunk = b"\0" * (256 * 1024)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    try:
        while True:
            try:
                os.write(fd, chunk)
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
                if len(chunk) == 1:
                    return path, time.time()
                chunk = chunk[: len(chunk) // 2]
    finally:
        os.close(fd)


def stopped_after(
    station: str, since: float, *, playing_at: float | None = None, timeout_s: float = 3.0
) -> float:
    """Seconds from ``since`` (wall time) to the sample at which the station's program stopped
    (its first sample no longer RUNNING after a RUNNING one, later than ``playing_at``, a wall
    time at which it was known to play; default ``since``), from the controller's telemetry
    ring (its ``utc_s``). Negative when it stopped before ``since`` (a watch that saw the disk
    fill up before it was full). AssertionError if it still plays after ``timeout_s``."""
    after = since if playing_at is None else playing_at
    client = LinkClient.attach(station)
    try:
        names = client.channel_names
        i_state, i_utc = names.index("safety_state"), names.index("utc_s")
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            _, rows, _ = client.read_since(-1)
            rows = rows[rows[:, i_utc] >= after - 0.002]
            running = rows[:, i_state] == int(SafetyState.RUNNING)
            ends = np.flatnonzero(running[:-1] & ~running[1:]) + 1
            if ends.size:
                return float(rows[ends[0], i_utc] - since)
            time.sleep(0.02)
        raise AssertionError(f"the program still plays {timeout_s:g} s after the fault")
    finally:
        client.detach()
