"""How long a dry-run of a 60 s protocol takes (issue 5 target: <= 5 s).

A 60 s torque protocol (elbow and shoulder PRBS with rests) and a 60 s position protocol (elbow
ramp-and-hold stretches at 5 rad/s) are compiled and dry-run on a 75 kg patient's arm model
under patient limits of 30 N m per joint (the default 20 N m is below this arm's shoulder
gravity torque in the start pose). Prints the wall time of each, the simulated time, and the
ratio; repeats ``--repeat`` times and reports the median.

Usage: python benchmarks/bench_dryrun.py [--repeat 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import warnings
from typing import Any

import numpy as np

from controller.anthropometry import patient_arm
from controller.control.safety import SafetyLimits
from controller.protocols.dryrun import dry_run
from controller.protocols.protocol import Block, Protocol, compile_protocol

POSE = (0.35, 0.35, 0.0, 1.2)
LIMITS = SafetyLimits(torque_limit_nm=(30.0, 30.0, 30.0, 30.0))


def _padded(name: str, blocks: tuple[Block, ...], *, randomize: bool = False) -> Protocol:
    """The protocol with a final rest that makes it last exactly 60 s."""
    draft = compile_protocol(
        Protocol(name, blocks, start_pose_rad=POSE, randomize_order=randomize, seed=1)
    )
    pad = round(60.0 - draft.duration_s, 3)
    return Protocol(
        name,
        (*blocks, Block("rest", duration_s=pad)),
        start_pose_rad=POSE,
        randomize_order=randomize,
        seed=1,
    )


def protocols() -> dict[str, Protocol]:
    torque = _padded(
        "torque 60 s",
        (
            Block(
                "torque_prbs",
                joints=(4,),
                amplitude=2.0,
                prbs_bits=12,
                periods=3,
                rest_after_s=2.0,
                repetitions=3,
            ),
            Block(
                "torque_prbs",
                joints=(1, 2),
                amplitude=2.0,
                prbs_bits=12,
                periods=2,
                rest_after_s=1.0,
            ),
        ),
    )
    position = _padded(
        "stretch 60 s",
        (
            Block(
                "ramp_and_hold",
                joints=(4,),
                amplitude=0.6,
                velocity_rad_s=5.0,
                hold_s=2.0,
                rest_after_s=2.5,
                repetitions=12,
            ),
        ),
        randomize=True,
    )
    return {"torque": torque, "position": position}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    arm = patient_arm(75.0, 0.30, 0.22)
    out: dict[str, dict[str, Any]] = {}
    for name, proto in protocols().items():
        walls = []
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            prog = compile_protocol(proto, current_pose_rad=np.array(POSE))
            report = dry_run(prog, load=arm, limits=LIMITS)
            walls.append(time.perf_counter() - t0)
        out[name] = {
            "program_s": prog.duration_s,
            "wall_s_median": statistics.median(walls),
            "completed": report.completed,
            "trip": report.trip,
        }
    if args.json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    for name, r in out.items():
        verdict = "met" if r["wall_s_median"] <= 5.0 else "MISSED"
        print(
            f"{name}: {r['program_s']:.1f} s program dry-run in {r['wall_s_median']:.2f} s "
            f"(median of {args.repeat}; target <= 5 s: {verdict}); completed={r['completed']}"
            f" trip={r['trip']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
