"""The byte layout of the shared-memory link between the 1 kHz controller and the server.

One segment per station, a file ``/dev/shm/limpact-<station>`` mapped with :mod:`mmap` and seen
through numpy views. The controller creates it (:meth:`ControllerLink.create`) and removes it on
:meth:`ControllerLink.close`; the server and tools attach to it (:meth:`LinkClient.attach`).
The byte layout is written down in ``docs/shared-memory.md``; the header is self-describing
(sizes, offsets and a JSON list of channel names and units).

What lives in the segment:

* the newest sample under a seqlock (:meth:`ControllerLink.publish`, :meth:`LinkClient.newest`);
* a telemetry ring of every sample with its tick, so that a reader knows exactly how many
  samples it lost (:meth:`LinkClient.read_since`);
* a command mailbox server -> controller with acknowledgements
  (:meth:`LinkClient.send_command`, :meth:`ControllerLink.poll_command`,
  :meth:`ControllerLink.ack`);
* a program buffer, a trial compiled into per-sample references
  (:meth:`LinkClient.write_program`, :meth:`ControllerLink.program`);
* heartbeats both ways and a black box (a frozen copy of the last samples before a trip).

This module holds what both sides share: the constants, the header, the region offsets and
their numpy views, the records, the errors and the station helpers. The controller's side is
:mod:`controller.rt.link.writer`, the clients' side :mod:`controller.rt.link.client`.

Why not :mod:`multiprocessing.shared_memory`: on Python 3.11 its resource tracker unlinks a
segment when any process that attached to it exits. Why a plain file: ``flock`` on it makes one
controller per station, and a segment left by a killed controller is detected and taken over.

Concurrency rules. The controller never waits on a reader: every structure the controller writes
is read with a seqlock or a counter that is checked before and after the copy, so a reader
retries or drops data, never the writer. The correctness of these seqlocks relies on x86-64
(TSO) ordering: stores become visible in program order and loads are not reordered with other
loads. Python offers no memory barriers; on ARM (weakly ordered) the seqlocks would need real
barriers (store-release / load-acquire, ``dmb ish``), e.g. through a small C extension, or the
link would have to use a lock. ``_check_platform`` warns when the machine is not x86-64.

Only the standard library and numpy are imported (the controller process stays light).
"""

from __future__ import annotations

import contextlib
import enum
import fcntl
import json
import logging
import mmap
import os
import platform
import re
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.commands import CommandKind
from controller.device import N_JOINTS

__all__ = [
    "BLACKBOX_CAPACITY",
    "COMMAND_PAYLOAD_LEN",
    "LAYOUT_VERSION",
    "MAGIC",
    "REASON_MAX_BYTES",
    "RING_CAPACITY",
    "SHM_DIR",
    "Ack",
    "AckStatus",
    "Command",
    "LayoutMismatchError",
    "LinkError",
    "LinkInfo",
    "Program",
    "ProgramState",
    "ProgramUnavailableError",
    "StationBusyError",
    "TripSnapshot",
    "check_station",
    "pid_alive",
    "segment_path",
    "station_holder_pid",
]

logger = logging.getLogger(__name__)

MAGIC = b"LIMPACT1"
LAYOUT_VERSION = 1
SHM_DIR = Path("/dev/shm")
RING_CAPACITY = 16384
BLACKBOX_CAPACITY = 2000
COMMAND_PAYLOAD_LEN = 32
REASON_MAX_BYTES = 200
MAX_CHANNELS = 1024

_STATION_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,31}")
_PAGE = 4096
_LINE = 64
# Fixed part of the header: see docs/shared-memory.md for every field.
_HEADER_FMT = "<8sIIQIIQQQIIqqqd8Q"
_HEADER_FIXED_SIZE = struct.calcsize(_HEADER_FMT)  # 160 bytes
_JSON_OFFSET = 256
_MAX_JSON_SIZE = 1 << 20
_OFFSET_NAMES = (
    "controller_beat",
    "server_beat",
    "state",
    "mailbox",
    "ack",
    "ring",
    "program",
    "blackbox",
)
# A seqlock writer holds the sequence odd for about a microsecond, but the kernel may preempt it
# right then for a whole time slice (milliseconds on a busy machine). A reader spins a little,
# then sleeps briefly between tries, and gives up only after _SEQLOCK_PATIENCE_S: then the
# writer has most likely died in the middle of a write.
_SEQLOCK_SPINS = 64
_SEQLOCK_BACKOFF_S = 20e-6
_SEQLOCK_PATIENCE_S = 0.5
_RING_READ_ATTEMPTS = 8
_ACK_POLL_S = 50e-6
_INT_TYPES = (int, np.integer)


class LinkError(RuntimeError):
    """A problem with the shared-memory link that is not a bad argument."""


class StationBusyError(LinkError):
    """Another live controller holds the station's segment."""


class LayoutMismatchError(LinkError):
    """The segment is not a LIMPACT link of this layout (magic, version or sizes differ)."""


class ProgramUnavailableError(LinkError):
    """The program asked for is not (or no longer) the ready program in the buffer."""


class AckStatus(enum.IntEnum):
    """The controller's answer to a command."""

    ACCEPTED = 1
    REFUSED = 2


class ProgramState(enum.IntEnum):
    """State of the program buffer; the controller plays only a READY program."""

    EMPTY = 0
    WRITING = 1
    READY = 2


@dataclass(frozen=True)
class Command:
    """A command as the controller receives it from :meth:`ControllerLink.poll_command`."""

    seq: int
    kind: CommandKind
    payload: npt.NDArray[np.float64]


@dataclass(frozen=True)
class Ack:
    """The acknowledgement of a command, as :meth:`LinkClient.send_command` returns it."""

    seq: int
    status: AckStatus
    reason: str

    @property
    def accepted(self) -> bool:
        """True when the controller accepted the command."""
        return self.status is AckStatus.ACCEPTED


@dataclass(frozen=True)
class TripSnapshot:
    """The black box as read back: the samples frozen when a fault tripped (oldest first)."""

    trip_tick: int
    ticks: npt.NDArray[np.int64]
    samples: npt.NDArray[np.float64]


@dataclass(frozen=True)
class LinkInfo:
    """What the segment header says about the controller that created it."""

    station: str
    path: Path
    layout_version: int
    controller_pid: int
    start_utc_ns: int
    start_monotonic_ns: int
    rate_hz: float
    ring_capacity: int
    program_capacity: int
    blackbox_capacity: int
    command_payload_len: int
    channel_names: tuple[str, ...]
    channel_units: tuple[str, ...]
    segment_size: int


@dataclass(frozen=True)
class Program:
    """Read-only views of a ready program in the segment (shape (n_samples, 4) each).

    The views stay valid only while the program is not overwritten. Check :meth:`intact` after
    reading each row and use the row only if it returns True: a client that starts writing a new
    program makes it False before it changes any value (the program buffer is a seqlock too).
    """

    program_id: int
    n_samples: int
    ref_angle_rad: npt.NDArray[np.float64]
    ref_velocity_rad_s: npt.NDArray[np.float64]
    ref_torque_nm: npt.NDArray[np.float64]
    _version: int = field(repr=False)
    _version_view: npt.NDArray[np.uint64] = field(repr=False)

    def intact(self) -> bool:
        """True while the buffer still holds this program unchanged."""
        return int(self._version_view[0]) == self._version


def check_station(station: str) -> str:
    """Return ``station`` if it is a valid station name, else raise ``ValueError``.

    Allowed: 1-32 characters, lower-case letters, digits, ``_`` and ``-``, starting with a
    letter or digit (the name becomes part of a file name in /dev/shm).
    """
    if not isinstance(station, str) or _STATION_RE.fullmatch(station) is None:
        raise ValueError(
            f"station {station!r} is not a valid station name; allowed: 1-32 characters "
            "[a-z0-9_-], starting with a letter or digit"
        )
    return station


def segment_path(station: str) -> Path:
    """Return the path of the station's segment, ``/dev/shm/limpact-<station>``."""
    return SHM_DIR / f"limpact-{check_station(station)}"


def _check_platform() -> None:
    machine = platform.machine().lower()
    if machine not in ("x86_64", "amd64"):
        logger.warning(
            "the shared-memory link's seqlocks rely on x86-64 memory ordering; this machine is "
            "%s, where they need memory barriers (see docs/shared-memory.md)",
            machine,
        )


class _Patience:
    """Retry pacing of a seqlock reader: spin first, then sleep, then give up."""

    __slots__ = ("deadline", "tries")

    def __init__(self) -> None:
        self.tries = 0
        self.deadline = 0.0

    def again(self) -> bool:
        """Call after a failed try; False when the reader should give up."""
        self.tries += 1
        if self.tries < _SEQLOCK_SPINS:
            return True
        now = time.monotonic()
        if self.tries == _SEQLOCK_SPINS:
            self.deadline = now + _SEQLOCK_PATIENCE_S
        elif now > self.deadline:
            return False
        time.sleep(_SEQLOCK_BACKOFF_S)
        return True


def _align(n: int, to: int) -> int:
    return (n + to - 1) // to * to


@dataclass(frozen=True)
class _Layout:
    """Sizes and byte offsets of every region, computed from the segment's parameters."""

    n_channels: int
    json_size: int
    ring_capacity: int
    program_capacity: int
    blackbox_capacity: int
    payload_len: int
    reason_capacity: int
    header_size: int
    offsets: tuple[int, ...]
    segment_size: int

    @classmethod
    def build(
        cls,
        *,
        n_channels: int,
        json_size: int,
        ring_capacity: int,
        program_capacity: int,
        blackbox_capacity: int,
        payload_len: int = COMMAND_PAYLOAD_LEN,
        reason_capacity: int = REASON_MAX_BYTES,
    ) -> _Layout:
        header_size = _align(_JSON_OFFSET + json_size, _PAGE)
        row_bytes = 8 * (1 + n_channels)
        sizes = (
            _LINE,  # controller beat: tick, monotonic ns, closed flag
            _LINE,  # server beat: counter, monotonic ns
            _align(16 + 8 * n_channels, _LINE),  # state: seq, tick, values
            _align(24 + 8 * payload_len, _LINE),  # mailbox: version, seq, kind, n, payload
            _align(24 + reason_capacity, _LINE),  # ack: version, seq, status, len, reason
            _align(_LINE + ring_capacity * row_bytes, _LINE),  # ring: counter, first tick, rows
            _align(2 * _LINE + 3 * program_capacity * N_JOINTS * 8, _LINE),  # program
            _align(_LINE + blackbox_capacity * row_bytes, _LINE),  # black box
        )
        offsets = []
        off = header_size
        for size in sizes:
            offsets.append(off)
            off += size
        return cls(
            n_channels=n_channels,
            json_size=json_size,
            ring_capacity=ring_capacity,
            program_capacity=program_capacity,
            blackbox_capacity=blackbox_capacity,
            payload_len=payload_len,
            reason_capacity=reason_capacity,
            header_size=header_size,
            offsets=tuple(offsets),
            segment_size=_align(off, _PAGE),
        )

    def offset(self, name: str) -> int:
        return self.offsets[_OFFSET_NAMES.index(name)]


def _view(mm: mmap.mmap, dtype: str, offset: int, shape: tuple[int, ...] | int) -> npt.NDArray[Any]:
    return np.ndarray(shape, dtype=np.dtype(dtype), buffer=mm, offset=offset)


class _Views:
    """numpy views of every region of a mapped segment (both sides build the same views)."""

    def __init__(self, mm: mmap.mmap, layout: _Layout) -> None:
        n = layout.n_channels
        o = layout.offset
        self.ctrl_beat = _view(mm, "<i8", o("controller_beat"), 3)  # tick, ns, closed
        self.server_beat = _view(mm, "<i8", o("server_beat"), 2)  # counter, ns
        s = o("state")
        self.state_seq = _view(mm, "<u8", s, 1)
        self.state_tick = _view(mm, "<i8", s + 8, 1)
        self.state_vals = _view(mm, "<f8", s + 16, n)
        m = o("mailbox")
        self.mbox_u64 = _view(mm, "<u8", m, 2)  # version, seq
        self.mbox_u32 = _view(mm, "<u4", m + 16, 2)  # kind, payload length
        self.mbox_payload = _view(mm, "<f8", m + 24, layout.payload_len)
        a = o("ack")
        self.ack_u64 = _view(mm, "<u8", a, 2)  # version, acknowledged seq
        self.ack_u32 = _view(mm, "<u4", a + 16, 2)  # status, reason length
        self.ack_reason = _view(mm, "u1", a + 24, layout.reason_capacity)
        r = o("ring")
        cap = layout.ring_capacity
        self.ring_counter = _view(mm, "<u8", r, 1)
        self.ring_first_tick = _view(mm, "<i8", r + 8, 1)
        self.ring_rows_i64 = _view(mm, "<i8", r + _LINE, (cap, 1 + n))
        self.ring_rows_f64 = _view(mm, "<f8", r + _LINE, (cap, 1 + n))
        self.ring_ticks = self.ring_rows_i64[:, 0]
        self.ring_vals = self.ring_rows_f64[:, 1:]
        p = o("program")
        self.prog_version = _view(mm, "<u8", p, 1)
        self.prog_state = _view(mm, "<u4", p + 8, 1)
        self.prog_id_n = _view(mm, "<u8", p + 16, 2)  # program id, number of samples
        self.prog_playing = _view(mm, "<u8", p + _LINE, 1)
        self.prog_data = _view(mm, "<f8", p + 2 * _LINE, (3, layout.program_capacity, N_JOINTS))
        b = o("blackbox")
        self.bb_version = _view(mm, "<u8", b, 1)
        self.bb_valid = _view(mm, "<u4", b + 8, 1)
        self.bb_trip_tick = _view(mm, "<i8", b + 16, 1)
        self.bb_count = _view(mm, "<u8", b + 24, 1)
        self.bb_rows_i64 = _view(mm, "<i8", b + _LINE, (layout.blackbox_capacity, 1 + n))
        self.bb_rows_f64 = _view(mm, "<f8", b + _LINE, (layout.blackbox_capacity, 1 + n))


def _pack_header(mm: mmap.mmap, layout: _Layout, blob: bytes, *, pid: int, rate_hz: float) -> None:
    struct.pack_into(
        _HEADER_FMT,
        mm,
        0,
        MAGIC,
        LAYOUT_VERSION,
        layout.header_size,
        layout.segment_size,
        layout.n_channels,
        layout.json_size,
        layout.ring_capacity,
        layout.program_capacity,
        layout.blackbox_capacity,
        layout.payload_len,
        layout.reason_capacity,
        pid,
        time.time_ns(),
        time.monotonic_ns(),
        rate_hz,
        *layout.offsets,
    )
    mm[_JSON_OFFSET : _JSON_OFFSET + len(blob)] = blob


def _parse_header(buf: bytes, file_size: int, path: Path) -> tuple[_Layout, dict[str, Any]]:
    """Check the header against this module's layout; return the layout and header fields."""
    where = f"segment {path}"
    if len(buf) < _HEADER_FIXED_SIZE:
        raise LayoutMismatchError(
            f"{where}: found {len(buf)} bytes, expected at least {_HEADER_FIXED_SIZE} "
            "(the fixed header)"
        )
    fields = struct.unpack_from(_HEADER_FMT, buf, 0)
    magic, version = fields[0], fields[1]
    if magic != MAGIC:
        raise LayoutMismatchError(f"{where}: found magic {magic!r}, expected {MAGIC!r}")
    if version != LAYOUT_VERSION:
        raise LayoutMismatchError(
            f"{where}: found layout version {version}, expected {LAYOUT_VERSION}"
        )
    (
        header_size,
        segment_size,
        n_channels,
        json_size,
        ring_capacity,
        program_capacity,
        blackbox_capacity,
        payload_len,
        reason_capacity,
        pid,
        start_utc_ns,
        start_mono_ns,
        rate_hz,
    ) = fields[2:15]
    offsets = tuple(fields[15:])
    if segment_size != file_size:
        raise LayoutMismatchError(
            f"{where}: found file size {file_size} bytes, expected {segment_size} "
            "(segment size in the header)"
        )
    if json_size > _MAX_JSON_SIZE or _JSON_OFFSET + json_size > min(header_size, file_size):
        raise LayoutMismatchError(
            f"{where}: found channel description of {json_size} bytes, expected it to fit in "
            f"the {header_size}-byte header"
        )
    try:
        desc = json.loads(bytes(buf[_JSON_OFFSET : _JSON_OFFSET + json_size]).decode("utf-8"))
        names = tuple(str(c["name"]) for c in desc["channels"])
        units = tuple(str(c["unit"]) for c in desc["channels"])
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise LayoutMismatchError(
            f"{where}: found an unreadable channel description ({exc}), expected JSON "
            '{"channels": [{"name": ..., "unit": ...}, ...]}'
        ) from None
    if len(names) != n_channels:
        raise LayoutMismatchError(
            f"{where}: found {len(names)} channel names, expected {n_channels} "
            "(number of channels in the header)"
        )
    expected = _Layout.build(
        n_channels=n_channels,
        json_size=json_size,
        ring_capacity=ring_capacity,
        program_capacity=program_capacity,
        blackbox_capacity=blackbox_capacity,
        payload_len=payload_len,
        reason_capacity=reason_capacity,
    )
    found = {"header size": header_size, "segment size": segment_size}
    want = {"header size": expected.header_size, "segment size": expected.segment_size}
    for name, value, exp in zip(_OFFSET_NAMES, offsets, expected.offsets, strict=True):
        found[f"{name} offset"] = value
        want[f"{name} offset"] = exp
    for key, value in found.items():
        if value != want[key]:
            raise LayoutMismatchError(f"{where}: found {key} {value}, expected {want[key]}")
    info = {
        "pid": pid,
        "start_utc_ns": start_utc_ns,
        "start_monotonic_ns": start_mono_ns,
        "rate_hz": rate_hz,
        "channel_names": names,
        "channel_units": units,
        "station": desc.get("station", ""),
    }
    return expected, info


def _flock_holder_pid(fd: int) -> int | None:
    """The pid that holds a flock on the file behind ``fd``, from /proc/locks (Linux)."""
    st = os.fstat(fd)
    dev_ino = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    try:
        with open("/proc/locks", encoding="ascii") as f:
            for line in f:
                parts = line.split()
                if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == dev_ino:
                    return int(parts[4])
    except (OSError, ValueError):
        pass
    return _header_pid(fd)


def station_holder_pid(station: str) -> int | None:
    """The pid of the live controller that holds ``station``'s segment, or None.

    A server that starts after its predecessor was killed finds the controller that outlived
    it this way (the controller runs in a session of its own), and adopts it instead of
    starting a second one that could not take the station anyway.
    """
    try:
        fd = os.open(segment_path(station), os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _flock_holder_pid(fd)
            return pid if pid is not None and _pid_alive(pid) else None
        fcntl.flock(fd, fcntl.LOCK_UN)  # nobody holds it: a stale segment
        return None
    finally:
        os.close(fd)


def _header_pid(fd: int) -> int | None:
    """The controller pid written in the segment header, if the header is ours."""
    try:
        head = os.pread(fd, _HEADER_FIXED_SIZE, 0)
        fields = struct.unpack_from(_HEADER_FMT, head, 0)
    except (OSError, struct.error):
        return None
    return int(fields[11]) if fields[0] == MAGIC else None


def pid_alive(pid: int) -> bool:
    """True if process ``pid`` exists and is not a zombie."""
    return _pid_alive(pid)


def _pid_alive(pid: int) -> bool:
    """True if process ``pid`` exists and is not a zombie."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            stat = f.read()
    except OSError:
        return True  # no procfs: trust kill(0)
    # The state is the first field after the parenthesised command name.
    state = stat[stat.rfind(")") + 2 : stat.rfind(")") + 3]
    return state not in ("Z", "X", "x")


def _check_channels(
    channel_names: Sequence[str], channel_units: Sequence[str] | None
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    if isinstance(channel_names, str) or not isinstance(channel_names, Sequence):
        raise ValueError(
            f"channel_names {channel_names!r} is not a sequence of names; allowed: a list of "
            f"1-{MAX_CHANNELS} unique non-empty strings"
        )
    names = tuple(channel_names)
    if not 1 <= len(names) <= MAX_CHANNELS:
        raise ValueError(
            f"channel_names has {len(names)} names; allowed 1 <= len(channel_names) <= "
            f"{MAX_CHANNELS}"
        )
    for name in names:
        if not isinstance(name, str) or not name:
            raise ValueError(f"channel name {name!r} is not allowed; allowed: a non-empty string")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"channel_names repeats {dup}; allowed: unique names")
    if channel_units is None:
        units = ("",) * len(names)
    else:
        if isinstance(channel_units, str):
            raise ValueError(f"channel_units {channel_units!r} is not a sequence of units")
        units = tuple(channel_units)
        if len(units) != len(names):
            raise ValueError(
                f"channel_units has {len(units)} units; allowed: one per channel ({len(names)})"
            )
        for unit in units:
            if not isinstance(unit, str):
                raise ValueError(f"channel unit {unit!r} is not a string")
    return names, units


def _close_mapping(mm: mmap.mmap | None, fd: int | None, what: str) -> None:
    if mm is not None:
        try:
            mm.close()
        except BufferError:
            # Someone still holds a numpy view of the segment; the mapping goes when it does.
            logger.warning("%s: views of the segment are still in use; left the mapping open", what)
    if fd is not None:
        with contextlib.suppress(OSError):
            os.close(fd)


class _Segment:
    """A mapped segment and its views; the common part of both sides."""

    station: str
    path: Path
    _layout: _Layout
    _mm: mmap.mmap | None
    _fd: int | None
    _v: _Views
    _ring_mask: int

    def _map(self, fd: int, layout: _Layout) -> None:
        self._fd = fd
        self._layout = layout
        self._mm = mmap.mmap(
            fd, layout.segment_size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE
        )
        self._v = _Views(self._mm, layout)
        self._ring_mask = layout.ring_capacity - 1

    def _unmap(self) -> None:
        if self._mm is None:
            return
        del self._v
        mm, fd = self._mm, self._fd
        self._mm, self._fd = None, None
        _close_mapping(mm, fd, f"station {self.station!r}")

    def __getattr__(self, name: str) -> Any:
        # Only reached for attributes that are missing: the views after close/detach.
        if name == "_v":
            raise LinkError(f"the link of station {self.__dict__.get('station')!r} is closed")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def _require_open(self) -> _Views:
        if self._mm is None:
            raise LinkError(f"the link of station {self.station!r} is closed")
        return self._v

    @property
    def n_channels(self) -> int:
        """Number of channels in each sample."""
        return self._layout.n_channels
