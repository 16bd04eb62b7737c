"""The results of a finished trial: its recorded signals for plotting, and what they show.

* :func:`signals` - chosen channels of a recording within a time window, min/max-decimated to
  at most ``max_points`` per channel: each bucket of samples becomes two points, its minimum and
  its maximum in the order they occurred, stamped with the bucket's first and last sample time,
  so that a plot of the decimated trace has the same envelope as the full one. A window with
  no more samples than ``max_points`` comes back at full resolution.
* :func:`analyse` - by the protocol's kind:

  - torque protocols (``torque_prbs``, ``torque_multisine`` blocks): the frequency response
    from the torque reference the loop was given (``tau_ref``: the block's perturbation plus
    gravity compensation) to the measured spring torque (``tau_meas``), per perturbed joint
    and block, like Fig. 12 of Otten et al. 2015. H1 = S_uy / S_uu with the coherence
    |S_uy|^2 / (S_uu S_yy), the cross and auto spectra from ``scipy.signal.csd`` / ``welch``.
    A periodic excitation with at least two whole periods free of its fades is averaged period
    by period (one segment per period, rectangular window: no leakage, the first period is
    left out for the transients when three or more remain); otherwise Welch segments with a
    Hann window over the fade-free part. Lines the excitation does not reach are dropped; the
    response is averaged in logarithmic bins (40 per decade) and the -3 dB and -90 deg
    bandwidths are read as in Section V-A (``controller.design.identify``);
  - position protocols (``ramp_and_hold``, ``cycloid``, ``hold``): reference against measured
    angle per joint over the played program, with the RMS and the largest error (Fig. 13).

The time axis of both is seconds from the recording's first sample; ``program_offset_s`` is where
the program's first sample is on it (the recording starts a few ticks before the program), so a
program event at ``onset_s`` is at ``program_offset_s + onset_s``.

Recordings and analyses are cached per file (path, size, modification time): a finished
trial's recording never changes, and re-reading and decompressing it is what a request costs.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal as sps

from controller.design.identify import FrequencyResponse, bandwidths
from controller.device import DT_S, N_JOINTS
from controller.protocols.protocol import Block, BlockKind, Protocol
from server.trials.chunks import LocatedRecording
from server.trials.recording import RECORDED_CHANNELS, Recording, read_recording

__all__ = [
    "CHANNEL_GROUPS",
    "AnalysisError",
    "analyse",
    "cached_recording",
    "channel_names",
    "signals",
]

#: Per-joint channel groups a request may name instead of the four channels (``q`` = q_q1..q_q4).
CHANNEL_GROUPS: tuple[str, ...] = tuple(
    dict.fromkeys(c.rsplit("_q", 1)[0] for c in RECORDED_CHANNELS if c[-3:-1] == "_q")
)
#: The channels shown when a request names none.
DEFAULT_CHANNELS: dict[str, tuple[str, ...]] = {
    "torque": ("ref_tau", "tau_ref", "tau_meas", "q"),
    "position": ("ref_q", "q", "tau_meas"),
}
_TORQUE_KINDS = (BlockKind.TORQUE_PRBS, BlockKind.TORQUE_MULTISINE)
_MOVE_KINDS = (BlockKind.RAMP_AND_HOLD, BlockKind.CYCLOID)
# Decimals a value is sent with, by unit: the float32 resolution of the recording or finer.
_DECIMALS = {"rad": 6, "rad/s": 5, "N m": 5, "V": 5, "Pa": 0}
_BINS_PER_DECADE = 40
_MIN_WELCH_SAMPLES = 512


class AnalysisError(ValueError):
    """A request the recording cannot answer (``field``: the parameter, for the 422)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


# ---------------------------------------------------------------------- the recording cache
@dataclass(frozen=True)
class _Key:
    path: str
    size: int
    mtime_ns: int


def _key(path: Path | LocatedRecording) -> _Key:
    if isinstance(path, LocatedRecording):
        if path.path is None:  # the database's bytes: they are known by their checksum
            return _Key(f"db:{path.trial_id}:{path.sha256}", path.size, 0)
        path = path.path
    st = path.stat()
    return _Key(str(path), st.st_size, st.st_mtime_ns)


class _Lru:
    """A small least-recently-used cache, bounded by a byte budget (thread-safe)."""

    def __init__(self, max_bytes: int, max_items: int) -> None:
        self.max_bytes = max_bytes
        self.max_items = max_items
        self._items: OrderedDict[_Key, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: _Key) -> Any:
        with self._lock:
            hit = self._items.get(key)
            if hit is None:
                return None
            self._items.move_to_end(key)
            return hit[0]

    def put(self, key: _Key, value: Any, size: int) -> None:
        with self._lock:
            self._items[key] = (value, size)
            self._items.move_to_end(key)
            while len(self._items) > 1 and (
                len(self._items) > self.max_items
                or sum(s for _, s in self._items.values()) > self.max_bytes
            ):
                self._items.popitem(last=False)


_RECORDINGS = _Lru(max_bytes=256 * 1024 * 1024, max_items=4)
_ANALYSES = _Lru(max_bytes=64 * 1024 * 1024, max_items=64)


def cached_recording(path: str | os.PathLike[str] | LocatedRecording) -> Recording:
    """The recording at ``path`` (or located in the database), read once while its file (or
    its checksum) stays the same."""
    p = path if isinstance(path, LocatedRecording) else Path(path)
    key = _key(p)
    rec: Recording | None = _RECORDINGS.get(key)
    if rec is None:
        rec = p.read() if isinstance(p, LocatedRecording) else read_recording(p)
        size = sum(a.nbytes for a in rec.channels.values()) + rec.ticks.nbytes
        _RECORDINGS.put(key, rec, size)
    return rec


def channel_names() -> tuple[str, ...]:
    """What a signals request may name: every recorded channel and every per-joint group."""
    return (*CHANNEL_GROUPS, *RECORDED_CHANNELS)


# ---------------------------------------------------------------------- signals
def _time_s(rec: Recording) -> np.ndarray:
    if rec.n_samples == 0:
        return np.zeros(0)
    out: np.ndarray = (rec.ticks - rec.ticks[0]).astype(np.float64) * DT_S
    return out


def _played(rec: Recording, n_program: int) -> np.ndarray:
    """Row of each program sample in the recording (-1 where it is not recorded)."""
    rows = np.full(max(n_program, 0), -1, dtype=np.int64)
    pi = rec.channels.get("program_index")
    if pi is None or rec.n_samples == 0:
        return rows
    idx = np.rint(pi).astype(np.int64)
    prev = np.concatenate([[0], idx[:-1]])
    played = np.flatnonzero((idx >= 1) & (idx != prev) & (idx <= n_program))
    rows[idx[played] - 1] = played
    return rows


def program_offset_s(rec: Recording, n_program: int) -> float | None:
    """Time of the program's first sample from the recording's first; None if never played."""
    rows = _played(rec, n_program)
    got = np.flatnonzero(rows >= 0)
    if got.size == 0:
        return None
    k = int(got[0])
    return float((rec.ticks[rows[k]] - rec.ticks[0]) * DT_S - k * DT_S)


def _resolve(names: list[str], mode: str) -> list[str]:
    if not names:
        names = list(DEFAULT_CHANNELS.get(mode, DEFAULT_CHANNELS["torque"]))
    allowed = set(RECORDED_CHANNELS)
    out: list[str] = []
    bad = [n for n in names if n not in allowed and n not in CHANNEL_GROUPS]
    if bad:
        raise AnalysisError(
            "channels",
            f"unknown channel(s) {', '.join(repr(b) for b in bad)}; allowed: the groups "
            f"{', '.join(CHANNEL_GROUPS)} (their four joints _q1.._q4) or a channel of "
            f"{', '.join(RECORDED_CHANNELS)}",
        )
    for n in names:
        expanded = [f"{n}_q{j}" for j in range(1, N_JOINTS + 1)] if n in CHANNEL_GROUPS else [n]
        out += [c for c in expanded if c not in out]
    return out


def _rounded(values: np.ndarray, unit: str) -> list[float | None]:
    v = np.round(values.astype(np.float64), _DECIMALS.get(unit, 0 if unit else 6))
    if not np.all(np.isfinite(v)):
        return [float(x) if math.isfinite(x) else None for x in v]
    out: list[float | None] = v.tolist()
    return out


def _minmax(values: np.ndarray, k: int) -> np.ndarray:
    """Per bucket of ``k`` samples its min and max in the order they occurred (2 per bucket)."""
    n = values.size
    nb = -(-n // k)
    padded = np.concatenate([values, np.full(nb * k - n, values[-1], dtype=values.dtype)])
    blocks = padded.reshape(nb, k)
    amin = np.argmin(blocks, axis=1)
    amax = np.argmax(blocks, axis=1)
    r = np.arange(nb)
    lo, hi = blocks[r, amin], blocks[r, amax]
    first = np.where(amin <= amax, lo, hi)
    second = np.where(amin <= amax, hi, lo)
    out: np.ndarray = np.column_stack([first, second]).ravel()
    return out


def signals(
    rec: Recording,
    *,
    channels: list[str],
    mode: str,
    n_program: int,
    t0_s: float | None,
    t1_s: float | None,
    max_points: int,
) -> dict[str, Any]:
    """Channels of ``rec`` in [t0, t1] s, at most ``max_points`` per channel (see the module)."""
    names = _resolve(channels, mode)
    t = _time_s(rec)
    duration = float(t[-1]) if t.size else 0.0
    lo = 0.0 if t0_s is None else float(t0_s)
    hi = duration if t1_s is None else float(t1_s)
    if not math.isfinite(lo) or lo < 0.0 or lo > duration:
        raise AnalysisError(
            "t0_s", f"t0_s={t0_s} is outside the recording; allowed 0..{duration:g} s"
        )
    if not math.isfinite(hi) or hi <= lo or hi > duration + DT_S / 2:
        raise AnalysisError(
            "t1_s", f"t1_s={t1_s} is not allowed; allowed {lo:g} < t1_s <= {duration:g} s"
        )
    i0 = int(np.searchsorted(t, lo - 1e-9, side="left"))
    i1 = int(np.searchsorted(t, hi + 1e-9, side="right"))
    n = i1 - i0
    decimated = n > max_points
    out: dict[str, Any] = {}
    if decimated:
        k = -(-n // (max_points // 2))
        starts = np.arange(i0, i1, k)
        ends = np.minimum(starts + k, i1) - 1
        times = np.column_stack([t[starts], t[ends]]).ravel()
        for c in names:
            unit = rec.units.get(c, "")
            out[c] = {"unit": unit, "values": _rounded(_minmax(rec.channels[c][i0:i1], k), unit)}
    else:
        times = t[i0:i1]
        for c in names:
            unit = rec.units.get(c, "")
            out[c] = {"unit": unit, "values": _rounded(rec.channels[c][i0:i1], unit)}
    return {
        "t_s": np.round(times, 3).tolist(),
        "channels": out,
        "decimated": decimated,
        "rows_total": n,
        "rows_recording": rec.n_samples,
        "duration_s": duration,
        "t0_s": float(t[i0]) if n else lo,
        "t1_s": float(t[i1 - 1]) if n else hi,
        "program_offset_s": program_offset_s(rec, n_program),
    }


# ---------------------------------------------------------------------- frequency response
def _period_n(b: Block) -> int:
    """Samples in one period of a torque block's signal."""
    if b.kind == BlockKind.TORQUE_PRBS:
        return round(((1 << b.prbs_bits) - 1) * b.bit_period_s / DT_S)
    return round(b.period_s / DT_S)


def _band_hz(b: Block) -> tuple[float, float]:
    """The frequencies the block's signal excites (Hz)."""
    if b.kind == BlockKind.TORQUE_PRBS:
        # a PRBS of bit period T has no power at multiples of 1/T; keep below the first null
        return 0.0, min(0.5 / DT_S, 1.0 / b.bit_period_s) * 0.999
    return b.f_min_hz, b.f_max_hz


@dataclass
class _Segments:
    block: Block
    block_index: int
    joint: int  # 0-based
    label: str
    u: list[np.ndarray]
    y: list[np.ndarray]
    whole_periods: bool


def _frf(seg: _Segments) -> dict[str, Any]:
    b = seg.block
    n_period = _period_n(b)
    if seg.whole_periods:
        u = np.concatenate(seg.u)
        y = np.concatenate(seg.y)
        kw: dict[str, Any] = {"nperseg": n_period, "noverlap": 0, "window": "boxcar"}
        method = "periodic"
        used = len(seg.u)
    else:
        # Welch over each fade-free window; the spectra of several windows are averaged
        longest = max(x.size for x in seg.u)
        nper = 2 ** int(math.log2(max(longest // 4, 256)))
        kw = {"nperseg": nper, "noverlap": nper // 2, "window": "hann"}
        method = "welch"
        used = sum(max(0, (x.size - nper) // (nper // 2) + 1) for x in seg.u)
    spectra = []
    for uu, yy in ((u, y),) if seg.whole_periods else zip(seg.u, seg.y, strict=True):
        f, suu = sps.welch(uu, fs=1.0 / DT_S, detrend=False, **kw)
        _, syy = sps.welch(yy, fs=1.0 / DT_S, detrend=False, **kw)
        _, suy = sps.csd(uu, yy, fs=1.0 / DT_S, detrend=False, **kw)
        w = uu.size
        spectra.append((w * suu, w * syy, w * suy))
    weight = float(sum(u_.size for u_ in (seg.u if not seg.whole_periods else [u])))
    suu = sum(s[0] for s in spectra) / weight
    syy = sum(s[1] for s in spectra) / weight
    suy = sum(s[2] for s in spectra) / weight
    lo_hz, hi_hz = _band_hz(b)
    peak = float(np.max(suu[1:])) if suu.size > 1 else 0.0
    keep = (f > 0) & (f >= lo_hz) & (f <= hi_hz) & (suu > 1e-3 * peak)
    if np.count_nonzero(keep) < 3:
        raise AnalysisError("recording", "the excitation has too few frequency lines")
    h = suy[keep] / suu[keep]
    coh = np.clip(np.abs(suy[keep]) ** 2 / np.maximum(suu[keep] * syy[keep], 1e-300), 0.0, 1.0)
    raw = FrequencyResponse(f[keep], h, coh)
    bw = bandwidths(raw, bins_per_decade=_BINS_PER_DECADE)
    sm = raw.log_smoothed(_BINS_PER_DECADE)
    low = raw.gain_db[: max(3, min(10, raw.freqs_hz.size // 100))]
    return {
        "joint": f"q{seg.joint + 1}",
        "block_index": seg.block_index,
        "label": seg.label,
        "signal": str(b.kind),
        "amplitude_nm": float(b.amplitude),
        "input_channel": f"tau_ref_q{seg.joint + 1}",
        "output_channel": f"tau_meas_q{seg.joint + 1}",
        "method": method,
        "segments": int(used),
        "lines": int(raw.freqs_hz.size),
        "band_hz": [float(raw.freqs_hz[0]), float(raw.freqs_hz[-1])],
        "freqs_hz": np.round(sm.freqs_hz, 5).tolist(),
        "gain_db": np.round(sm.gain_db, 3).tolist(),
        "phase_deg": np.round(sm.phase_deg, 2).tolist(),
        "coherence": np.round(sm.coherence, 4).tolist(),
        "bandwidth_3db_hz": bw["bandwidth_3db_hz"],
        "bandwidth_90deg_hz": bw["bandwidth_90deg_hz"],
        "low_frequency_gain_db": float(np.mean(low)),
        "mean_coherence": float(np.mean(coh)),
    }


def _torque_segments(
    rec: Recording, rows: np.ndarray, protocol: Protocol, events: list[dict[str, Any]]
) -> tuple[list[_Segments], list[str]]:
    groups: dict[tuple[int, int], _Segments] = {}
    notes: list[str] = []
    for e in events:
        bi = int(e.get("block_index", -1))
        if not 0 <= bi < len(protocol.blocks):
            continue
        b = protocol.blocks[bi]
        if b.kind not in _TORQUE_KINDS:
            continue
        a = round(float(e["onset_s"]) / DT_S)
        dur = round(float(e["duration_s"]) / DT_S)
        n_period = _period_n(b)
        fade_in = round(b.fade_in_s / DT_S)
        fade_out = round(b.fade_out_s / DT_S)
        ks = [
            k
            for k in range(b.periods)
            if k * n_period >= fade_in and (k + 1) * n_period <= dur - fade_out
        ]
        spans: list[tuple[int, int]] = [(a + k * n_period, a + (k + 1) * n_period) for k in ks]
        whole = len(spans) >= 2
        if len(spans) >= 3:
            spans = spans[1:]  # the first period carries the transients
        if not whole:
            spans = [(a + fade_in, a + dur - fade_out)]
        for j in b.joints:
            seg = groups.setdefault(
                (bi, j - 1),
                _Segments(b, bi, j - 1, b.label or f"{b.kind} {bi + 1}", [], [], whole),
            )
            seg.whole_periods = seg.whole_periods and whole
            for s0, s1 in spans:
                if s0 < 0 or s1 > rows.size:
                    continue
                r = rows[s0:s1]
                if r.size == 0 or np.any(r < 0) or r[-1] - r[0] != r.size - 1:
                    notes.append(f"{seg.label} q{j}: a period with unrecorded samples was left out")
                    continue
                seg.u.append(rec.channels[f"tau_ref_q{j}"][r[0] : r[-1] + 1].astype(np.float64))
                seg.y.append(rec.channels[f"tau_meas_q{j}"][r[0] : r[-1] + 1].astype(np.float64))
    out = []
    for seg in groups.values():
        if not seg.u:
            notes.append(f"{seg.label} q{seg.joint + 1}: nothing of it was recorded")
        elif seg.whole_periods and len(seg.u) < 2:
            seg.whole_periods = False
            out.append(seg)
        elif not seg.whole_periods and max(x.size for x in seg.u) < _MIN_WELCH_SAMPLES:
            notes.append(f"{seg.label} q{seg.joint + 1}: too short for a frequency response")
        else:
            out.append(seg)
    return out, notes


# ---------------------------------------------------------------------- tracking
def _tracking(rec: Recording, rows: np.ndarray, protocol: Protocol) -> list[dict[str, Any]]:
    got = rows[rows >= 0]
    moved = {j - 1 for b in protocol.blocks if b.kind in _MOVE_KINDS for j in b.joints}
    out = []
    t = _time_s(rec)
    for j in range(N_JOINTS):
        ref = rec.channels[f"ref_q_q{j + 1}"][got].astype(np.float64)
        q = rec.channels[f"q_q{j + 1}"][got].astype(np.float64)
        err = ref - q
        if err.size == 0:
            continue
        i = int(np.argmax(np.abs(err)))
        out.append(
            {
                "joint": f"q{j + 1}",
                "perturbed": j in moved,
                "reference_channel": f"ref_q_q{j + 1}",
                "measured_channel": f"q_q{j + 1}",
                "samples": int(err.size),
                "rms_error_rad": float(np.sqrt(np.mean(err**2))),
                "max_error_rad": float(abs(err[i])),
                "max_error_at_s": float(t[got[i]]),
            }
        )
    return out


# ---------------------------------------------------------------------- analysis
def analyse(
    path: str | os.PathLike[str] | LocatedRecording,
    *,
    trial_id: str,
    protocol: Protocol,
    mode: str,
    n_program: int,
    events: list[dict[str, Any]],
) -> dict[str, Any]:
    """The analysis of a trial's recording (see the module docstring); cached per file."""
    p = path if isinstance(path, LocatedRecording) else Path(path)
    key = _key(p)
    hit: dict[str, Any] | None = _ANALYSES.get(key)
    if hit is not None and hit["trial_id"] == trial_id:
        return {**hit, "cached": True}
    started = time.perf_counter()
    rec = cached_recording(p)
    rows = _played(rec, n_program)
    result: dict[str, Any] = {
        "trial_id": trial_id,
        "protocol_kind": mode,
        "kind": "none",
        "program_offset_s": program_offset_s(rec, n_program),
        "samples_played": int(np.count_nonzero(rows >= 0)),
        "frequency_responses": [],
        "tracking": [],
        "notes": [],
    }
    if result["samples_played"] == 0:
        result["notes"].append("the recording holds no sample of the program")
    elif mode == "torque":
        segments, notes = _torque_segments(rec, rows, protocol, events)
        result["notes"] += notes
        for seg in segments:
            try:
                result["frequency_responses"].append(_frf(seg))
            except AnalysisError as exc:
                result["notes"].append(f"{seg.label} q{seg.joint + 1}: {exc}")
        if result["frequency_responses"]:
            result["kind"] = "frequency_response"
        elif not segments and not notes:
            result["notes"].append(
                "the protocol has no PRBS or multisine block: no frequency response"
            )
    else:
        result["tracking"] = _tracking(rec, rows, protocol)
        result["kind"] = "tracking" if result["tracking"] else "none"
    result["computed_in_s"] = time.perf_counter() - started
    result["cached"] = False
    size = 64 * 1024 * (1 + len(result["frequency_responses"]))
    _ANALYSES.put(key, result, size)
    return result
