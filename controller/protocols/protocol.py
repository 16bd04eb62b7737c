"""Perturbation protocols: what they are, how they are checked, and how they become a program.

A :class:`Protocol` is a named list of :class:`Block` s (torque PRBS, torque multisine,
ramp-and-hold stretch, cycloid, zero-impedance hold, position hold, rest), each with its joints,
amplitude, band or velocity, duration, repetitions, fades and rest after it; the order of the
block repetitions can be randomised with a recorded seed. Everything here is SI (N m, rad,
rad/s, s, Hz); the server converts degrees at its edge.

* :func:`validate` reports every problem at once, each with its field path, the value and what
  is allowed (the server turns them into a 422 response). Nothing is compiled from a protocol
  with problems.
* :func:`compile_protocol` turns a valid protocol into a :class:`CompiledProgram`: per-sample
  (n, 4) reference arrays for the controller's program buffer, the controller mode that plays
  them, and the events (block repetitions with onset and duration) for the record and the BIDS
  export.

A protocol is either a *torque* protocol (PRBS, multisine, zero impedance, rest; played in torque
mode: reference torque plus gravity compensation, the arm otherwise free) or a *position*
protocol (ramp-and-hold, cycloid, hold, rest; played in position mode around its start pose).
Mixing the two in one protocol is refused: switching between a free arm and position control
in the middle of a trial would make the arm jump to wherever the position reference happens to
be. A position program starts with a smooth move from the arm's current pose to the start pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from controller.control.safety import SafetyLimits
from controller.control.tick import Mode
from controller.device import DT_S, MAX_TORQUE_NM, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.protocols import signals

__all__ = [
    "BLOCK_KINDS",
    "MAX_PROGRAM_S",
    "MAX_PROTOCOL_VELOCITY_RAD_S",
    "POSITION_KINDS",
    "TORQUE_KINDS",
    "Block",
    "BlockKind",
    "CompiledProgram",
    "Event",
    "Problem",
    "Protocol",
    "ProtocolError",
    "compile_protocol",
    "protocol_mode",
    "validate",
]


class BlockKind(StrEnum):
    """What a :class:`Block` is: the one list of block kinds (the server's wire names too)."""

    TORQUE_PRBS = "torque_prbs"
    TORQUE_MULTISINE = "torque_multisine"
    RAMP_AND_HOLD = "ramp_and_hold"
    CYCLOID = "cycloid"
    ZERO_IMPEDANCE = "zero_impedance"
    HOLD = "hold"
    REST = "rest"


#: Every block kind, as plain strings, in the enum's order.
BLOCK_KINDS = tuple(k.value for k in BlockKind)
#: The kinds of a torque protocol and of a position protocol (rest belongs to both).
TORQUE_KINDS: tuple[str, ...] = (
    BlockKind.TORQUE_PRBS,
    BlockKind.TORQUE_MULTISINE,
    BlockKind.ZERO_IMPEDANCE,
    BlockKind.REST,
)
POSITION_KINDS: tuple[str, ...] = (
    BlockKind.RAMP_AND_HOLD,
    BlockKind.CYCLOID,
    BlockKind.HOLD,
    BlockKind.REST,
)
#: Blocks given by their duration alone (no joints, no signal): the arm free, held or at rest.
_DURATION_ONLY_KINDS = (BlockKind.ZERO_IMPEDANCE, BlockKind.HOLD, BlockKind.REST)
#: Longest program (the controller's program buffer holds 300 s at 1 kHz).
MAX_PROGRAM_S = 300.0
#: Fastest reference a protocol may ask for (the paper reached 6.5 rad/s with the dummy arm).
MAX_PROTOCOL_VELOCITY_RAD_S = 10.0
#: Speed of the move from the current pose to a position protocol's start pose.
TRANSFER_VELOCITY_RAD_S = 0.5
#: Hold at the start pose before the first block and after the last one (s).
LEAD_S = 0.5
TAIL_S = 0.5


@dataclass(frozen=True)
class Block:
    """One block of a protocol. Which fields matter depends on ``kind`` (a :class:`BlockKind`).

    torque_prbs: joints, amplitude (N m, the +/- level), prbs_bits, bit_period_s, periods.
    torque_multisine: joints, amplitude (N m, the peak), f_min_hz, f_max_hz, period_s, phase,
        periods. Each joint gets its own random phases (seed + joint) so that the joints'
        excitations are uncorrelated; with Schroeder phases joint j is shifted by j/4 period.
    ramp_and_hold: joints, amplitude (rad, from the start pose), velocity_rad_s, hold_s, and the
        ramp back (return_to_start).
    cycloid: joints, amplitude (rad), period_s (the ramp period), hold_s, return_to_start.
    zero_impedance (torque protocols) / hold (position protocols) / rest: duration_s.
    All: repetitions, fade_in_s / fade_out_s (torque signals), rest_after_s.
    """

    kind: str
    joints: tuple[int, ...] = ()
    amplitude: float = 0.0
    duration_s: float = 0.0
    prbs_bits: int = 10
    bit_period_s: float = DT_S
    periods: int = 1
    f_min_hz: float = 0.2
    f_max_hz: float = 20.0
    period_s: float = 1.0
    phase: str = "schroeder"
    velocity_rad_s: float = 1.0
    hold_s: float = 1.0
    return_to_start: bool = True
    repetitions: int = 1
    fade_in_s: float = 0.0
    fade_out_s: float = 0.0
    rest_after_s: float = 0.0
    label: str = ""


@dataclass(frozen=True)
class Protocol:
    """A named, versioned list of blocks (the version is the server's business)."""

    name: str
    blocks: tuple[Block, ...]
    start_pose_rad: tuple[float, float, float, float] = (0.35, 0.35, 0.0, 1.4)
    randomize_order: bool = False
    seed: int = 0
    description: str = ""


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a protocol: where, what was given, what is allowed."""

    path: str
    value: Any
    allowed: str
    message: str

    def as_dict(self) -> dict[str, Any]:
        value = self.value
        if isinstance(value, float) and not math.isfinite(value):
            value = str(value)
        return {"path": self.path, "value": value, "allowed": self.allowed, "message": self.message}


class ProtocolError(ValueError):
    """A protocol with problems was given to :func:`compile_protocol`."""

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = problems
        first = problems[0]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        super().__init__(f"{first.path}: {first.message}{more}")


@dataclass(frozen=True)
class Event:
    """One block repetition in a compiled program (times from the program's first sample)."""

    onset_s: float
    duration_s: float
    block_index: int
    repetition: int
    kind: str
    label: str


@dataclass
class CompiledProgram:
    """What the controller plays: (n, 4) references at 1 kHz and the mode that plays them."""

    mode: Mode
    ref_angle_rad: np.ndarray
    ref_velocity_rad_s: np.ndarray
    ref_torque_nm: np.ndarray
    events: list[Event] = field(default_factory=list)
    order: list[tuple[int, int]] = field(default_factory=list)
    seed: int = 0

    @property
    def n_samples(self) -> int:
        return int(self.ref_angle_rad.shape[0])

    @property
    def duration_s(self) -> float:
        return self.n_samples * DT_S

    def event_at(self, index: int) -> Event | None:
        """The event that contains sample ``index`` (None in lead-in, rests, tail)."""
        t = index * DT_S
        for ev in self.events:
            if ev.onset_s <= t < ev.onset_s + ev.duration_s:
                return ev
        return None


def protocol_mode(protocol: Protocol) -> Mode:
    """TORQUE for a torque protocol, POSITION for a position protocol (rest-only: TORQUE)."""
    kinds = {b.kind for b in protocol.blocks} - {BlockKind.REST}
    if kinds and kinds <= set(POSITION_KINDS):
        return Mode.POSITION
    return Mode.TORQUE


# ------------------------------------------------------------------------------ validation
def _num(x: Any) -> float | None:
    if isinstance(x, bool):
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class _Checker:
    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def add(self, path: str, value: Any, allowed: str, message: str | None = None) -> None:
        self.problems.append(
            Problem(path, value, allowed, message or f"{value!r} is not allowed; allowed {allowed}")
        )

    def rng(
        self, path: str, value: Any, lo: float, hi: float, unit: str, *, lo_open: bool = False
    ) -> float | None:
        v = _num(value)
        u = f" {unit}" if unit else ""
        allowed = f"{lo:g} {'<' if lo_open else '<='} x <= {hi:g}{u}"
        if v is None or (v <= lo if lo_open else v < lo) or v > hi:
            self.add(path, value, allowed)
            return None
        return v

    def whole(self, path: str, value: Any, lo: float, hi: float) -> float | None:
        """A duration that must be a whole number of ticks."""
        v = self.rng(path, value, lo, hi, "s")
        if v is None:
            return None
        n = v / DT_S
        if abs(n - round(n)) > 1e-6:
            self.add(
                path,
                value,
                f"a multiple of {DT_S:g} s",
                f"{value!r} s is not a whole number of 1 ms ticks",
            )
            return None
        return v

    def integer(self, path: str, value: Any, lo: int, hi: int) -> int | None:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            self.add(path, value, f"an integer {lo}-{hi}")
            return None
        if not lo <= int(value) <= hi:
            self.add(path, value, f"{lo} <= x <= {hi}")
            return None
        return int(value)


def validate(protocol: Protocol, limits: SafetyLimits | None = None) -> list[Problem]:
    """Every problem of ``protocol`` against the device and the patient ``limits``.

    An empty list means the protocol can be compiled. Limits default to the device's own.
    Dry-running the compiled program (:mod:`controller.protocols.dryrun`) then predicts what the
    arm and
    the safety layer will do; validation checks what can be checked without simulating.
    """
    lim = limits or SafetyLimits(torque_limit_nm=(MAX_TORQUE_NM,) * N_JOINTS)
    c = _Checker()
    if not isinstance(protocol.name, str) or not protocol.name.strip():
        c.add("name", protocol.name, "a non-empty name")
    if not protocol.blocks:
        c.add("blocks", [], "at least one block", "a protocol needs at least one block")
    c.integer("seed", protocol.seed, 0, 2**31 - 1)
    kinds = {b.kind for b in protocol.blocks if isinstance(b.kind, str)}
    torque = kinds & (set(TORQUE_KINDS) - {BlockKind.REST})
    position = kinds & (set(POSITION_KINDS) - {BlockKind.REST})
    if torque and position:
        for i, b in enumerate(protocol.blocks):
            if b.kind in position:
                c.add(
                    f"blocks[{i}].kind",
                    b.kind,
                    f"torque blocks only ({', '.join(sorted(torque))} are in this protocol)",
                    f"{b.kind!r} cannot be mixed with torque blocks in one protocol; make "
                    "a separate position protocol",
                )
    # Start pose (position protocols): inside the patient's ROM and its soft walls.
    margin = lim.soft_wall_margin_rad
    lo = np.asarray(lim.rom_min_rad) + margin
    hi = np.asarray(lim.rom_max_rad) - margin
    pose = protocol.start_pose_rad
    pose_ok = len(pose) == N_JOINTS
    if not pose_ok:
        c.add("start_pose_rad", list(pose), f"{N_JOINTS} angles (rad)")
    elif position:
        for j in range(N_JOINTS):
            v = _num(pose[j])
            if v is None or not lo[j] <= v <= hi[j]:
                pose_ok = False
                c.add(
                    f"start_pose_rad[{j}]",
                    pose[j],
                    f"{lo[j]:.3f} <= q{j + 1} <= {hi[j]:.3f} rad (patient ROM inside the soft "
                    "walls)",
                )
    total = LEAD_S + TAIL_S
    for i, b in enumerate(protocol.blocks):
        total += _validate_block(
            c, f"blocks[{i}]", b, lim, pose if pose_ok else None, lo, hi, bool(position)
        )
    if total > MAX_PROGRAM_S + 1e-9:
        c.add(
            "blocks",
            round(total, 3),
            f"a total duration <= {MAX_PROGRAM_S:g} s",
            f"the protocol lasts {total:.1f} s; the program buffer holds {MAX_PROGRAM_S:g} s",
        )
    return c.problems


def _validate_block(
    c: _Checker,
    p: str,
    b: Block,
    lim: SafetyLimits,
    pose: tuple[float, ...] | None,
    lo: np.ndarray,
    hi: np.ndarray,
    position_protocol: bool,
) -> float:
    """Check one block; return its duration in seconds (0 where it cannot be computed)."""
    if b.kind not in BLOCK_KINDS:
        c.add(f"{p}.kind", b.kind, "one of " + ", ".join(BLOCK_KINDS))
        return 0.0
    reps = c.integer(f"{p}.repetitions", b.repetitions, 1, 1000) or 1
    rest_after = c.rng(f"{p}.rest_after_s", b.rest_after_s, 0.0, 600.0, "s") or 0.0
    if b.kind == BlockKind.HOLD and not position_protocol:
        c.add(
            f"{p}.kind",
            b.kind,
            "zero_impedance or rest in a torque protocol",
            "'hold' is a position block; use 'zero_impedance' in a torque protocol",
        )
    joints: list[int] = []
    needs_joints = b.kind not in _DURATION_ONLY_KINDS
    if needs_joints:
        if not b.joints:
            c.add(f"{p}.joints", list(b.joints), "one or more of 1, 2, 3, 4")
        for k, j in enumerate(b.joints):
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 1 <= j <= 4:
                c.add(f"{p}.joints[{k}]", j, "1, 2, 3 or 4 (q1-q4)")
            else:
                joints.append(int(j))
        if len(set(joints)) != len(joints):
            c.add(f"{p}.joints", list(b.joints), "each joint at most once")
    duration = 0.0
    if b.kind in _DURATION_ONLY_KINDS:
        duration = c.whole(f"{p}.duration_s", b.duration_s, DT_S, MAX_PROGRAM_S) or 0.0
    elif b.kind == BlockKind.TORQUE_PRBS:
        bits = c.integer(f"{p}.prbs_bits", b.prbs_bits, 2, 16)
        bit_s = c.whole(f"{p}.bit_period_s", b.bit_period_s, DT_S, 1.0)
        periods = c.integer(f"{p}.periods", b.periods, 1, 100)
        for j in joints:
            c.rng(
                f"{p}.amplitude", b.amplitude, 0.0, lim.torque_limit_nm[j - 1], "N m", lo_open=True
            )
        if bits and bit_s and periods:
            duration = (2**bits - 1) * bit_s * periods
        _check_fades(c, p, b, duration)
    elif b.kind == BlockKind.TORQUE_MULTISINE:
        period = c.whole(f"{p}.period_s", b.period_s, 0.01, 600.0)
        fmax = c.rng(f"{p}.f_max_hz", b.f_max_hz, 0.0, 0.5 / DT_S, "Hz", lo_open=True)
        fmin = c.rng(f"{p}.f_min_hz", b.f_min_hz, 0.0, 0.5 / DT_S, "Hz")
        if fmin is not None and fmax is not None and fmin >= fmax:
            c.add(f"{p}.f_min_hz", b.f_min_hz, f"< f_max_hz ({fmax:g} Hz)")
        if period and fmax is not None and fmax < 1.0 / period:
            c.add(
                f"{p}.f_max_hz",
                b.f_max_hz,
                f">= 1/period_s = {1.0 / period:g} Hz",
                "the band holds no line of the period; lengthen period_s or widen the band",
            )
        if b.phase not in ("schroeder", "random"):
            c.add(f"{p}.phase", b.phase, "schroeder or random")
        periods = c.integer(f"{p}.periods", b.periods, 1, 1000)
        for j in joints:
            c.rng(
                f"{p}.amplitude", b.amplitude, 0.0, lim.torque_limit_nm[j - 1], "N m", lo_open=True
            )
        if period and periods:
            duration = period * periods
        _check_fades(c, p, b, duration)
    else:  # ramp_and_hold, cycloid
        amp = _num(b.amplitude)
        if amp is None or amp == 0.0 or abs(amp) > signals.MAX_AMPLITUDE_RAD:
            c.add(f"{p}.amplitude", b.amplitude, f"0 < |x| <= {signals.MAX_AMPLITUDE_RAD:.3f} rad")
            amp = None
        hold = c.whole(f"{p}.hold_s", b.hold_s, 0.0, 600.0)
        if b.kind == BlockKind.RAMP_AND_HOLD:
            vel = c.rng(
                f"{p}.velocity_rad_s",
                b.velocity_rad_s,
                0.0,
                MAX_PROTOCOL_VELOCITY_RAD_S,
                "rad/s",
                lo_open=True,
            )
            if amp is not None and vel is not None and hold is not None:
                ramp = abs(amp) / vel
                duration = ramp * (2 if b.return_to_start else 1) + hold + 2 * DT_S
        else:
            period = c.whole(f"{p}.period_s", b.period_s, 0.01, 60.0)
            if amp is not None and period:
                peak_v = 2.0 * abs(amp) / period
                if peak_v > MAX_PROTOCOL_VELOCITY_RAD_S:
                    c.add(
                        f"{p}.period_s",
                        b.period_s,
                        f">= {2.0 * abs(amp) / MAX_PROTOCOL_VELOCITY_RAD_S:.3f} s (peak "
                        f"velocity 2 h / T <= {MAX_PROTOCOL_VELOCITY_RAD_S:g} rad/s)",
                    )
                if hold is not None:
                    duration = period * (2 if b.return_to_start else 1) + hold + 2 * DT_S
        if amp is not None and pose is not None:
            for j in joints:
                target = pose[j - 1] + amp
                if not lo[j - 1] <= target <= hi[j - 1]:
                    c.add(
                        f"{p}.amplitude",
                        b.amplitude,
                        f"start + amplitude inside {lo[j - 1]:.3f}..{hi[j - 1]:.3f} rad on "
                        f"q{j} (patient ROM inside the soft walls)",
                        f"q{j} would reach {target:.3f} rad, outside the patient's range "
                        f"{lo[j - 1]:.3f}..{hi[j - 1]:.3f} rad (soft walls included)",
                    )
    return (duration + rest_after) * reps


def _check_fades(c: _Checker, p: str, b: Block, duration: float) -> None:
    fi = c.rng(f"{p}.fade_in_s", b.fade_in_s, 0.0, 600.0, "s")
    fo = c.rng(f"{p}.fade_out_s", b.fade_out_s, 0.0, 600.0, "s")
    if fi is not None and fo is not None and duration and fi + fo > duration:
        c.add(f"{p}.fade_in_s", b.fade_in_s, f"fade_in_s + fade_out_s <= {duration:g} s")


# ------------------------------------------------------------------------------ compiling
def _block_segment(
    b: Block, pose: np.ndarray, mode: Mode, seed: int, rep: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ref_q, ref_qd, ref_tau) of one repetition of one block, without its rest."""
    dt = DT_S
    joints = [j - 1 for j in b.joints]
    if b.kind in _DURATION_ONLY_KINDS:
        n = round(b.duration_s / dt)
        q = np.tile(pose, (n, 1))
        return q, np.zeros((n, N_JOINTS)), np.zeros((n, N_JOINTS))
    if b.kind in (BlockKind.TORQUE_PRBS, BlockKind.TORQUE_MULTISINE):
        if b.kind == BlockKind.TORQUE_PRBS:
            base = signals.prbs(
                b.prbs_bits, b.amplitude, bit_period_s=b.bit_period_s, periods=b.periods
            )
            n = base.size
            period_n = round((2**b.prbs_bits - 1) * b.bit_period_s / dt)
            cols = [np.roll(base, k * period_n // max(len(joints), 1)) for k in range(len(joints))]
        else:
            n = round(b.period_s * b.periods / dt)
            cols = []
            for k, j in enumerate(joints):
                if b.phase == "random":
                    sig = signals.multisine(
                        b.f_min_hz,
                        b.f_max_hz,
                        b.period_s,
                        peak=b.amplitude,
                        phase="random",
                        seed=seed + 1000 * rep + j,
                        periods=b.periods,
                    )
                else:
                    sig = signals.multisine(
                        b.f_min_hz,
                        b.f_max_hz,
                        b.period_s,
                        peak=b.amplitude,
                        phase="schroeder",
                        periods=b.periods,
                    )
                    sig = np.roll(sig, k * round(b.period_s / dt) // max(len(joints), 1))
                cols.append(sig)
        tau = np.zeros((n, N_JOINTS))
        for k, j in enumerate(joints):
            col = cols[k]
            if b.fade_in_s or b.fade_out_s:
                col = signals.fade(col, b.fade_in_s, b.fade_out_s)
            tau[:, j] = col
        return np.tile(pose, (n, 1)), np.zeros((n, N_JOINTS)), tau
    # position movements, relative to the pose
    if b.kind == BlockKind.RAMP_AND_HOLD:
        pos, vel = signals.ramp_and_hold(
            b.amplitude, b.velocity_rad_s, b.hold_s, return_to_start=b.return_to_start
        )
    else:
        up_p, up_v = signals.cycloid(b.amplitude, b.period_s)
        hold_n = round(b.hold_s / dt)
        parts_p = [up_p, np.full(hold_n, b.amplitude)]
        parts_v = [up_v, np.zeros(hold_n)]
        if b.return_to_start:
            dn_p, dn_v = signals.cycloid(-b.amplitude, b.period_s)
            parts_p.append(b.amplitude + dn_p)
            parts_v.append(dn_v)
        pos, vel = np.concatenate(parts_p), np.concatenate(parts_v)
    n = pos.size
    q = np.tile(pose, (n, 1))
    qd = np.zeros((n, N_JOINTS))
    for j in joints:
        q[:, j] += pos
        qd[:, j] = vel
    return q, qd, np.zeros((n, N_JOINTS))


def _transfer(start: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A synchronous cycloid from ``start`` to ``target`` at <= TRANSFER_VELOCITY_RAD_S."""
    delta = target - start
    span = float(np.max(np.abs(delta)))
    if span < 1e-4:
        return np.empty((0, N_JOINTS)), np.empty((0, N_JOINTS))
    period = max(1.0, math.ceil(2.0 * span / TRANSFER_VELOCITY_RAD_S / DT_S) * DT_S)
    unit_p, unit_v = signals.cycloid(1.0, round(period / DT_S) * DT_S)
    return start + np.outer(unit_p, delta), np.outer(unit_v, delta)


def compile_protocol(
    protocol: Protocol,
    limits: SafetyLimits | None = None,
    *,
    current_pose_rad: np.ndarray | None = None,
) -> CompiledProgram:
    """Compile a protocol into the program the controller plays (raises :class:`ProtocolError`).

    ``current_pose_rad``: where the arm is now. A position program starts there and moves
    smoothly (cycloid, <= 0.5 rad/s) to the protocol's start pose; without it the program
    starts at the start pose. Torque programs do not move the reference.
    """
    problems = validate(protocol, limits)
    if problems:
        raise ProtocolError(problems)
    mode = protocol_mode(protocol)
    pose = np.asarray(protocol.start_pose_rad, dtype=float)
    items = [(i, r) for i, b in enumerate(protocol.blocks) for r in range(b.repetitions)]
    if protocol.randomize_order:
        rng = np.random.default_rng(protocol.seed)
        items = [items[k] for k in rng.permutation(len(items))]
    qs: list[np.ndarray] = []
    qds: list[np.ndarray] = []
    taus: list[np.ndarray] = []
    zeros = np.zeros((0, N_JOINTS))
    if mode == Mode.POSITION and current_pose_rad is not None:
        tq, tqd = _transfer(np.asarray(current_pose_rad, dtype=float), pose)
        qs.append(tq)
        qds.append(tqd)
        taus.append(np.zeros_like(tq))
    lead = round(LEAD_S / DT_S)
    qs.append(np.tile(pose, (lead, 1)))
    qds.append(np.zeros((lead, N_JOINTS)))
    taus.append(np.zeros((lead, N_JOINTS)))
    events: list[Event] = []
    t = sum(a.shape[0] for a in qs)
    for block_index, rep in items:
        b = protocol.blocks[block_index]
        q, qd, tau = _block_segment(b, pose, mode, protocol.seed, rep)
        events.append(
            Event(
                t * DT_S,
                q.shape[0] * DT_S,
                block_index,
                rep,
                b.kind,
                b.label or f"{b.kind} {block_index + 1}.{rep + 1}",
            )
        )
        qs.append(q)
        qds.append(qd)
        taus.append(tau)
        t += q.shape[0]
        rest_n = round(b.rest_after_s / DT_S)
        if rest_n:
            qs.append(np.tile(pose, (rest_n, 1)))
            qds.append(np.zeros((rest_n, N_JOINTS)))
            taus.append(np.zeros((rest_n, N_JOINTS)))
            t += rest_n
    tail = round(TAIL_S / DT_S)
    qs.append(np.tile(pose, (tail, 1)))
    qds.append(np.zeros((tail, N_JOINTS)))
    taus.append(np.zeros((tail, N_JOINTS)))
    ref_q = np.concatenate(qs or [zeros])
    if ref_q.shape[0] > round(MAX_PROGRAM_S / DT_S):
        # validate() cannot know the transfer move from the current pose; it may tip it over
        raise ProtocolError(
            [
                Problem(
                    "start_pose_rad",
                    list(protocol.start_pose_rad),
                    f"a program of <= {MAX_PROGRAM_S:g} s including the move from the arm's "
                    "current pose",
                    f"with the move from the arm's current pose the program lasts "
                    f"{ref_q.shape[0] * DT_S:.1f} s; the program buffer holds "
                    f"{MAX_PROGRAM_S:g} s (shorten the protocol or move the arm nearer its "
                    "start pose)",
                )
            ]
        )
    ref_q = np.clip(ref_q, ROM_MIN_RAD, ROM_MAX_RAD)
    return CompiledProgram(
        mode, ref_q, np.concatenate(qds), np.concatenate(taus), events, items, protocol.seed
    )
