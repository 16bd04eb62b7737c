"""The controller's side of the shared-memory link: :class:`ControllerLink`.

The controller process creates the station's segment, holds it under ``flock`` and writes
into it on its 1 kHz path; the layout is in :mod:`controller.rt.link.layout`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import math
import mmap
import os
import time
from collections.abc import Sequence
from types import TracebackType

import numpy as np
import numpy.typing as npt

from controller.checks import check_int_range, check_positive
from controller.commands import CommandKind
from controller.device import RATE_HZ
from controller.rt.link.layout import (
    _INT_TYPES,
    _MAX_JSON_SIZE,
    _SEQLOCK_SPINS,
    BLACKBOX_CAPACITY,
    RING_CAPACITY,
    AckStatus,
    Command,
    Program,
    ProgramState,
    ProgramUnavailableError,
    StationBusyError,
    _check_channels,
    _check_platform,
    _flock_holder_pid,
    _header_pid,
    _Layout,
    _pack_header,
    _Segment,
    check_station,
    segment_path,
)

__all__ = ["ControllerLink"]

logger = logging.getLogger(__name__)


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
