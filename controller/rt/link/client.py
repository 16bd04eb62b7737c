"""The server's and the tools' side of the shared-memory link: :class:`LinkClient`.

A client attaches to a station's segment, reads what the controller writes without ever making
it wait, and writes commands and programs; the layout is in :mod:`controller.rt.link.layout`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import struct
import threading
import time
from collections.abc import Sequence
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.checks import check_positive
from controller.commands import CommandKind
from controller.device import N_JOINTS
from controller.rt.link.layout import (
    _ACK_POLL_S,
    _HEADER_FIXED_SIZE,
    _INT_TYPES,
    _JSON_OFFSET,
    _LINE,
    _MAX_JSON_SIZE,
    _PAGE,
    _RING_READ_ATTEMPTS,
    _SEQLOCK_PATIENCE_S,
    LAYOUT_VERSION,
    Ack,
    AckStatus,
    LinkError,
    LinkInfo,
    ProgramState,
    TripSnapshot,
    _parse_header,
    _Patience,
    _pid_alive,
    _Segment,
    check_station,
    segment_path,
)

__all__ = ["LinkClient"]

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

    def read_blackbox(self) -> TripSnapshot | None:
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
                    return TripSnapshot(trip_tick=trip_tick, ticks=ticks, samples=samples)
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
