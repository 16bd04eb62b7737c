"""Protocols between the wire (deg, deg/s) and the controller (SI), and a session's limits.

* :func:`to_protocol` turns a :class:`~server.schemas.protocol.ProtocolBody` into a
  :class:`controller.protocols.protocol.Protocol` and collects what cannot even be converted (a
  joint
  that does not exist, an amplitude in the wrong unit for its block);
* :func:`check` validates it (:func:`controller.protocols.protocol.validate`) against the device or
a
  patient's limits and reports every problem with the *wire* field path (``blocks.0.
  amplitude_deg``), the value as typed and the allowed range in the wire's units;
* :func:`session_limits` / :func:`session_arm` give a session's safety limits (its fit's
  joint limits) and the patient's arm model for dry-runs and trials.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from controller.anthropometry import ArmLoad, patient_arm
from controller.control.safety import SafetyLimits
from controller.control.tick import Mode
from controller.device import JOINT_NAMES, N_JOINTS, joint_index
from controller.protocols.protocol import (
    POSITION_KINDS,
    Block,
    Problem,
    Protocol,
    protocol_mode,
    validate,
)
from server.schemas.protocol import BlockIn, ProtocolBody, ProtocolProblem

__all__ = [
    "ArmFit",
    "Checked",
    "check",
    "protocol_kind",
    "session_arm",
    "session_limits",
    "to_body",
    "to_protocol",
    "translate",
]

_POSITION_ONLY = set(POSITION_KINDS) - {"rest"}
_ANGLE_KINDS = ("ramp_and_hold", "cycloid")
_NUMBER_RAD = re.compile(r"(?<![A-Za-z_\d.])(-?\d+(?:\.\d+)?(?:e[-+]?\d+)?)")


@dataclass(frozen=True)
class Checked:
    """A converted and validated protocol."""

    protocol: Protocol | None
    problems: list[ProtocolProblem]
    kind: str | None  # torque | position

    @property
    def valid(self) -> bool:
        return self.protocol is not None and not self.problems


def _to_deg_text(text: str) -> str:
    """Rewrite a controller 'allowed' text from rad to deg (every number, and the unit)."""
    if "rad" not in text:
        return text

    def conv(m: re.Match[str]) -> str:
        return f"{math.degrees(float(m.group(1))):.1f}"

    return _NUMBER_RAD.sub(conv, text).replace("rad/s", "deg/s").replace("rad", "deg")


def _block(i: int, b: BlockIn, problems: list[ProtocolProblem]) -> Block:
    p = f"blocks.{i}"
    joints: list[int] = []
    for k, j in enumerate(b.joints):
        try:
            joints.append(joint_index(j) + 1)
        except ValueError:
            problems.append(
                ProtocolProblem(
                    field=f"{p}.joints.{k}",
                    value=j,
                    allowed="q1, q2, q3 or q4 (or 1-4)",
                    message=f"joint {j!r} is unknown; allowed: q1, q2, q3, q4 (or 1-4)",
                )
            )
    amplitude = 0.0
    if b.kind in _ANGLE_KINDS:
        if b.amplitude_nm is not None:
            problems.append(
                ProtocolProblem(
                    field=f"{p}.amplitude_nm",
                    value=b.amplitude_nm,
                    allowed="amplitude_deg for a position block",
                    message=f"a {b.kind} block moves the arm: give amplitude_deg, not amplitude_nm",
                )
            )
        if b.amplitude_deg is None:
            problems.append(
                ProtocolProblem(
                    field=f"{p}.amplitude_deg",
                    value=None,
                    allowed="a number of degrees",
                    message="missing",
                )
            )
        else:
            amplitude = math.radians(b.amplitude_deg)
    elif b.kind in ("torque_prbs", "torque_multisine"):
        if b.amplitude_deg is not None:
            problems.append(
                ProtocolProblem(
                    field=f"{p}.amplitude_deg",
                    value=b.amplitude_deg,
                    allowed="amplitude_nm for a torque block",
                    message=f"a {b.kind} block applies torque: give amplitude_nm, "
                    "not amplitude_deg",
                )
            )
        if b.amplitude_nm is None:
            problems.append(
                ProtocolProblem(
                    field=f"{p}.amplitude_nm",
                    value=None,
                    allowed="a torque in N m",
                    message="missing",
                )
            )
        else:
            amplitude = float(b.amplitude_nm)
    velocity = 1.0
    if b.velocity_deg_s is not None:
        velocity = math.radians(b.velocity_deg_s)
    elif b.kind == "ramp_and_hold":
        problems.append(
            ProtocolProblem(
                field=f"{p}.velocity_deg_s",
                value=None,
                allowed="a velocity in deg/s",
                message="missing",
            )
        )
    return Block(
        kind=b.kind,
        joints=tuple(joints),
        amplitude=amplitude,
        duration_s=b.duration_s,
        prbs_bits=b.prbs_bits,
        bit_period_s=b.bit_period_s,
        periods=b.periods,
        f_min_hz=b.f_min_hz,
        f_max_hz=b.f_max_hz,
        period_s=b.period_s,
        phase=b.phase,
        velocity_rad_s=velocity,
        hold_s=b.hold_s,
        return_to_start=b.return_to_start,
        repetitions=b.repetitions,
        fade_in_s=b.fade_in_s,
        fade_out_s=b.fade_out_s,
        rest_after_s=b.rest_after_s,
        label=b.label,
    )


def to_protocol(body: ProtocolBody) -> tuple[Protocol, list[ProtocolProblem]]:
    """The controller's protocol, and what could not be converted."""
    problems: list[ProtocolProblem] = []
    blocks = tuple(_block(i, b, problems) for i, b in enumerate(body.blocks))
    pose = tuple(math.radians(x) for x in body.start_pose_deg)
    protocol = Protocol(
        name=body.name,
        blocks=blocks,
        start_pose_rad=pose,  # type: ignore[arg-type]  # 4 values (schema)
        randomize_order=body.randomize_order,
        seed=body.seed,
        description=body.description,
    )
    return protocol, problems


def _wire_path(path: str, body: ProtocolBody) -> tuple[str, Any, bool]:
    """The wire path of a controller problem path, its typed value, and whether it is an angle."""
    m = re.fullmatch(r"blocks\[(\d+)\]\.(\w+)(?:\[(\d+)\])?", path)
    if m:
        i, name, k = int(m.group(1)), m.group(2), m.group(3)
        b = body.blocks[i] if i < len(body.blocks) else None
        if b is not None and name == "amplitude":
            angle = b.kind in _ANGLE_KINDS
            wire = "amplitude_deg" if angle else "amplitude_nm"
            return f"blocks.{i}.{wire}", getattr(b, wire), angle
        if b is not None and name == "velocity_rad_s":
            return f"blocks.{i}.velocity_deg_s", b.velocity_deg_s, True
        if b is not None and name == "joints" and k is not None:
            return f"blocks.{i}.joints.{k}", b.joints[int(k)], False
        value = getattr(b, name, None) if b is not None else None
        return f"blocks.{i}.{name}" + (f".{k}" if k else ""), value, False
    m = re.fullmatch(r"start_pose_rad\[(\d+)\]", path)
    if m:
        j = int(m.group(1))
        return f"start_pose_deg.{j}", body.start_pose_deg[j], True
    if path == "start_pose_rad":
        return "start_pose_deg", body.start_pose_deg, True
    return path, None, False


def _translate(problem: Problem, body: ProtocolBody) -> ProtocolProblem:
    field, typed, angle = _wire_path(problem.path, body)
    value = typed if typed is not None or field != problem.path else problem.value
    if angle:
        msg = problem.message
        if "rad" in msg:
            msg = f"{value!r} is not allowed; allowed {_to_deg_text(problem.allowed)}"
        return ProtocolProblem(
            field=field, value=value, allowed=_to_deg_text(problem.allowed), message=msg
        )
    return ProtocolProblem(
        field=field, value=value, allowed=problem.allowed, message=problem.message
    )


def translate(problems: list[Problem], body: ProtocolBody) -> list[ProtocolProblem]:
    """Controller problems (SI paths and units) in wire terms."""
    return [_translate(p, body) for p in problems]


def protocol_kind(protocol: Protocol) -> str:
    """'torque' or 'position' (a protocol of rests only is a torque protocol)."""
    return "position" if protocol_mode(protocol) == Mode.POSITION else "torque"


def check(body: ProtocolBody, limits: SafetyLimits | None = None) -> Checked:
    """Convert and validate ``body``; every problem in wire terms (see the module doc)."""
    protocol, problems = to_protocol(body)
    problems = list(problems)
    kinds = {b.kind for b in body.blocks}
    kind = "position" if kinds & _POSITION_ONLY else "torque"
    seen = {p.field for p in problems}
    for prob in validate(protocol, limits):
        wp = _translate(prob, body)
        if wp.field not in seen:  # conversion problems first; no field twice
            problems.append(wp)
            seen.add(wp.field)
    if problems:
        return Checked(None, problems, kind)
    return Checked(protocol, [], protocol_kind(protocol))


def session_limits(fit_result: dict[str, Any] | None) -> SafetyLimits:
    """The safety limits of a session: the device's defaults narrowed to the fit's joint limits
    (the patient's passive range, or the device's, minus the fit's margin)."""
    if not fit_result or "joint_limits_rad" not in fit_result:
        return SafetyLimits()
    rom = fit_result["joint_limits_rad"]
    if len(rom) != N_JOINTS:
        return SafetyLimits()
    return SafetyLimits(
        rom_min_rad=tuple(float(r[0]) for r in rom),
        rom_max_rad=tuple(float(r[1]) for r in rom),
    )


@dataclass(frozen=True)
class ArmFit:
    """The patient's arm as fitted: segment lengths and the arm's masses."""

    upper_arm_m: float
    forearm_m: float
    load: ArmLoad


def session_arm(fit_inputs: dict[str, Any], fit_result: dict[str, Any]) -> ArmFit:
    """The patient's arm at the fitted lengths (Winter's table from body mass and lengths)."""
    upper = float(fit_result["upper_arm_setting_m"])
    fore = float(fit_result["forearm_setting_m"])
    load = patient_arm(float(fit_inputs["body_mass_kg"]), upper, fore)
    return ArmFit(upper, fore, load)


def to_body(protocol: Protocol) -> dict[str, Any]:
    """The wire form of a controller protocol (for the built-in library)."""
    blocks = []
    for b in protocol.blocks:
        d: dict[str, Any] = {
            "kind": b.kind,
            "joints": [JOINT_NAMES[j - 1] for j in b.joints],
            "duration_s": b.duration_s,
            "prbs_bits": b.prbs_bits,
            "bit_period_s": b.bit_period_s,
            "periods": b.periods,
            "f_min_hz": b.f_min_hz,
            "f_max_hz": b.f_max_hz,
            "period_s": b.period_s,
            "phase": b.phase,
            "hold_s": b.hold_s,
            "return_to_start": b.return_to_start,
            "repetitions": b.repetitions,
            "fade_in_s": b.fade_in_s,
            "fade_out_s": b.fade_out_s,
            "rest_after_s": b.rest_after_s,
            "label": b.label,
        }
        if b.kind in _ANGLE_KINDS:
            d["amplitude_deg"] = round(math.degrees(b.amplitude), 6)
        elif b.kind in ("torque_prbs", "torque_multisine"):
            d["amplitude_nm"] = b.amplitude
        if b.kind == "ramp_and_hold":
            d["velocity_deg_s"] = round(math.degrees(b.velocity_rad_s), 6)
        blocks.append(d)
    return {
        "name": protocol.name,
        "description": protocol.description,
        "blocks": blocks,
        "start_pose_deg": [round(math.degrees(x), 6) for x in protocol.start_pose_rad],
        "randomize_order": protocol.randomize_order,
        "seed": protocol.seed,
    }
