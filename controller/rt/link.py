"""The shared-memory link between the 1 kHz controller process and the server (and tools).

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

Why not :mod:`multiprocessing.shared_memory`: on Python 3.11 its resource tracker unlinks a
segment when any process that attached to it exits. Why a plain file: ``flock`` on it makes one
controller per station, and a segment left by a killed controller is detected and taken over.

Concurrency rules. The controller never waits on a reader: every structure the controller writes
is read with a seqlock or a counter that is checked before and after the copy, so a reader
retries or drops data, never the writer. The correctness of these seqlocks relies on x86-64
(TSO) ordering: stores become visible in program order and loads are not reordered with other
loads. Python offers no memory barriers; on ARM (weakly ordered) the seqlocks would need real
barriers (store-release / load-acquire, ``dmb ish``), e.g. through a small C extension, or the
link would have to use a lock. :func:`_check_platform` warns when the machine is not x86-64.

Only the standard library and numpy are imported (the controller process stays light).
"""

from __future__ import annotations

import contextlib
import enum
import errno
import fcntl
import json
import logging
import math
import mmap
import os
import platform
import re
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.checks import check_int_range, check_positive
from controller.commands import CommandKind
from controller.device import N_JOINTS, RATE_HZ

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
    "BlackBox",
    "Command",
    "ControllerLink",
    "LayoutMismatchError",
    "LinkClient",
    "LinkError",
    "LinkInfo",
    "Program",
    "ProgramState",
    "ProgramUnavailableError",
    "StationBusyError",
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
class BlackBox:
    """The samples frozen when a fault tripped (oldest first)."""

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


class ControllerLink(_Segment):
    """The controller's side of the link: creates and owns the station's segment.

    Create with :meth:`create`. One controller per station: the segment is held under an
    exclusive ``flock`` for the controller's lifetime. Methods called on the 1 kHz path
    (:meth:`publish`, :meth:`poll_command`, :meth:`beat`, :meth:`server_heartbeat_age_s`) never
    wait and allocate nothing in the common case.
    """

    channel_names: tuple[str, ...]
    channel_units: tuple[str, ...]
    _sample_shape: tuple[int]
    _seq: int
    _written: int
    _last_tick: int
    _last_cmd_seq: int
    _ack_version: int
    _bb_version: int

    def __init__(self) -> None:
        raise TypeError("use ControllerLink.create(station, channel_names)")

    @classmethod
    def create(
        cls,
        station: str,
        channel_names: Sequence[str],
        *,
        channel_units: Sequence[str] | None = None,
        ring_capacity: int = RING_CAPACITY,
        program_capacity_s: float = 300.0,
        blackbox_capacity: int = BLACKBOX_CAPACITY,
        rate_hz: float = RATE_HZ,
    ) -> ControllerLink:
        """Create the segment of ``station`` and hold it for this controller.

        Parameters
        ----------
        station
            Station name, ``[a-z0-9][a-z0-9_-]{0,31}``.
        channel_names, channel_units
            The name (and unit, e.g. ``"rad"``) of each channel of a sample.
        ring_capacity
            Slots of the telemetry ring: a power of two holding at least 10 s at ``rate_hz``.
            The ring keeps the newest ``ring_capacity - 1`` samples.
        program_capacity_s
            Longest program the buffer holds, s (0 < x <= 3600).
        blackbox_capacity
            Samples frozen by :meth:`freeze_blackbox` (2000 = 2 s at 1 kHz).
        rate_hz
            Sample rate of the controller, Hz (recorded in the header).

        Raises
        ------
        StationBusyError
            Another live controller holds the station (the message names its pid).
        ValueError
            An argument is out of range.
        """
        check_station(station)
        names, units = _check_channels(channel_names, channel_units)
        rate_hz = check_positive("rate_hz", rate_hz, "Hz", hi=100_000.0)
        min_ring = math.ceil(10.0 * rate_hz) + 1
        ring_capacity = check_int_range("ring_capacity", ring_capacity, min_ring, 1 << 24)
        if ring_capacity & (ring_capacity - 1):
            raise ValueError(
                f"ring_capacity {ring_capacity} is not a power of two; allowed: a power of two "
                f">= {min_ring} (10 s at {rate_hz:g} Hz)"
            )
        program_capacity_s = check_positive("program_capacity_s", program_capacity_s, "s", hi=3600)
        program_capacity = max(1, round(program_capacity_s * rate_hz))
        blackbox_capacity = check_int_range(
            "blackbox_capacity", blackbox_capacity, 1, ring_capacity - 1
        )
        _check_platform()
        desc = {
            "station": station,
            "rate_hz": rate_hz,
            "channels": [{"name": n, "unit": u} for n, u in zip(names, units, strict=True)],
        }
        blob = json.dumps(desc, ensure_ascii=False, separators=(",", ":")).encode("utf-8")
        if len(blob) > _MAX_JSON_SIZE:
            raise ValueError(
                f"channel description is {len(blob)} bytes; allowed <= {_MAX_JSON_SIZE} bytes"
            )
        layout = _Layout.build(
            n_channels=len(names),
            json_size=len(blob),
            ring_capacity=ring_capacity,
            program_capacity=program_capacity,
            blackbox_capacity=blackbox_capacity,
        )
        self = cls.__new__(cls)
        self.station = station
        self.path = segment_path(station)
        self._mm = None
        self._fd = None
        fd = self._install(layout, blob, rate_hz)
        self._map(fd, layout)
        self.channel_names = names
        self.channel_units = units
        self._sample_shape = (len(names),)
        self._seq = 0
        self._written = 0
        self._last_tick = -1
        self._last_cmd_seq = 0
        self._ack_version = 0
        self._bb_version = 0
        return self

    def _install(self, layout: _Layout, blob: bytes, rate_hz: float) -> int:
        """Make a new segment at ``self.path`` holding its flock; return its descriptor."""
        path = self.path
        for _ in range(5):
            stale_fd = self._lock_existing()
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o660)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.ftruncate(fd, layout.segment_size)
                with mmap.mmap(fd, layout.header_size, mmap.MAP_SHARED) as mm:
                    _pack_header(mm, layout, blob, pid=os.getpid(), rate_hz=rate_hz)
                if stale_fd is None:
                    try:
                        os.link(tmp, path)  # atomic: fails if another controller got there
                    except FileExistsError:
                        os.close(fd)
                        continue
                    finally:
                        os.unlink(tmp)
                else:
                    os.rename(tmp, path)  # replaces the stale segment atomically
                    os.close(stale_fd)
                return fd
            except BaseException:
                with contextlib.suppress(OSError):
                    os.close(fd)
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                if stale_fd is not None:
                    os.close(stale_fd)
                raise
        raise StationBusyError(
            f"station {self.station!r}: {path} kept changing while a controller tried to create "
            "it; is another controller starting?"
        )

    def _lock_existing(self) -> int | None:
        """Lock the segment already at the path (a stale one) or return None if there is none."""
        path = self.path
        for _ in range(5):
            try:
                fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
            except FileNotFoundError:
                return None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                    os.close(fd)
                    raise
                pid = _flock_holder_pid(fd)
                os.close(fd)
                who = f"pid {pid}" if pid is not None else "an unknown pid"
                raise StationBusyError(
                    f"station {self.station!r} already has a controller ({who}) holding "
                    f"{path}; stop that controller first"
                ) from None
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                logger.warning(
                    "station %r: taking over the stale segment %s (its controller, pid %s, "
                    "is gone)",
                    self.station,
                    path,
                    _header_pid(fd),
                )
                return fd
            os.close(fd)  # replaced or removed while we locked it: look again
        raise StationBusyError(
            f"station {self.station!r}: {path} kept changing while a controller tried to lock it"
        )

    # ---- the 1 kHz path -------------------------------------------------------------------

    def publish(self, tick: int, sample: npt.NDArray[np.float64]) -> None:
        """Publish one sample: the state block (seqlock) and the next ring slot.

        Parameters
        ----------
        tick
            The controller's tick index, an integer >= 0 larger than the previous one.
        sample
            ``np.ndarray`` of shape ``(n_channels,)`` (float64 preferred; others are converted).

        Never waits and allocates no Python objects that the garbage collector tracks.
        """
        if not isinstance(tick, _INT_TYPES) or tick <= self._last_tick:
            raise ValueError(
                f"tick {tick!r} is not allowed; allowed: an integer > {self._last_tick} "
                "(ticks increase)"
            )
        if type(sample) is not np.ndarray or sample.shape != self._sample_shape:
            raise ValueError(
                f"sample of shape {getattr(sample, 'shape', type(sample).__name__)} is not "
                f"allowed; allowed: np.ndarray of shape {self._sample_shape}"
            )
        v = self._v
        seq = self._seq
        # Seqlock: odd while writing. x86-64 keeps these stores in program order.
        v.state_seq[0] = seq + 1
        v.state_vals[:] = sample
        v.state_tick[0] = tick
        v.state_seq[0] = seq + 2
        self._seq = seq + 2
        w = self._written
        slot = w & self._ring_mask
        v.ring_ticks[slot] = tick
        v.ring_vals[slot] = sample
        if w == 0:
            v.ring_first_tick[0] = tick
        # The counter is stored last: a reader never trusts a slot beyond it.
        v.ring_counter[0] = w + 1
        self._written = w + 1
        self._last_tick = int(tick)

    def beat(self, tick: int) -> None:
        """Beat the controller heartbeat: record ``tick`` and the monotonic time (ns)."""
        v = self._v
        v.ctrl_beat[0] = tick
        v.ctrl_beat[1] = time.monotonic_ns()

    def server_heartbeat_age_s(self, now_ns: int) -> float:
        """Seconds since the server's last beat at monotonic time ``now_ns``; inf if never."""
        v = self._v
        if v.server_beat[0] == 0:
            return math.inf
        return (now_ns - int(v.server_beat[1])) * 1e-9

    @property
    def server_beats(self) -> int:
        """Number of beats the server has made (0 before the first)."""
        return int(self._v.server_beat[0])

    def poll_command(self) -> Command | None:
        """Return the new command in the mailbox, or None; never waits.

        A command being written at this moment is picked up at a later poll. A command of a
        kind this module does not know is refused right here (acknowledged with a reason).
        """
        v = self._v
        version = int(v.mbox_u64[0])
        if version & 1:
            return None
        seq = int(v.mbox_u64[1])
        if seq == self._last_cmd_seq:
            return None
        kind = int(v.mbox_u32[0])
        n = min(int(v.mbox_u32[1]), self._layout.payload_len)
        payload = v.mbox_payload[:n].copy()
        if int(v.mbox_u64[0]) != version:
            return None  # overwritten while copied: read it again next time
        self._last_cmd_seq = seq
        try:
            command_kind = CommandKind(kind)
        except ValueError:
            self.ack(seq, False, f"unknown command kind {kind}")
            return None
        payload.flags.writeable = False
        return Command(seq=seq, kind=command_kind, payload=payload)

    def ack(self, seq: int, accepted: bool, reason: str = "") -> None:
        """Acknowledge command ``seq`` as accepted or refused, with a reason (<= 200 bytes UTF-8;
        a longer reason is cut at a character boundary)."""
        if isinstance(seq, bool) or not isinstance(seq, _INT_TYPES) or seq < 1:
            raise ValueError(f"seq {seq!r} is not allowed; allowed: the seq of a command (>= 1)")
        if not isinstance(reason, str):
            raise ValueError(f"reason {reason!r} is not a string")
        data = reason.encode("utf-8")
        cap = self._layout.reason_capacity
        if len(data) > cap:
            data = data[:cap].decode("utf-8", errors="ignore").encode("utf-8")
        v = self._v
        version = self._ack_version
        v.ack_u64[0] = version + 1
        v.ack_u32[0] = AckStatus.ACCEPTED if accepted else AckStatus.REFUSED
        v.ack_u32[1] = len(data)
        v.ack_reason[: len(data)] = np.frombuffer(data, dtype=np.uint8)
        v.ack_u64[1] = seq
        v.ack_u64[0] = version + 2
        self._ack_version = version + 2

    # ---- program buffer -------------------------------------------------------------------

    def program(self, program_id: int) -> Program:
        """Read-only views of the ready program ``program_id``.

        Marks the program as being played (a client then refuses to overwrite it) until
        :meth:`release_program`. Check :meth:`Program.intact` after reading each row.

        Raises
        ------
        ProgramUnavailableError
            The buffer holds another program, or is being written, or is empty.
        """
        if isinstance(program_id, bool) or not isinstance(program_id, _INT_TYPES):
            raise ValueError(f"program_id {program_id!r} is not an integer")
        if program_id < 1:
            raise ValueError(f"program_id {program_id} is out of range; allowed >= 1")
        v = self._require_open()
        for _ in range(_SEQLOCK_SPINS):
            version = int(v.prog_version[0])
            if version & 1:
                raise ProgramUnavailableError(
                    f"station {self.station!r}: program buffer is being written; program "
                    f"{program_id} is not ready"
                )
            state = int(v.prog_state[0])
            held_id, n = (int(x) for x in v.prog_id_n)
            if int(v.prog_version[0]) != version:
                continue
            if state != ProgramState.READY or held_id != program_id:
                state_name = ProgramState(state).name if state in (0, 1, 2) else str(state)
                raise ProgramUnavailableError(
                    f"station {self.station!r}: program {program_id} is not ready; the buffer "
                    f"holds program {held_id} in state {state_name}"
                )
            views = []
            for i in range(3):
                arr = v.prog_data[i, :n]
                arr.flags.writeable = False
                views.append(arr)
            v.prog_playing[0] = program_id
            if int(v.prog_version[0]) != version:
                v.prog_playing[0] = 0
                continue
            return Program(
                program_id=program_id,
                n_samples=n,
                ref_angle_rad=views[0],
                ref_velocity_rad_s=views[1],
                ref_torque_nm=views[2],
                _version=version,
                _version_view=v.prog_version,
            )
        raise ProgramUnavailableError(
            f"station {self.station!r}: program buffer kept changing; program {program_id} "
            "could not be read"
        )

    def release_program(self) -> None:
        """Say that no program is being played (clients may overwrite the buffer again)."""
        self._require_open().prog_playing[0] = 0

    # ---- black box ------------------------------------------------------------------------

    def freeze_blackbox(self, trip_tick: int) -> int:
        """Freeze the newest ``blackbox_capacity`` ring samples with ``trip_tick``.

        Copies between preallocated regions of the segment (no new arrays). A second call
        replaces the first freeze. Returns the number of samples frozen.
        """
        if isinstance(trip_tick, bool) or not isinstance(trip_tick, _INT_TYPES):
            raise ValueError(f"trip_tick {trip_tick!r} is not an integer")
        v = self._require_open()
        cap = self._layout.ring_capacity
        w = self._written
        n = min(w, self._layout.blackbox_capacity)
        start = (w - n) & self._ring_mask
        first = min(n, cap - start)
        version = self._bb_version
        v.bb_version[0] = version + 1
        v.bb_rows_i64[:first] = v.ring_rows_i64[start : start + first]
        if n > first:
            v.bb_rows_i64[first:n] = v.ring_rows_i64[: n - first]
        v.bb_trip_tick[0] = trip_tick
        v.bb_count[0] = n
        v.bb_valid[0] = 1
        v.bb_version[0] = version + 2
        self._bb_version = version + 2
        return n

    # ---- lifetime -------------------------------------------------------------------------

    @property
    def samples_published(self) -> int:
        """Number of samples published so far."""
        return self._written

    def close(self) -> None:
        """Mark the controller as gone, remove the segment and release the lock.

        Attached clients keep their mapping (and see :meth:`LinkClient.controller_alive` go
        False); a new controller creates a new segment.
        """
        if self._mm is None:
            return
        self._v.ctrl_beat[2] = 1
        fd = self._fd
        assert fd is not None
        try:
            if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        self._unmap()  # closing the descriptor releases the flock

    def __enter__(self) -> ControllerLink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# Threads of one process share POSIX record locks, so the in-process part of the mutual
# exclusion is a threading lock per station and region, shared by every client of the process.
_PROCESS_LOCKS: dict[tuple[str, str], threading.Lock] = {}
_PROCESS_LOCKS_GUARD = threading.Lock()


def _process_lock(station: str, region: str) -> threading.Lock:
    with _PROCESS_LOCKS_GUARD:
        return _PROCESS_LOCKS.setdefault((station, region), threading.Lock())


class LinkClient(_Segment):
    """The server's (or a tool's) side of the link: attaches to a station's segment.

    Attach with :meth:`attach`. A client only reads what the controller writes and never
    makes it wait; it may detach or die at any time. :meth:`send_command` and
    :meth:`write_program` are safe across threads and across client processes (a thread lock
    plus a POSIX record lock on the region).
    """

    info: LinkInfo
    _cursor: tuple[int, int] | None
    _thread_lock: threading.Lock

    def __init__(self) -> None:
        raise TypeError("use LinkClient.attach(station)")

    @classmethod
    def attach(cls, station: str, *, timeout_s: float = 0.0) -> LinkClient:
        """Attach to the segment of ``station``, waiting up to ``timeout_s`` for it to appear.

        Raises
        ------
        FileNotFoundError
            No segment appeared in time.
        LayoutMismatchError
            The file is not a link of this layout (wrong magic, version or sizes); the message
            says what was found and what was expected.
        """
        check_station(station)
        timeout_s = float(timeout_s)
        if not (math.isfinite(timeout_s) and 0.0 <= timeout_s <= 3600.0):
            raise ValueError(
                f"timeout_s {timeout_s:g} s is out of range; allowed 0 <= timeout_s <= 3600 s"
            )
        path = segment_path(station)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
                break
            except FileNotFoundError:
                if time.monotonic() >= deadline:
                    raise FileNotFoundError(
                        f"station {station!r} has no link segment at {path}; is its controller "
                        "running?"
                    ) from None
                time.sleep(0.005)
        try:
            size = os.fstat(fd).st_size
            head = os.pread(fd, min(size, _PAGE), 0)
            if len(head) >= _HEADER_FIXED_SIZE:
                header_size = struct.unpack_from("<I", head, 12)[0]
                if _PAGE < header_size <= min(size, _JSON_OFFSET + _MAX_JSON_SIZE + _PAGE):
                    head = os.pread(fd, header_size, 0)
            layout, info = _parse_header(head, size, path)
            self = cls.__new__(cls)
            self.station = station
            self.path = path
            self._mm = None
            self._fd = None
            self._map(fd, layout)
        except BaseException:
            os.close(fd)
            raise
        self.info = LinkInfo(
            station=station,
            path=path,
            layout_version=LAYOUT_VERSION,
            controller_pid=int(info["pid"]),
            start_utc_ns=int(info["start_utc_ns"]),
            start_monotonic_ns=int(info["start_monotonic_ns"]),
            rate_hz=float(info["rate_hz"]),
            ring_capacity=layout.ring_capacity,
            program_capacity=layout.program_capacity,
            blackbox_capacity=layout.blackbox_capacity,
            command_payload_len=layout.payload_len,
            channel_names=info["channel_names"],
            channel_units=info["channel_units"],
            segment_size=layout.segment_size,
        )
        self._cursor = None
        self._thread_lock = threading.Lock()
        return self

    @property
    def channel_names(self) -> tuple[str, ...]:
        """Names of the channels of a sample, in order."""
        return self.info.channel_names

    @property
    def channel_units(self) -> tuple[str, ...]:
        """Units of the channels of a sample, in order."""
        return self.info.channel_units

    # ---- telemetry ------------------------------------------------------------------------

    def newest(
        self, out: npt.NDArray[np.float64] | None = None
    ) -> tuple[int, npt.NDArray[np.float64]] | None:
        """The newest sample as ``(tick, values)``, or None before the first publish.

        ``out`` (shape ``(n_channels,)``, float64) receives the values if given (no allocation).
        Retries while the controller is writing; raises :class:`LinkError` only if the state
        block stays mid-write for all retries (a controller that died while writing).
        """
        v = self._require_open()
        if out is None:
            out = np.empty(self._layout.n_channels)
        elif out.shape != (self._layout.n_channels,) or out.dtype != np.float64:
            raise ValueError(
                f"out of shape {out.shape} and dtype {out.dtype} is not allowed; allowed: "
                f"float64 of shape ({self._layout.n_channels},)"
            )
        patience = _Patience()
        while True:
            seq = int(v.state_seq[0])
            if seq == 0:
                return None
            if not seq & 1:
                tick = int(v.state_tick[0])
                np.copyto(out, v.state_vals)
                if int(v.state_seq[0]) == seq:
                    return tick, out
            if not patience.again():
                raise LinkError(
                    f"station {self.station!r}: the state block stayed mid-write for "
                    f"{_SEQLOCK_PATIENCE_S:g} s; did the controller die while publishing?"
                )

    @property
    def samples_published(self) -> int:
        """The ring's write counter: number of samples the controller has published."""
        return int(self._require_open().ring_counter[0])

    def _copy_ring(self, c0: int, c1: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        v = self._v
        cap = self._layout.ring_capacity
        n = c1 - c0
        ticks = np.empty(n, dtype=np.int64)
        vals = np.empty((n, self._layout.n_channels))
        s0 = c0 & self._ring_mask
        first = min(n, cap - s0)
        ticks[:first] = v.ring_ticks[s0 : s0 + first]
        vals[:first] = v.ring_vals[s0 : s0 + first]
        if n > first:
            ticks[first:] = v.ring_ticks[: n - first]
            vals[first:] = v.ring_vals[: n - first]
        return ticks, vals

    def read_since(self, tick: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], int]:
        """Every sample newer than ``tick`` still in the ring, and how many were lost.

        Parameters
        ----------
        tick
            The last tick the caller has (-1 for everything).

        Returns
        -------
        ticks : int64 array (k,)
            Ticks of the returned samples, increasing.
        samples : float64 array (k, n_channels)
        lost : int
            Samples newer than ``tick`` that the ring no longer holds (overwritten before they
            could be copied). Exact when ``tick`` is the last tick this client returned, when
            ``tick`` is still in the ring, or precedes the first sample; otherwise it assumes
            one sample per tick (how the controller publishes).

        A slot overwritten during the copy is dropped and counted as lost, never returned torn:
        the write counter read before and after the copy says which slots were stable.
        """
        if isinstance(tick, bool) or not isinstance(tick, _INT_TYPES):
            raise ValueError(f"tick {tick!r} is not an integer")
        after = int(tick)
        if not -(1 << 63) <= after < (1 << 63):
            raise ValueError(f"tick {after} is out of range; allowed: an int64")
        v = self._require_open()
        cap = self._layout.ring_capacity
        full_window = False
        for _ in range(_RING_READ_ATTEMPTS):
            w1 = int(v.ring_counter[0])
            if w1 == 0:
                return self._empty()
            # The writer may be filling the slot of counter w1 (which held w1 - cap) right now.
            lo = max(0, w1 - cap + 1)
            cursor = self._cursor
            known_next: int | None = None
            if cursor is not None and cursor[0] == after:
                known_next = cursor[1] + 1
                if known_next >= w1:
                    return self._empty()
                hint = known_next
            else:
                newest_tick = int(v.ring_ticks[(w1 - 1) & self._ring_mask])
                if newest_tick <= after:
                    return self._empty()
                hint = w1 - (newest_tick - after)  # right if ticks are consecutive
            # Start one row before the hint to see the boundary (a tick <= after) in the copy.
            start = lo if full_window or hint - 1 < lo else hint - 1
            ticks, vals = self._copy_ring(start, w1)
            w2 = int(v.ring_counter[0])
            valid_lo = max(0, w2 - cap + 1)
            skip = max(0, valid_lo - start)
            first_c = start + skip
            ticks, vals = ticks[skip:], vals[skip:]
            if ticks.size == 0:
                full_window = False
                continue  # everything copied was overwritten meanwhile: try again
            k = int(np.searchsorted(ticks, after, side="right"))
            if k > 0:
                lost = 0  # the boundary is in the stable copy: nothing newer was missed
            elif start > lo and skip == 0:
                full_window = True  # the hint was wrong (ticks not consecutive): look wider
                continue
            else:
                if known_next is not None:
                    next_c = known_next
                elif after < int(v.ring_first_tick[0]):
                    next_c = 0
                else:
                    next_c = first_c - (int(ticks[0]) - after - 1)
                lost = first_c - min(max(next_c, 0), first_c)
            self._cursor = (int(ticks[-1]), first_c + ticks.size - 1)
            return ticks[k:], vals[k:], lost
        raise LinkError(
            f"station {self.station!r}: the ring was overwritten during {_RING_READ_ATTEMPTS} "
            "copies in a row; the reader is far too slow"
        )

    def _empty(self) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], int]:
        return np.empty(0, dtype=np.int64), np.empty((0, self._layout.n_channels)), 0

    def read_blackbox(self) -> BlackBox | None:
        """The frozen black box, or None if no fault has frozen it yet."""
        v = self._require_open()
        patience = _Patience()
        while True:
            version = int(v.bb_version[0])
            if not version & 1:
                valid = int(v.bb_valid[0])
                n = min(int(v.bb_count[0]), self._layout.blackbox_capacity)
                trip_tick = int(v.bb_trip_tick[0])
                ticks = v.bb_rows_i64[:n, 0].copy()
                samples = v.bb_rows_f64[:n, 1:].copy()
                if int(v.bb_version[0]) == version:
                    if not valid:
                        return None
                    return BlackBox(trip_tick=trip_tick, ticks=ticks, samples=samples)
            if not patience.again():
                raise LinkError(f"station {self.station!r}: the black box stayed mid-write")

    # ---- heartbeats -----------------------------------------------------------------------

    def beat(self) -> None:
        """Beat the server heartbeat (counter + monotonic ns); call it at >= 10 Hz."""
        v = self._require_open()
        with self._thread_lock:
            v.server_beat[1] = time.monotonic_ns()
            v.server_beat[0] = int(v.server_beat[0]) + 1

    def server_heartbeat_age_s(self) -> float:
        """Seconds since the last server beat (by any client of this station); inf if never.

        What the controller's watchdog compares with ``heartbeat_timeout_s`` (diagnostics and
        benchmarks; the controller reads it on its own side)."""
        v = self._require_open()
        if int(v.server_beat[0]) == 0:
            return math.inf
        return (time.monotonic_ns() - int(v.server_beat[1])) * 1e-9

    @property
    def server_beats(self) -> int:
        """Number of server beats made on this segment, by any client (0 before the first)."""
        return int(self._require_open().server_beat[0])

    def controller_heartbeat_age_s(self) -> float:
        """Seconds since the controller's last beat; inf if it never beat."""
        v = self._require_open()
        beat_ns = int(v.ctrl_beat[1])
        if beat_ns == 0:
            return math.inf
        return (time.monotonic_ns() - beat_ns) * 1e-9

    @property
    def controller_tick(self) -> int:
        """The tick of the controller's last beat (0 before the first)."""
        return int(self._require_open().ctrl_beat[0])

    def controller_alive(self, timeout_s: float = 0.1) -> bool:
        """False if the controller closed the link, its beat is older than ``timeout_s`` (s),
        or its process no longer exists."""
        timeout_s = check_positive("timeout_s", timeout_s, "s", hi=3600.0)
        v = self._require_open()
        if int(v.ctrl_beat[2]):
            return False
        if self.controller_heartbeat_age_s() > timeout_s:
            return False
        return _pid_alive(self.info.controller_pid)

    def replaced(self) -> bool:
        """True if the path no longer names this segment (the controller closed or restarted);
        attach again to follow it."""
        fd = self._fd
        if fd is None:
            return True
        try:
            return os.stat(self.path).st_ino != os.fstat(fd).st_ino
        except FileNotFoundError:
            return True

    # ---- commands -------------------------------------------------------------------------

    @contextlib.contextmanager
    def _region_lock(self, region: str, deadline: float | None) -> Any:
        """Exclusive use of a client-written region across threads and processes."""
        offset = self._layout.offset(region)
        tlock = _process_lock(self.station, region)
        wait = -1.0 if deadline is None else max(0.0, deadline - time.monotonic())
        if not tlock.acquire(timeout=wait):
            raise TimeoutError(
                f"station {self.station!r}: the {region} is busy in this process (waited "
                f"{wait:g} s)"
            )
        try:
            fd = self._fd
            assert fd is not None
            while True:
                try:
                    fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB, _LINE, offset, os.SEEK_SET)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EACCES, errno.EAGAIN):
                        raise
                    if deadline is not None and time.monotonic() >= deadline:
                        raise TimeoutError(
                            f"station {self.station!r}: the {region} is busy in another client "
                            "process"
                        ) from None
                    time.sleep(0.0005)
            try:
                yield
            finally:
                fcntl.lockf(fd, fcntl.LOCK_UN, _LINE, offset, os.SEEK_SET)
        finally:
            tlock.release()

    def send_command(
        self,
        kind: CommandKind | int,
        payload: Sequence[float] | npt.NDArray[np.float64] = (),
        timeout_s: float = 1.0,
    ) -> Ack:
        """Send a command and wait for its acknowledgement.

        Parameters
        ----------
        kind
            A :class:`CommandKind`.
        payload
            Up to ``COMMAND_PAYLOAD_LEN`` (32) finite numbers; their meaning depends on the kind.
        timeout_s
            How long to wait for the acknowledgement, s (0 < x <= 60).

        Returns
        -------
        Ack
            Whether the controller accepted the command, and why not.

        Raises
        ------
        TimeoutError
            No acknowledgement in time (the message names the station and the command).

        The mailbox stays locked until the answer (or the time-out), so that no other client
        overwrites the command before the controller has read it. :meth:`post_command` and
        :meth:`ack_of` do the two halves apart.
        """
        kind, values, timeout_s = self._check_command(kind, payload, timeout_s)
        deadline = time.monotonic() + timeout_s
        with self._region_lock("mailbox", deadline):
            seq = self._write_mailbox(kind, values)
            return self._wait_ack(seq, kind, deadline, timeout_s)

    def post_command(
        self,
        kind: CommandKind | int,
        payload: Sequence[float] | npt.NDArray[np.float64] = (),
        timeout_s: float = 1.0,
    ) -> int:
        """Write a command into the mailbox and return its seq at once, without waiting for
        the acknowledgement (:meth:`ack_of` reads it).

        The mailbox is locked only for the write, waiting at most ``timeout_s`` for a client
        that holds it (:class:`TimeoutError`). A later command may overwrite this one before
        the controller has read it (:attr:`mailbox_seq` then differs): the caller decides
        whether to write it again. The server posts the e-stop this way, so that it is in the
        mailbox when a stalled controller runs again, whatever it answers.
        """
        kind, values, timeout_s = self._check_command(kind, payload, timeout_s)
        with self._region_lock("mailbox", time.monotonic() + timeout_s):
            return self._write_mailbox(kind, values)

    def ack_of(self, seq: int) -> Ack | None:
        """The acknowledgement of the command ``seq`` if it is the newest one; never waits."""
        self._require_open()
        return self._read_ack(seq)

    @property
    def mailbox_seq(self) -> int:
        """The seq of the newest command written into the mailbox (0 before the first)."""
        return int(self._require_open().mbox_u64[1])

    def _check_command(
        self,
        kind: CommandKind | int,
        payload: Sequence[float] | npt.NDArray[np.float64],
        timeout_s: float,
    ) -> tuple[CommandKind, npt.NDArray[np.float64], float]:
        try:
            kind = CommandKind(kind)
        except ValueError:
            allowed = ", ".join(k.name for k in CommandKind)
            raise ValueError(f"kind {kind!r} is not a command kind; allowed: {allowed}") from None
        timeout_s = check_positive("timeout_s", timeout_s, "s", hi=60.0)
        try:
            values = np.asarray(payload, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"payload {payload!r} is not a sequence of numbers") from None
        if values.ndim > 1:
            raise ValueError(
                f"payload of shape {values.shape} is not allowed; allowed: a flat sequence"
            )
        values = values.reshape(-1)
        k_max = self._layout.payload_len
        if values.size > k_max:
            raise ValueError(f"payload has {values.size} values; allowed <= {k_max} values")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"payload {values.tolist()} has non-finite values; allowed: finite")
        return kind, values, timeout_s

    def _write_mailbox(self, kind: CommandKind, values: npt.NDArray[np.float64]) -> int:
        """Write a command (the caller holds the mailbox's region lock); return its seq."""
        v = self._require_open()
        version = int(v.mbox_u64[0])
        seq = int(v.mbox_u64[1]) + 1
        v.mbox_u64[0] = version + 1  # odd: the controller leaves it alone
        v.mbox_u32[0] = int(kind)
        v.mbox_u32[1] = values.size
        v.mbox_payload[: values.size] = values
        v.mbox_payload[values.size :] = 0.0
        v.mbox_u64[1] = seq
        v.mbox_u64[0] = version + 2  # published
        return seq

    def _wait_ack(self, seq: int, kind: CommandKind, deadline: float, timeout_s: float) -> Ack:
        while True:
            ack = self._read_ack(seq)
            if ack is not None:
                return ack
            if time.monotonic() >= deadline:
                raise TimeoutError(
                    f"station {self.station!r}: no acknowledgement of command {kind.name} "
                    f"(seq {seq}) within {timeout_s:g} s; is the controller (pid "
                    f"{self.info.controller_pid}) running?"
                )
            time.sleep(_ACK_POLL_S)

    def _read_ack(self, seq: int) -> Ack | None:
        v = self._v
        for _ in range(100):
            version = int(v.ack_u64[0])
            if version & 1:
                continue
            if int(v.ack_u64[1]) != seq:
                return None
            status = int(v.ack_u32[0])
            n = min(int(v.ack_u32[1]), self._layout.reason_capacity)
            reason = v.ack_reason[:n].tobytes()
            if int(v.ack_u64[0]) == version:
                return Ack(
                    seq=seq,
                    status=AckStatus(status),
                    reason=reason.decode("utf-8", errors="replace"),
                )
        return None

    # ---- program buffer -------------------------------------------------------------------

    def write_program(
        self,
        ref_q: npt.ArrayLike,
        ref_qd: npt.ArrayLike,
        ref_tau: npt.ArrayLike,
    ) -> int:
        """Write a trial into the program buffer and return its new program id.

        Parameters
        ----------
        ref_q, ref_qd, ref_tau
            Reference joint angle (rad), velocity (rad/s) and torque (N m) per sample, each of
            shape ``(n_samples, 4)``, finite, ``1 <= n_samples <= program capacity``.

        Raises
        ------
        ValueError
            A shape, a non-finite value or the capacity.
        LinkError
            The controller is playing the program now in the buffer.
        """
        arrays = []
        for name, a in (("ref_q", ref_q), ("ref_qd", ref_qd), ("ref_tau", ref_tau)):
            try:
                arr = np.asarray(a, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError(f"{name} is not an array of numbers") from None
            if arr.ndim != 2 or arr.shape[1] != N_JOINTS:
                raise ValueError(
                    f"{name} of shape {arr.shape} is not allowed; allowed: (n_samples, {N_JOINTS})"
                )
            arrays.append(arr)
        n = arrays[0].shape[0]
        for name, arr in zip(("ref_qd", "ref_tau"), arrays[1:], strict=True):
            if arr.shape[0] != n:
                raise ValueError(
                    f"{name} has {arr.shape[0]} samples; allowed: as many as ref_q ({n})"
                )
        cap = self._layout.program_capacity
        if not 1 <= n <= cap:
            raise ValueError(
                f"program of {n} samples is out of range; allowed 1 <= n_samples <= {cap} "
                f"({cap / self.info.rate_hz:g} s at {self.info.rate_hz:g} Hz)"
            )
        for name, arr in zip(("ref_q", "ref_qd", "ref_tau"), arrays, strict=True):
            bad = ~np.isfinite(arr)
            if bad.any():
                i, j = (int(x) for x in np.argwhere(bad)[0])
                raise ValueError(
                    f"{name}[{i}, {j}] = {arr[i, j]} is not finite; allowed: finite values"
                )
        v = self._require_open()
        with self._region_lock("program", None):
            current = int(v.prog_id_n[0])
            playing = int(v.prog_playing[0])
            if (
                playing != 0
                and playing == current
                and int(v.prog_state[0]) == ProgramState.READY
                and not int(v.ctrl_beat[2])
                and _pid_alive(self.info.controller_pid)
            ):
                raise LinkError(
                    f"station {self.station!r}: the controller is playing program {current}; "
                    "stop it before writing a new program"
                )
            version = int(v.prog_version[0])
            new_id = current + 1
            v.prog_version[0] = version + 1  # odd: a playing controller sees it at once
            v.prog_state[0] = ProgramState.WRITING
            for i, arr in enumerate(arrays):
                v.prog_data[i, :n] = arr
            v.prog_id_n[1] = n
            v.prog_id_n[0] = new_id
            v.prog_state[0] = ProgramState.READY
            v.prog_version[0] = version + 2
        return new_id

    # ---- lifetime -------------------------------------------------------------------------

    def detach(self) -> None:
        """Unmap the segment. The controller is not affected."""
        self._unmap()

    def __enter__(self) -> LinkClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.detach()
