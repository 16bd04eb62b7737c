"""The built-in protocol library: documented perturbation protocols, ready to validate and play.

Each entry is an ordinary :class:`~controller.protocols.protocol.Protocol` (SI units) whose
``description`` says what it is for, what its parameters are and where they come from (Otten
et al. 2015, section, figure or table), and which numbers are our own choices. Every entry
validates against the device limits and against the default patient limits
(:class:`~controller.control.safety.SafetyLimits` defaults: 20 N m per joint, the device range of
motion), lasts well under the 300 s program buffer, and dry-runs on the default simulated arm
without a safety trip (tests/controller/protocols/test_library.py checks all of this;
docs/protocols.md
lists the library).

* ``torque-bandwidth-prbs`` - a 5 N m torque PRBS on each joint in turn (Section V-A,
  Table III);
* ``tracking-cycloids`` - slow and fast cycloids on each joint in turn (Table IV ramp periods,
  Table V metrics);
* ``elbow-stretch-series`` - elbow ramp-and-hold stretches at 1, 2.5 and 5 rad/s in a seeded
  random order (Sections I and VI: reflex studies need 5 rad/s and up);
* ``multisine-0.2-20hz`` - a 0.2-20 Hz random-phase torque multisine on all four joints at once
  (Sections I and II-A: reflex identification needs perturbations up to 20 Hz).

:func:`builtin_protocols` builds them afresh on every call; :func:`builtin_protocol` returns
one by name. To adapt one to a patient, copy it with :func:`dataclasses.replace` and validate
the copy against the patient's limits.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.device import TRACKING_PERIODS_S
from controller.protocols.protocol import Block, Protocol

__all__ = [
    "BUILTIN_NAMES",
    "ELBOW_STRETCH_AMPLITUDE_RAD",
    "ELBOW_STRETCH_SEED",
    "ELBOW_STRETCH_START_POSE_RAD",
    "ELBOW_STRETCH_VELOCITIES_RAD_S",
    "MULTISINE_BAND_HZ",
    "MULTISINE_PEAK_NM",
    "MULTISINE_PERIOD_S",
    "PRBS_AMPLITUDE_NM",
    "TORQUE_START_POSE_RAD",
    "TRACKING_AMPLITUDES_RAD",
    "TRACKING_START_POSE_RAD",
    "builtin_protocol",
    "builtin_protocols",
]

#: Start pose of the torque protocols (q1-q4, rad). A torque program never moves the reference,
#: so this is only where a dry-run puts the arm. Choice: shoulder 5 deg abducted and flexed
#: (low shoulder gravity torque, which adds to the perturbation) and the elbow at 69 deg, the
#: middle of its range, so that the free arm's low-frequency excursions have room both ways.
TORQUE_START_POSE_RAD = (0.087, 0.087, 0.0, 1.2)

#: PRBS level on a patient, N m (choice; one of the levels of Table III).
PRBS_AMPLITUDE_NM = 5.0
PRBS_BITS = 12
PRBS_BIT_PERIOD_S = 0.001
PRBS_PERIODS = 6
PRBS_FADE_S = 0.5
PRBS_REST_S = 3.0

#: Multisine band (Hz), per-joint peak (N m, choice tuned on the dry-run), period and periods.
MULTISINE_BAND_HZ = (0.2, 20.0)
MULTISINE_PEAK_NM = 3.0
MULTISINE_PERIOD_S = 5.0
MULTISINE_PERIODS = 6
MULTISINE_FADE_S = 1.0
#: Seed of the multisine phases (joint j of repetition r uses seed + 1000 r + j, j = 0 for q1).
MULTISINE_SEED = 20

#: Cycloid tracking: start pose and amplitudes, rad (choices, see the protocol's description);
#: the ramp periods are Table IV's (:data:`controller.device.TRACKING_PERIODS_S`).
TRACKING_START_POSE_RAD = (0.0, 0.0, float(np.deg2rad(-30.0)), float(np.deg2rad(60.0)))
TRACKING_AMPLITUDES_RAD = tuple(float(a) for a in np.deg2rad([20.0, 20.0, 60.0, 30.0]))
TRACKING_HOLD_S = 2.0
TRACKING_REST_S = 1.0

#: Elbow stretch: from 90 deg elbow flexion, extend by 0.35 rad (20 deg): stretches the flexors.
ELBOW_STRETCH_START_POSE_RAD = (0.087, 0.087, 0.0, 1.57)
ELBOW_STRETCH_AMPLITUDE_RAD = -0.35
ELBOW_STRETCH_VELOCITIES_RAD_S = (1.0, 2.5, 5.0)
ELBOW_STRETCH_REPETITIONS = 5
ELBOW_STRETCH_HOLD_S = 2.0
ELBOW_STRETCH_REST_S = 2.5
#: Seed of the stretch order; kept in the protocol and in every program compiled from it.
ELBOW_STRETCH_SEED = 2015


def _deg(values: tuple[float, ...]) -> str:
    return ", ".join(f"{v:.0f}" for v in np.rad2deg(values))


def _torque_bandwidth_prbs() -> Protocol:
    blocks = tuple(
        Block(
            "torque_prbs",
            joints=(j,),
            amplitude=PRBS_AMPLITUDE_NM,
            prbs_bits=PRBS_BITS,
            bit_period_s=PRBS_BIT_PERIOD_S,
            periods=PRBS_PERIODS,
            fade_in_s=PRBS_FADE_S,
            fade_out_s=PRBS_FADE_S,
            rest_after_s=PRBS_REST_S,
            label=f"PRBS {PRBS_AMPLITUDE_NM:g} N m q{j}",
        )
        for j in (1, 2, 3, 4)
    )
    period_s = (2**PRBS_BITS - 1) * PRBS_BIT_PERIOD_S
    description = (
        "Torque-bandwidth identification (Otten et al. 2015, Section V-A, Fig. 12, Table III). "
        f"A {PRBS_BITS}-bit maximum-length PRBS of +/-{PRBS_AMPLITUDE_NM:g} N m with "
        f"{PRBS_BIT_PERIOD_S * 1000:g} ms bits ({period_s:.3f} s per period, flat lines from "
        f"{1.0 / period_s:.2f} Hz to 500 Hz) is the torque reference of q1, q2, q3 and q4 in "
        f"turn, the other joints at zero torque. {PRBS_PERIODS} whole periods per joint: the "
        f"first carries a {PRBS_FADE_S:g} s fade-in and the start-up transient, the last a "
        f"{PRBS_FADE_S:g} s fade-out, which leaves four steady periods to average (the paper "
        "averaged five) for the measured-over-reference torque response, its -3 dB and "
        f"-90 deg bandwidths and the coherence; {PRBS_REST_S:g} s of zero torque (gravity "
        "compensation only) after each joint. Choices and why: the paper swept 1-20 N m on "
        "a motor locked on the bench; on a patient the output is not locked and the "
        "perturbation adds to the gravity torque and the torque loop's overshoot, so one "
        f"modest level is used. {PRBS_AMPLITUDE_NM:g} N m is one of the paper's levels "
        "(Table III: 138 Hz at -3 dB, 74 Hz at -90 deg), so the result compares with the "
        "bench, and it keeps the dry-run's peak spring torque near 15 N m, under the default "
        "20 N m patient limit. 12 bits instead of the paper's 14 (61 mHz): four joints at "
        "14 bits x 5 periods would need 328 s, more than the 300 s program buffer, and the "
        "bandwidths sought (40-140 Hz) lie far above the 0.24 Hz lowest line. The start pose "
        f"({_deg(TORQUE_START_POSE_RAD)} deg) is only where the dry-run puts the arm."
    )
    return Protocol(
        "torque-bandwidth-prbs",
        blocks,
        start_pose_rad=TORQUE_START_POSE_RAD,
        description=description,
    )


def _tracking_cycloids() -> Protocol:
    blocks = [
        Block(
            "cycloid",
            joints=(j + 1,),
            amplitude=TRACKING_AMPLITUDES_RAD[j],
            period_s=TRACKING_PERIODS_S[profile][j],
            hold_s=TRACKING_HOLD_S,
            return_to_start=True,
            rest_after_s=TRACKING_REST_S,
            label=f"{profile} cycloid q{j + 1}",
        )
        for profile in ("slow", "fast")
        for j in range(4)
    ]
    slow = ", ".join(f"{t:g}" for t in TRACKING_PERIODS_S["slow"])
    fast = ", ".join(f"{t:g}" for t in TRACKING_PERIODS_S["fast"])
    peak_v = max(
        2.0 * abs(a) / t
        for a, t in zip(TRACKING_AMPLITUDES_RAD, TRACKING_PERIODS_S["fast"], strict=True)
    )
    description = (
        "Position-tracking check (Otten et al. 2015, Sections V-B/C, Figs. 13-14, Table V). "
        "Each joint in turn, q1 to q4, follows a cycloid away from the start pose, holds "
        f"{TRACKING_HOLD_S:g} s and follows a cycloid back; first with the slow, then with "
        f"the fast ramp periods of Table IV (slow {slow} s, fast {fast} s for q1-q4), "
        f"{TRACKING_REST_S:g} s of rest after each movement. Compare the tracking error, "
        "overshoot, settling time and coupling with Table V. The paper gives no amplitudes "
        "(Fig. 14 shows large movements over the working area); ours are a choice: "
        f"{_deg(TRACKING_AMPLITUDES_RAD)} deg (q1-q4) from a start pose of "
        f"{_deg(TRACKING_START_POSE_RAD)} deg, smaller in the shoulder than the "
        "`limpact sim tracking` experiment because the shoulder's gravity torque grows with "
        "abduction and flexion and must stay well under the default 20 N m patient limit "
        "(peak about 14 N m on q1 in the dry-run of the empty device, about 17 N m with a "
        "70 kg subject's arm). The fastest movement (fast q3) peaks at "
        f"{peak_v:.1f} rad/s. The return cycloid is our addition, so that every movement "
        "starts from the same pose."
    )
    return Protocol(
        "tracking-cycloids",
        tuple(blocks),
        start_pose_rad=TRACKING_START_POSE_RAD,
        description=description,
    )


def _elbow_stretch_series() -> Protocol:
    blocks = tuple(
        Block(
            "ramp_and_hold",
            joints=(4,),
            amplitude=ELBOW_STRETCH_AMPLITUDE_RAD,
            velocity_rad_s=v,
            hold_s=ELBOW_STRETCH_HOLD_S,
            return_to_start=True,
            repetitions=ELBOW_STRETCH_REPETITIONS,
            rest_after_s=ELBOW_STRETCH_REST_S,
            label=f"elbow stretch {v:g} rad/s",
        )
        for v in ELBOW_STRETCH_VELOCITIES_RAD_S
    )
    velocities = ", ".join(f"{v:g}" for v in ELBOW_STRETCH_VELOCITIES_RAD_S)
    description = (
        "Elbow stretch-reflex series: velocity perturbations of the elbow (Otten et al. 2015, "
        "Section I: reflex identification needs perturbation speeds of 5 rad/s and up; "
        "Section VI: McPherson et al. perturbed the elbow at up to 4.7 rad/s, and the LIMPACT "
        "reached 6.5 rad/s). From 90 deg of elbow flexion, shoulder 5 deg abducted and "
        f"flexed ({_deg(ELBOW_STRETCH_START_POSE_RAD)} deg), q4 is extended by "
        f"{abs(ELBOW_STRETCH_AMPLITUDE_RAD):g} rad (20 deg) at constant velocity, which "
        f"stretches the elbow flexors, held there {ELBOW_STRETCH_HOLD_S:g} s and returned at "
        f"the same velocity; {velocities} rad/s, {ELBOW_STRETCH_REPETITIONS} repetitions "
        f"each, {ELBOW_STRETCH_REST_S:g} s of rest after each. The repetitions are played in "
        f"a random order drawn from the protocol's seed ({ELBOW_STRETCH_SEED}); the compiled "
        "program keeps the seed and the order, so the order is known afterwards while the "
        "subject cannot anticipate the velocity. Choices: amplitude, hold, repetitions and "
        "rest follow common stretch-reflex practice (several repetitions per velocity in "
        "random order, 2 s holds, rest between trials); the velocities span slow stretches "
        "to the 5 rad/s the paper asks for. Validation accepts up to 10 rad/s, so a faster "
        "copy is possible (dry-run it first). The low shoulder keeps its gravity torque, and "
        "the reaction to the elbow's acceleration, under the default 20 N m limit."
    )
    return Protocol(
        "elbow-stretch-series",
        blocks,
        start_pose_rad=ELBOW_STRETCH_START_POSE_RAD,
        randomize_order=True,
        seed=ELBOW_STRETCH_SEED,
        description=description,
    )


def _multisine() -> Protocol:
    f_lo, f_hi = MULTISINE_BAND_HZ
    block = Block(
        "torque_multisine",
        joints=(1, 2, 3, 4),
        amplitude=MULTISINE_PEAK_NM,
        f_min_hz=f_lo,
        f_max_hz=f_hi,
        period_s=MULTISINE_PERIOD_S,
        phase="random",
        periods=MULTISINE_PERIODS,
        fade_in_s=MULTISINE_FADE_S,
        fade_out_s=MULTISINE_FADE_S,
        rest_after_s=2.0,
        label=f"multisine {f_lo:g}-{f_hi:g} Hz q1-q4",
    )
    n_lines = round((f_hi - f_lo) * MULTISINE_PERIOD_S) + 1
    description = (
        "Multijoint torque perturbation for identifying intrinsic and reflexive arm dynamics "
        "(Otten et al. 2015, Sections I and II-A: reflex identification needs perturbations "
        "with frequency content up to 20 Hz; Section VI: the 43-102 Hz torque bandwidth "
        f"allows it). A flat-spectrum multisine on the {n_lines} lines from {f_lo:g} to "
        f"{f_hi:g} Hz ({1.0 / MULTISINE_PERIOD_S:g} Hz apart, period {MULTISINE_PERIOD_S:g} s) "
        "with random phases is the torque reference of all four joints at once, each joint "
        f"with its own phases (from the protocol seed {MULTISINE_SEED} and the joint), so the "
        "joints' excitations are uncorrelated and their responses can be told apart. "
        f"{MULTISINE_PERIODS} whole periods: the first carries a {MULTISINE_FADE_S:g} s "
        f"fade-in and the transient, the last a {MULTISINE_FADE_S:g} s fade-out; average the "
        "four in between (whole periods, no window needed). Choices: the lowest line "
        f"{f_lo:g} Hz and the {MULTISINE_PERIOD_S:g} s period (the paper names only the 20 Hz "
        f"upper edge), and the {MULTISINE_PEAK_NM:g} N m peak per joint, which keeps the "
        "free arm's low-frequency excursions inside the range of motion and the dry-run's "
        "peak spring torque near 10 N m, well under the default 20 N m patient limit. The "
        f"start pose ({_deg(TORQUE_START_POSE_RAD)} deg) is only where the dry-run puts the "
        "arm."
    )
    return Protocol(
        "multisine-0.2-20hz",
        (block,),
        start_pose_rad=TORQUE_START_POSE_RAD,
        seed=MULTISINE_SEED,
        description=description,
    )


_BUILDERS: dict[str, Callable[[], Protocol]] = {
    "torque-bandwidth-prbs": _torque_bandwidth_prbs,
    "tracking-cycloids": _tracking_cycloids,
    "elbow-stretch-series": _elbow_stretch_series,
    "multisine-0.2-20hz": _multisine,
}
#: The library's names (stable slugs), in the order :func:`builtin_protocols` lists them.
BUILTIN_NAMES = tuple(_BUILDERS)


def builtin_protocols() -> dict[str, Protocol]:
    """Every built-in protocol, keyed by its stable slug name (also the protocol's ``name``)."""
    return {name: build() for name, build in _BUILDERS.items()}


def builtin_protocol(name: str) -> Protocol:
    """The built-in protocol called ``name`` (one of :data:`BUILTIN_NAMES`).

    Raises ``ValueError`` naming the value and the allowed names if there is none.
    """
    build = _BUILDERS.get(name) if isinstance(name, str) else None
    if build is None:
        raise ValueError(
            f"protocol {name!r} is not a built-in protocol; allowed: {', '.join(BUILTIN_NAMES)}"
        )
    return build()
