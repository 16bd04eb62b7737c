"""The telemetry stream hub: one reader of the station's ring for every WebSocket client.

The wire format is version 1 of ``docs/stream.md``. :class:`StreamHub` runs one thread that

* attaches a :class:`controller.rt.link.LinkClient` of its own to the station's segment (it only
  reads: no heartbeat, no command), and attaches again when the controller restarts;
* wakes at most :data:`MAX_FPS` (60) times a second, reads the samples published since its last
  read (``read_since``), and for each distinct subscription (channels, frame rate, row limit)
  cuts the columns and encodes the body of a sample frame once (min/max decimated with numpy
  when a subscription limits its rows);
* hands the bodies to the event loop in one call (``call_soon_threadsafe``), where each client
  gets its own 32-byte header (its frame seq, its dropped count) in front of the shared body,
  in its bounded queue of :data:`QUEUE_FRAMES` frames. A full queue drops the frame for that
  client and counts it; a ``dropped`` message follows. Nothing ever waits for a client;
* builds the ``state`` message (through the ``describe`` callable the API gives it, which adds
  what only the services know: the trial, the supervisor, the patient limits) at 10 Hz and at
  once when the safety state, mode, faults or e-stop of the newest sample change. Each client
  keeps only the newest state (coalesced), sent before any queued frame.

The thread runs only while clients are connected. Each wake holds the interpreter lock for a
few short numpy calls (tens of microseconds at 1 kHz), so the station monitor's heartbeat
thread keeps its 20 ms beat. A client that stalls only loses its own frames.

A subscription that changes takes effect with the next frame; the rows read in between go to
the old subscription's frame, so a client that re-subscribes may see a gap of one frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.control.safety import Fault, SafetyLimits, SafetyState
from controller.device import JOINT_LABELS, N_JOINTS
from controller.rt.link import LinkClient, LinkError, TripSnapshot

__all__ = [
    "FRAME_MAGIC",
    "HEADER",
    "MAX_FPS",
    "QUEUE_FRAMES",
    "STATE_PERIOD_S",
    "STREAM_VERSION",
    "StationView",
    "StreamClient",
    "StreamHub",
    "Subscription",
    "TrialContext",
    "decode_frame",
    "encode_body",
    "explain_faults",
    "parse_subscribe",
]

logger = logging.getLogger(__name__)

STREAM_VERSION = 1
FRAME_MAGIC = b"LMS1"
#: magic, version, flags, seq, dropped total, n rows, c channels, reserved, epoch_unix_s
HEADER = struct.Struct("<4sHHIIIHHd")
MAX_FPS = 60
QUEUE_FRAMES = 8
STATE_PERIOD_S = 0.1
FLAG_DECIMATED = 1
_ATTACH_EVERY_S = 0.25
_U32 = 0xFFFFFFFF


# ---- subscriptions and frames ------------------------------------------------------------


@dataclass(frozen=True)
class Subscription:
    """What one client asked for: channel indices (into hello's list; None = all), frames per
    second (1..60) and at most ``max_rows`` rows per frame (None: every sample)."""

    channels: tuple[int, ...] | None = None
    max_fps: int = MAX_FPS
    max_rows: int | None = None


def parse_subscribe(msg: dict[str, Any], names: Sequence[str]) -> Subscription:
    """The subscription a ``subscribe`` message asks for; ``ValueError`` naming the bad value
    and what is allowed."""
    chans = msg.get("channels")
    idx: tuple[int, ...] | None
    if chans is None:
        idx = None
    else:
        if not isinstance(chans, list) or not all(isinstance(c, str) for c in chans):
            raise ValueError(
                f"channels {chans!r} is not allowed; allowed: a list of channel names or null"
            )
        if not chans:
            raise ValueError("channels [] is not allowed; allowed: at least one name, or null")
        index = {n: i for i, n in enumerate(names)}
        unknown = [c for c in chans if c not in index]
        if unknown:
            shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
            raise ValueError(
                f"channel {unknown[0]!r} is unknown; allowed: the names of hello's channels "
                f"({shown})"
            )
        if len(set(chans)) != len(chans):
            dup = next(c for c in chans if chans.count(c) > 1)
            raise ValueError(f"channel {dup!r} is listed twice; allowed: each name once")
        idx = tuple(index[c] for c in chans)
    fps = msg.get("max_fps", MAX_FPS)
    if isinstance(fps, bool) or not isinstance(fps, int) or not 1 <= fps <= MAX_FPS:
        raise ValueError(f"max_fps {fps!r} is out of range; allowed: an integer 1..{MAX_FPS}")
    rows = msg.get("max_rows")
    if rows is not None and (
        isinstance(rows, bool) or not isinstance(rows, int) or not 2 <= rows <= 1_000_000
    ):
        raise ValueError(
            f"max_rows {rows!r} is out of range; allowed: null or an integer 2..1000000"
        )
    return Subscription(channels=idx, max_fps=fps, max_rows=rows)


def _decimate(
    t: npt.NDArray[np.float64], v: npt.NDArray[np.float64], max_rows: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Min/max per bucket: ``max_rows // 2`` buckets of consecutive rows, each two rows (the
    bucket's first time with the minima, its last time with the maxima)."""
    n = t.size
    buckets = max_rows // 2
    starts = (np.arange(buckets) * n) // buckets
    ends = np.append(starts[1:], n) - 1
    out_t = np.empty(2 * buckets)
    out_t[0::2] = t[starts]
    out_t[1::2] = t[ends]
    out_v = np.empty((2 * buckets, v.shape[1]))
    out_v[0::2] = np.minimum.reduceat(v, starts, axis=0)
    out_v[1::2] = np.maximum.reduceat(v, starts, axis=0)
    return out_t, out_v


def encode_body(
    channels: Sequence[int],
    ticks: npt.NDArray[np.int64],
    vals: npt.NDArray[np.float64],
    rate_hz: float,
    max_rows: int | None,
) -> tuple[bytes, int, int, int]:
    """The part of a sample frame after the 32-byte header (index block, times, values), and
    its row count, channel count and flags. ``vals`` holds the subscribed columns only."""
    t = ticks.astype(np.float64) / rate_hz
    flags = 0
    if max_rows is not None and t.size > max_rows:
        t, vals = _decimate(t, vals, max_rows)
        flags |= FLAG_DECIMATED
    c = len(channels)
    index = np.zeros(-(-2 * c // 8) * 4, dtype="<u2")
    index[:c] = channels
    body = b"".join(
        (
            index.tobytes(),
            t.astype("<f8").tobytes(),
            np.ascontiguousarray(vals.T, dtype="<f4").tobytes(),
        )
    )
    return body, int(t.size), c, flags


def decode_frame(buf: bytes) -> dict[str, Any]:
    """Decode a sample frame (tests and the example do the same with numpy)."""
    magic, version, flags, seq, dropped, n, c, _, epoch = HEADER.unpack_from(buf, 0)
    if magic != FRAME_MAGIC or version != STREAM_VERSION:
        raise ValueError(f"not a version {STREAM_VERSION} sample frame: {magic!r} {version}")
    off = HEADER.size
    idx = np.frombuffer(buf, dtype="<u2", count=c, offset=off)
    off += -(-2 * c // 8) * 8
    t = np.frombuffer(buf, dtype="<f8", count=n, offset=off)
    off += 8 * n
    vals = np.frombuffer(buf, dtype="<f4", count=n * c, offset=off).reshape(c, n)
    return {
        "flags": flags,
        "seq": seq,
        "dropped": dropped,
        "epoch_unix_s": epoch,
        "channels": idx,
        "t_s": t,
        "values": vals,
    }


# ---- what the state message is built from --------------------------------------------------


@dataclass(frozen=True)
class StationView:
    """What the hub knows of the station right now (for the ``state`` message)."""

    station: str
    connected: bool
    alive: bool
    rate_hz: float = 0.0
    epoch_unix_s: float | None = None
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()
    tick: int | None = None
    newest: npt.NDArray[np.float64] | None = None
    controller_heartbeat_age_s: float | None = None
    server_heartbeat_age_s: float | None = None
    controller_pid: int | None = None
    blackbox: TripSnapshot | None = None

    def value(self, name: str) -> float | None:
        """The newest value of channel ``name`` (None: no such channel, no sample, NaN)."""
        if self.newest is None or name not in self.names:
            return None
        v = float(self.newest[self.names.index(name)])
        return v if math.isfinite(v) else None


@dataclass(frozen=True)
class TrialContext:
    """The trial a trip may belong to: its limits and its blocks (the trial row's events)."""

    trial_id: str
    limits: SafetyLimits | None
    events: tuple[dict[str, Any], ...] = ()

    def block_at(self, t_s: float) -> int | None:
        """The block index (1-based) of the event that contains trial time ``t_s``."""
        for ev in self.events:
            onset, dur = float(ev.get("onset_s", 0.0)), float(ev.get("duration_s", 0.0))
            if onset <= t_s < onset + dur and ev.get("block_index") is not None:
                return int(ev["block_index"]) + 1
        return None


def _g(x: float) -> str:
    """A number as a person reads it (3 significant digits, no trailing zeros)."""
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


def explain_faults(view: StationView, trial: TrialContext | None) -> list[dict[str, Any]]:
    """One entry per latched fault of the newest sample, with a sentence that gives the
    measured value, the threshold, the joint and the time where the black box tells them.

    The black box holds the samples up to the trip tick; the values at that tick are compared
    with the limits in force (the trial's, else the controller's defaults). The time is the
    trial's (samples played) with its block when the trip came during a trial's program, else
    the controller's time since tick 0.
    """
    bits_v = view.value("faults_latched")
    bits = int(bits_v) if bits_v is not None else 0
    if not bits:
        return []
    limits = (trial.limits if trial is not None else None) or SafetyLimits()
    names = view.names
    bb = view.blackbox
    row: npt.NDArray[np.float64] | None = None
    prev: npt.NDArray[np.float64] | None = None
    trip_tick: int | None = None
    if bb is not None and bb.ticks.size:
        trip_tick = int(bb.trip_tick)
        hit = np.nonzero(bb.ticks == trip_tick)[0]
        k = int(hit[-1]) if hit.size else bb.ticks.size - 1
        row = bb.samples[k]
        prev = bb.samples[k - 1] if k > 0 else None

    def at(name: str, r: npt.NDArray[np.float64] | None = None) -> float | None:
        r = row if r is None else r
        if r is None or name not in names:
            return None
        v = float(r[names.index(name)])
        return v if math.isfinite(v) else None

    t_s: float | None = None
    when = ""
    if trip_tick is not None and view.rate_hz > 0:
        idx = at("program_index")
        state_before = at("safety_state", prev)
        if (
            trial is not None
            and idx is not None
            and idx > 0
            and state_before == float(SafetyState.RUNNING)
        ):
            t_s = idx / view.rate_hz
            block = trial.block_at(t_s)
            when = f" at {t_s:.1f} s of the trial" + (f", block {block}" if block else "")
        else:
            t_s = trip_tick / view.rate_hz
            when = f" at {t_s:.1f} s controller time"

    def joint_max(prefix: str, scale: Sequence[float]) -> tuple[int, float] | None:
        vals = [at(f"{prefix}_q{j + 1}") for j in range(N_JOINTS)]
        if any(v is None for v in vals):
            return None
        ratios = [abs(float(v)) / s for v, s in zip(vals, scale, strict=True) if v is not None]
        j = int(np.argmax(ratios))
        v = vals[j]
        assert v is not None
        return j, v

    out: list[dict[str, Any]] = []
    for f in Fault:
        if not f.value or not bits & f.value or f.name is None:
            continue
        entry: dict[str, Any] = {
            "name": f.name,
            "text": "",
            "value": None,
            "threshold": None,
            "unit": None,
            "joint": None,
            "t_s": t_s,
        }
        text = ""
        if f is Fault.TORQUE_LIMIT:
            got = joint_max("tau_meas", limits.torque_limit_nm)
            if got is not None:
                j, v = got
                thr = limits.torque_limit_nm[j]
                entry.update(value=abs(v), threshold=thr, unit="N m", joint=JOINT_LABELS[j])
                text = f"{JOINT_LABELS[j]} torque {_g(abs(v))} N m > {_g(thr)} N m limit"
            else:
                text = "torque above the limit"
        elif f is Fault.POWER_LIMIT:
            taus = [at(f"tau_meas_q{j + 1}") for j in range(N_JOINTS)]
            qds = [at(f"qd_q{j + 1}") for j in range(N_JOINTS)]
            if all(x is not None for x in taus + qds):
                p = [abs(float(a) * float(b)) for a, b in zip(taus, qds, strict=True)]  # type: ignore[arg-type]
                j = int(np.argmax(p))
                thr = limits.power_limit_w
                entry.update(value=p[j], threshold=thr, unit="W", joint=JOINT_LABELS[j])
                text = f"{JOINT_LABELS[j]} power {_g(p[j])} W > {_g(thr)} W limit"
            else:
                text = f"joint power above the {_g(limits.power_limit_w)} W limit"
        elif f is Fault.ROM_LIMIT:
            best: tuple[float, int, float, float, str] | None = None
            for j in range(N_JOINTS):
                q = at(f"q_q{j + 1}")
                if q is None:
                    continue
                lo, hi = limits.rom_min_rad[j], limits.rom_max_rad[j]
                over = max(lo - q, q - hi)
                if best is None or over > best[0]:
                    best = (over, j, q, hi if q > hi else lo, ">" if q > hi else "<")
            if best is not None:
                _, j, q, thr, op = best
                entry.update(value=q, threshold=thr, unit="rad", joint=JOINT_LABELS[j])
                text = (
                    f"{JOINT_LABELS[j]} angle {math.degrees(q):.1f} deg {op} "
                    f"{math.degrees(thr):.1f} deg limit of the patient range"
                )
            else:
                text = "a joint left the patient range of motion"
        elif f is Fault.HEARTBEAT_LOST:
            thr = limits.heartbeat_timeout_s
            entry.update(threshold=thr, unit="s")
            text = f"server heartbeat lost: no beat for more than {_g(thr)} s"
        elif f is Fault.OVERRUN_STREAK:
            thr = float(limits.overrun_streak)
            entry.update(threshold=thr, unit="ticks")
            late = at("lateness_us")
            text = f"{limits.overrun_streak} late ticks in a row" + (
                f" (the last {_g(late)} us late)" if late is not None else ""
            )
        elif f is Fault.POT_MISMATCH:
            got = None
            for j in range(N_JOINTS):
                a, b = at(f"pot_angle_q{j + 1}"), at(f"motor_angle_q{j + 1}")
                if a is not None and b is not None and (got is None or abs(a - b) > got[1]):
                    got = (j, abs(a - b))
            thr = limits.pot_window_rad
            if got is not None:
                j, d = got
                entry.update(value=d, threshold=thr, unit="rad", joint=JOINT_LABELS[j])
                text = (
                    f"{JOINT_LABELS[j]} potentiometer and motor encoder differ by "
                    f"{math.degrees(d):.1f} deg > {math.degrees(thr):.1f} deg window"
                )
            else:
                text = "potentiometer and motor encoder disagree"
        elif f is Fault.ESTOP:
            text = "e-stop pressed (the input or an e-stop request)"
        elif f is Fault.NON_FINITE_SENSOR:
            bad = [n for n in names if row is not None and not math.isfinite(row[names.index(n)])]
            text = "a sensor gave a non-finite value" + (f" ({bad[0]})" if bad else "")
        elif f is Fault.SENSOR_OUT_OF_RANGE:
            text = (
                "a sensor reading left its physical range (angles beyond the device range by "
                f"{math.degrees(limits.sensor_range_margin_rad):.0f} deg, or pressures outside "
                f"{_g(limits.pressure_min_pa / 1e6)}..{_g(limits.pressure_max_pa / 1e6)} MPa)"
            )
        elif f is Fault.STUCK_SENSOR:
            text = (
                f"a sensor value stayed unchanged for {limits.stuck_ticks} ticks while its "
                "redundant partner moved"
            )
        elif f is Fault.JAM:
            text = (
                f"joint jammed: torque >= {_g(limits.jam_torque_nm)} N m with velocity <= "
                f"{_g(limits.jam_velocity_rad_s)} rad/s for more than {_g(limits.jam_window_s)} s"
            )
        elif f is Fault.OPERATOR_ABORT:
            text = "aborted by the operator"
        elif f is Fault.INTERNAL_ERROR:
            text = "internal error in the controller's tick (see the controller log)"
        else:
            text = f.name.lower().replace("_", " ")
        entry["text"] = text + when
        out.append(entry)
    return out


# ---- clients -------------------------------------------------------------------------------


class StreamClient:
    """One WebSocket connection's queues (used on the event loop only, except ``sub``).

    Frames wait in a bounded queue (:data:`QUEUE_FRAMES`); the newest state replaces an older
    one not yet sent; replies (hello, error, pong, dropped) go first.
    """

    def __init__(self, sub: Subscription | None = None) -> None:
        self.sub = sub or Subscription()
        self.frames: deque[bytes] = deque()
        self.replies: deque[str] = deque()
        self.state: str | None = None
        self.seq = 0
        self.dropped_total = 0
        self.dropped_pending = 0
        self.sent_frames = 0
        self._wake = asyncio.Event()

    def reply(self, msg: dict[str, Any]) -> None:
        """Queue a text message ahead of the frames."""
        self.replies.append(json.dumps(msg, allow_nan=False))
        self._wake.set()

    def put_state(self, text: str) -> None:
        """Keep only the newest state."""
        self.state = text
        self._wake.set()

    def put_frame(self, n: int, c: int, flags: int, epoch: float, body: bytes) -> bool:
        """Queue a frame (its header made here: this connection's seq and dropped count), or
        drop it when the queue is full (counted). Never waits."""
        self.seq += 1
        if len(self.frames) >= QUEUE_FRAMES:
            self.dropped_total += 1
            self.dropped_pending += 1
            self._wake.set()
            return False
        head = HEADER.pack(
            FRAME_MAGIC,
            STREAM_VERSION,
            flags,
            self.seq & _U32,
            self.dropped_total & _U32,
            n,
            c,
            0,
            epoch,
        )
        self.frames.append(head + body)
        self._wake.set()
        return True

    def restart(self) -> None:
        """A new segment: frames of the old one are thrown away (not counted as dropped)."""
        self.frames.clear()

    async def next_message(self) -> str | bytes:
        """The next message to send: replies, then the dropped notice, then the state, then
        the oldest frame."""
        while True:
            if self.replies:
                return self.replies.popleft()
            if self.dropped_pending:
                n, self.dropped_pending = self.dropped_pending, 0
                return json.dumps({"type": "dropped", "frames": n, "total": self.dropped_total})
            if self.state is not None:
                text, self.state = self.state, None
                return text
            if self.frames:
                self.sent_frames += 1
                return self.frames.popleft()
            self._wake.clear()
            await self._wake.wait()


# ---- the hub -------------------------------------------------------------------------------


@dataclass
class _SubState:
    """Rows waiting for a subscription's next frame."""

    sub: Subscription
    ticks: list[npt.NDArray[np.int64]] = field(default_factory=list)
    vals: list[npt.NDArray[np.float64]] = field(default_factory=list)
    next_due: float = 0.0


Describe = Callable[[StationView], dict[str, Any]]


class StreamHub:
    """One ring reader for every stream client of a station (see the module doc).

    Parameters
    ----------
    station
        The station whose segment is read.
    describe
        Builds the ``state`` message's fields from a :class:`StationView` (called on the hub's
        thread at 10 Hz and on changes; it must not block for long).
    attach
        How to attach to the segment (tests).
    """

    def __init__(
        self,
        station: str,
        describe: Describe,
        *,
        attach: Callable[[str], LinkClient] = LinkClient.attach,
    ) -> None:
        self.station = station
        self._describe = describe
        self._attach = attach
        self._lock = threading.Lock()
        self._clients: dict[StreamClient, asyncio.AbstractEventLoop] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._link: LinkClient | None = None
        self._hello: dict[str, Any] = self._hello_of(None, None)
        self._state_seq = 0
        self._last_state: str | None = None
        self._ready = False  # the thread has tried to attach once
        self.frames_built = 0
        self.reads = 0
        self.read_seconds = 0.0

    # ---- clients (event loop) ------------------------------------------------------------

    def hello(self) -> dict[str, Any]:
        """The hello message for the current segment."""
        return dict(self._hello)

    def add(self, client: StreamClient) -> None:
        """Register a client (on its event loop) and start the thread if needed; the client
        gets the hello and the newest state at once."""
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._thread is not None and self._ready:
                client.reply(self.hello())
                if self._last_state is not None:
                    client.put_state(self._last_state)
            # else: the new thread sends the hello after its first try to attach
            self._clients[client] = loop
            if self._thread is None:
                self._ready = False
                self._stop.clear()
                self._thread = threading.Thread(
                    target=self._run, name=f"stream-{self.station}", daemon=True
                )
                self._thread.start()

    def remove(self, client: StreamClient) -> None:
        """Forget a client; the thread stops with the last one."""
        with self._lock:
            self._clients.pop(client, None)

    def close(self) -> None:
        """Stop the thread (server shutdown)."""
        self._stop.set()
        t = self._thread
        if t is not None:
            t.join(timeout=2.0)

    # ---- the thread --------------------------------------------------------------------

    def _hello_of(self, link: LinkClient | None, epoch: float | None) -> dict[str, Any]:
        if link is None:
            return {
                "type": "hello",
                "version": STREAM_VERSION,
                "station": self.station,
                "rate_hz": 0.0,
                "epoch_unix_s": 0.0,
                "channels": [],
                "max_fps": MAX_FPS,
            }
        return {
            "type": "hello",
            "version": STREAM_VERSION,
            "station": self.station,
            "rate_hz": link.info.rate_hz,
            "epoch_unix_s": epoch if epoch is not None else link.info.start_utc_ns * 1e-9,
            "channels": [
                {"name": n, "unit": u}
                for n, u in zip(link.channel_names, link.channel_units, strict=True)
            ],
            "max_fps": MAX_FPS,
        }

    def _epoch_of(self, link: LinkClient) -> float:
        """The UTC time of tick 0: from the ``utc_s`` channel of the newest sample (each tick
        writes its wall-clock time), else the segment's creation time."""
        names = link.channel_names
        got = link.newest()
        if got is not None and "utc_s" in names:
            tick, vals = got
            utc = float(vals[names.index("utc_s")])
            if math.isfinite(utc) and utc > 0:
                return utc - tick / link.info.rate_hz
        return link.info.start_utc_ns * 1e-9

    def _snapshot_clients(self) -> list[tuple[StreamClient, asyncio.AbstractEventLoop]]:
        with self._lock:
            return list(self._clients.items())

    def _run(self) -> None:
        period = 1.0 / MAX_FPS
        subs: dict[Subscription, _SubState] = {}
        last_tick = -1
        next_attach = 0.0
        next_state = 0.0
        change_key: tuple[Any, ...] | None = None
        blackbox: TripSnapshot | None = None
        bb_bits = 0
        next_wake = time.monotonic()
        link: LinkClient | None = None
        try:
            while not self._stop.is_set():
                clients = self._snapshot_clients()
                if not clients:
                    with self._lock:
                        if not self._clients:
                            self._thread = None
                            self._log_idle()
                            return
                    continue
                now = time.monotonic()
                if link is not None and link.replaced():
                    self._detach(link)
                    link = None
                    self._broadcast_hello(clients)
                if link is None and now >= next_attach:
                    next_attach = now + _ATTACH_EVERY_S
                    link = self._try_attach()
                    if link is not None:
                        got = link.newest()
                        last_tick = got[0] if got is not None else -1
                        subs.clear()
                        blackbox, bb_bits = None, 0
                        if self._ready:
                            self._broadcast_hello(clients)
                if not self._ready:  # the first try: the clients waiting get their hello
                    with self._lock:
                        self._ready = True
                    self._broadcast_hello(self._snapshot_clients())
                newest: npt.NDArray[np.float64] | None = None
                tick: int | None = None
                if link is not None:
                    t0 = time.perf_counter()
                    try:
                        ticks, vals, _lost = link.read_since(last_tick)
                    except (LinkError, OSError) as exc:
                        logger.warning("stream: reading the ring failed: %s", exc)
                        ticks, vals = np.empty(0, np.int64), np.empty((0, link.n_channels))
                    if ticks.size:
                        last_tick = int(ticks[-1])
                    self.reads += 1
                    built = self._build_frames(link, clients, subs, ticks, vals, now)
                    self.read_seconds += time.perf_counter() - t0
                    if built:
                        self._deliver(built)
                    got = link.newest()
                    if got is not None:
                        tick, newest = got
                # The state: 10 Hz, and at once when the safety picture changes.
                key = self._change_key(link, newest)
                if key != change_key or now >= next_state:
                    change_key = key
                    next_state = now + STATE_PERIOD_S
                    bits = int(key[3]) if key[3] is not None else 0
                    if link is not None and bits and (blackbox is None or bits != bb_bits):
                        with contextlib.suppress(LinkError, OSError):
                            blackbox = link.read_blackbox()
                        bb_bits = bits
                    elif not bits:
                        blackbox, bb_bits = None, 0
                    self._publish_state(link, tick, newest, blackbox)
                next_wake += period
                delay = next_wake - time.monotonic()
                if delay < -period:  # far behind (a stall): do not try to catch up
                    next_wake = time.monotonic() + period
                    delay = period
                self._stop.wait(max(delay, 0.0))
        except Exception:
            logger.exception("stream hub thread failed")
            with self._lock:
                self._thread = None
        finally:
            if link is not None:
                self._detach(link)

    def _log_idle(self) -> None:
        if self.reads:
            logger.info(
                "stream hub idle (no clients); since the start: %d reads, read and encode "
                "%.0f us each on average, %d frame bodies built",
                self.reads,
                1e6 * self.read_seconds / self.reads,
                self.frames_built,
            )

    def _try_attach(self) -> LinkClient | None:
        try:
            link = self._attach(self.station)
        except (FileNotFoundError, LinkError, OSError):
            return None
        self._link = link
        self._hello = self._hello_of(link, self._epoch_of(link))
        return link

    def _detach(self, link: LinkClient) -> None:
        if self._link is link:
            self._link = None
            self._hello = self._hello_of(None, None)
        with contextlib.suppress(Exception):
            link.detach()

    def _broadcast_hello(
        self, clients: list[tuple[StreamClient, asyncio.AbstractEventLoop]]
    ) -> None:
        text = dict(self._hello)
        for client, loop in clients:
            with contextlib.suppress(RuntimeError):  # the loop closed
                loop.call_soon_threadsafe(_hello_to, client, text)

    def _build_frames(
        self,
        link: LinkClient,
        clients: list[tuple[StreamClient, asyncio.AbstractEventLoop]],
        subs: dict[Subscription, _SubState],
        ticks: npt.NDArray[np.int64],
        vals: npt.NDArray[np.float64],
        now: float,
    ) -> dict[Subscription, tuple[int, int, int, float, bytes]]:
        wanted = {c.sub for c, _ in clients}
        for gone in set(subs) - wanted:
            del subs[gone]
        n_ch = link.n_channels
        built: dict[Subscription, tuple[int, int, int, float, bytes]] = {}
        epoch = float(self._hello["epoch_unix_s"])
        for sub in wanted:
            st = subs.get(sub)
            if st is None:
                st = subs[sub] = _SubState(sub, next_due=now)
            idx = sub.channels if sub.channels is not None else tuple(range(n_ch))
            if ticks.size:
                st.ticks.append(ticks)
                st.vals.append(vals if sub.channels is None else vals[:, list(idx)])
            if now + 1e-3 < st.next_due or not st.ticks:
                continue
            st.next_due = max(st.next_due + 1.0 / sub.max_fps, now)
            t_all = np.concatenate(st.ticks) if len(st.ticks) > 1 else st.ticks[0]
            v_all = np.concatenate(st.vals) if len(st.vals) > 1 else st.vals[0]
            st.ticks.clear()
            st.vals.clear()
            body, n, c, flags = encode_body(idx, t_all, v_all, link.info.rate_hz, sub.max_rows)
            built[sub] = (n, c, flags, epoch, body)
            self.frames_built += 1
        return built

    def _deliver(self, built: dict[Subscription, tuple[int, int, int, float, bytes]]) -> None:
        by_loop: dict[asyncio.AbstractEventLoop, list[StreamClient]] = {}
        for client, loop in self._snapshot_clients():
            by_loop.setdefault(loop, []).append(client)
        for loop, clients in by_loop.items():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_frames_to, clients, built)

    def _change_key(
        self, link: LinkClient | None, newest: npt.NDArray[np.float64] | None
    ) -> tuple[Any, ...]:
        if link is None or newest is None:
            return (link is not None, None, None, None, None)
        names = link.channel_names

        def v(name: str) -> float | None:
            return float(newest[names.index(name)]) if name in names else None

        return (True, v("safety_state"), v("mode"), v("faults_latched"), v("estop_input"))

    def _publish_state(
        self,
        link: LinkClient | None,
        tick: int | None,
        newest: npt.NDArray[np.float64] | None,
        blackbox: TripSnapshot | None,
    ) -> None:
        if link is None:
            view = StationView(station=self.station, connected=False, alive=False)
        else:
            c_age = link.controller_heartbeat_age_s()
            s_age = link.server_heartbeat_age_s()
            view = StationView(
                station=self.station,
                connected=True,
                alive=link.controller_alive(0.5),
                rate_hz=link.info.rate_hz,
                epoch_unix_s=float(self._hello["epoch_unix_s"]),
                names=link.channel_names,
                units=link.channel_units,
                tick=tick,
                newest=newest,
                controller_heartbeat_age_s=None if math.isinf(c_age) else c_age,
                server_heartbeat_age_s=None if math.isinf(s_age) else s_age,
                controller_pid=link.info.controller_pid,
                blackbox=blackbox,
            )
        try:
            fields = self._describe(view)
        except Exception:
            logger.exception("stream: building the state failed")
            return
        self._state_seq += 1
        msg = {"type": "state", "seq": self._state_seq, "server_time_unix_s": time.time()}
        msg.update(fields)
        text = json.dumps(msg, allow_nan=False, default=str)
        self._last_state = text
        by_loop: dict[asyncio.AbstractEventLoop, list[StreamClient]] = {}
        for client, loop in self._snapshot_clients():
            by_loop.setdefault(loop, []).append(client)
        for loop, clients in by_loop.items():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(_state_to, clients, text)


def _hello_to(client: StreamClient, hello: dict[str, Any]) -> None:
    client.restart()
    client.reply(hello)


def _frames_to(
    clients: list[StreamClient], built: dict[Subscription, tuple[int, int, int, float, bytes]]
) -> None:
    for client in clients:
        got = built.get(client.sub)
        if got is not None:
            client.put_frame(*got)


def _state_to(clients: list[StreamClient], text: str) -> None:
    for client in clients:
        client.put_state(text)
