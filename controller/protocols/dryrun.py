"""Dry-run: play a compiled program on the simulated LIMPACT with the patient's arm and limits.

The offline runner plays the program through the same station (controller, safety layer,
playback) the real-time process uses, on a plant that carries the patient's arm model (from
body mass and segment lengths, :func:`controller.anthropometry.patient_arm`) at the fitted
segment lengths, under the patient's safety limits. The report gives, per joint, the predicted
peak torque, velocity and power and how much of the patient's range of motion is used, and
whether and where the safety layer would trip (time, block, fault), so that an operator sees it
before the patient does. With the fit's spring position r1 the plant carries the weight-support
linkage of Section II-B (:mod:`controller.sim.support`); the report gives its force and the
vertical load left on the patient's shoulder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.control.model import ArmLoad
from controller.control.safety import SafetyLimits
from controller.device import DT_S, JOINT_NAMES, N_JOINTS
from controller.protocols.protocol import CompiledProgram
from controller.sim.runner import build_simulation

__all__ = ["DryRunReport", "JointPrediction", "dry_run"]


@dataclass(frozen=True)
class JointPrediction:
    """What one joint is predicted to do during the program."""

    joint: str
    peak_torque_nm: float
    torque_limit_nm: float
    peak_velocity_rad_s: float
    peak_power_w: float
    min_angle_rad: float
    max_angle_rad: float
    rom_use_pct: float  # of the patient's range of motion, (max - min) / (rom_max - rom_min)
    closest_to_limit_rad: float  # smallest distance to a patient ROM limit


@dataclass
class DryRunReport:
    """The outcome of a dry-run."""

    completed: bool
    duration_s: float
    simulated_s: float
    wall_time_s: float
    joints: list[JointPrediction]
    trip: dict[str, Any] | None = None
    peak_power_limit_w: float = 0.0
    warnings: list[str] = field(default_factory=list)
    support_force_n: float = 0.0  # the linkage's F_g (0: no linkage)
    shoulder_load_n: float = 0.0  # static vertical force on the patient's shoulder

    def as_dict(self) -> dict[str, Any]:
        return {
            "completed": self.completed,
            "duration_s": self.duration_s,
            "simulated_s": self.simulated_s,
            "wall_time_s": self.wall_time_s,
            "trip": self.trip,
            "power_limit_w": self.peak_power_limit_w,
            "warnings": list(self.warnings),
            "support_force_n": self.support_force_n,
            "shoulder_load_n": self.shoulder_load_n,
            "joints": [j.__dict__.copy() for j in self.joints],
        }


def dry_run(
    program: CompiledProgram,
    *,
    upper_arm_m: float = 0.30,
    forearm_m: float = 0.22,
    load: ArmLoad | None = None,
    limits: SafetyLimits | None = None,
    start_pose_rad: np.ndarray | None = None,
    seed: int = 0,
    support_r1_m: float | None = None,
) -> DryRunReport:
    """Play ``program`` in the offline simulator and report what would happen.

    ``start_pose_rad``: where the arm is when the program starts (default: the program's first
    reference angle, which for a position program is the pose it starts from).
    ``support_r1_m``: the fit's spring position of the weight-support linkage, m (None: none).
    """
    lim = limits or SafetyLimits()
    q0 = np.asarray(
        program.ref_angle_rad[0] if start_pose_rad is None else start_pose_rad, dtype=float
    )
    t0 = time.perf_counter()
    sim = build_simulation(
        upper_arm_m=upper_arm_m,
        forearm_m=forearm_m,
        load=load,
        q0_rad=q0,
        limits=lim,
        seed=seed,
        support_r1_m=support_r1_m,
    )
    support = sim.backend.support
    log = sim.run_program(
        program.ref_angle_rad, program.ref_velocity_rad_s, program.ref_torque_nm, mode=program.mode
    )
    wall = time.perf_counter() - t0
    station = sim.station
    q = log.q_rad
    qd = log.qd_rad_s
    tau = log.tau_meas_nm
    power = np.abs(tau * qd)
    rom_lo = np.asarray(lim.rom_min_rad)
    rom_hi = np.asarray(lim.rom_max_rad)
    joints = []
    for j in range(N_JOINTS):
        lo_q, hi_q = float(q[:, j].min()), float(q[:, j].max())
        joints.append(
            JointPrediction(
                joint=JOINT_NAMES[j],
                peak_torque_nm=float(np.abs(tau[:, j]).max()),
                torque_limit_nm=float(lim.torque_limit_nm[j]),
                peak_velocity_rad_s=float(np.abs(qd[:, j]).max()),
                peak_power_w=float(power[:, j].max()),
                min_angle_rad=lo_q,
                max_angle_rad=hi_q,
                rom_use_pct=100.0 * (hi_q - lo_q) / float(rom_hi[j] - rom_lo[j]),
                closest_to_limit_rad=float(min(lo_q - rom_lo[j], rom_hi[j] - hi_q)),
            )
        )
    trip = None
    tripped = station.tripped
    if tripped:
        first = station.safety.first_fault
        # The program started one tick before the first logged sample was played.
        index = int(log.ticks[-1] - log.ticks[0])
        ev = program.event_at(index)
        trip = {
            "time_s": index * DT_S,
            "sample": index,
            "fault": first.fault.name if first is not None else "UNKNOWN",
            "description": station.describe_faults(),
            "block_index": ev.block_index if ev else None,
            "repetition": ev.repetition if ev else None,
            "block": ev.label if ev else None,
        }
    warnings = []
    for jp in joints:
        if not tripped and jp.peak_torque_nm > 0.8 * jp.torque_limit_nm:
            warnings.append(
                f"{jp.joint}: peak torque {jp.peak_torque_nm:.1f} N m is within 20 % "
                f"of its limit {jp.torque_limit_nm:.1f} N m"
            )
    return DryRunReport(
        completed=not tripped and log.ticks.size >= program.n_samples,
        duration_s=program.duration_s,
        simulated_s=log.ticks.size * DT_S,
        wall_time_s=wall,
        joints=joints,
        trip=trip,
        peak_power_limit_w=float(lim.power_limit_w),
        warnings=warnings,
        support_force_n=0.0 if support is None else support.force_n,
        shoulder_load_n=sim.backend.shoulder_load_n,
    )
