"""Fixed facts about the LIMPACT device, in SI units.

Every figure here comes from Otten et al. 2015 (IEEE/ASME Trans. Mechatronics 20(4)) or is a
documented choice where the paper is silent (marked "choice"). Other modules import these names
instead of repeating numbers.

Joint order everywhere (arrays of shape (4,)):
    q1 shoulder abduction (+) / adduction, q2 shoulder flexion (+) / extension,
    q3 shoulder internal (+) / external rotation, q4 elbow flexion (+) / extension.
Zero pose (choice): arm hanging straight down beside the trunk, elbow extended, palm facing the
body.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "DT_S",
    "ENCODER_PULSES_PER_REV",
    "FOREARM_RANGE_M",
    "JOINT_LABELS",
    "JOINT_NAMES",
    "LINKAGE_A_M",
    "LINKAGE_R1_RANGE_M",
    "LINKAGE_R2_M",
    "LINKAGE_SPRING_N_PER_M",
    "MAX_TORQUE_NM",
    "N_JOINTS",
    "RATE_HZ",
    "ROM_MAX_RAD",
    "ROM_MIN_RAD",
    "SPRING_STIFFNESS_NM_PER_RAD",
    "TORQUE_RESOLUTION_NM",
    "TRACKING_PERIODS_S",
    "UPPER_ARM_RANGE_M",
    "joint_index",
]

RATE_HZ = 1000
DT_S = 1.0 / RATE_HZ
N_JOINTS = 4
JOINT_NAMES = ("q1", "q2", "q3", "q4")
JOINT_LABELS = (
    "shoulder abduction",
    "shoulder flexion",
    "shoulder rotation",
    "elbow flexion",
)

# Table I (achieved): ROM sizes 120, 120, 120, 135 deg. Where each range sits is a choice that
# keeps the zero pose (arm down) inside it and favours the working space of Fig. 14.
ROM_MIN_RAD = np.deg2rad(np.array([-10.0, -30.0, -60.0, 0.0]))
ROM_MAX_RAD = np.deg2rad(np.array([110.0, 90.0, 60.0, 135.0]))

# Table I: adjustable segment lengths of the exoskeleton.
UPPER_ARM_RANGE_M = (0.261, 0.338)
FOREARM_RANGE_M = (0.177, 0.261)

# Table II (Section II-B): the weight-support linkage's zero-length spring stiffness k, its
# dimensions a and r2, and the range of the spring position r1 (F_g = k a r1 / r2, 87-184 N).
LINKAGE_SPRING_N_PER_M = 5.47e3
LINKAGE_A_M = 0.085
LINKAGE_R2_M = 0.400
LINKAGE_R1_RANGE_M = (0.075, 0.158)

# Table I / Section II-E: 8 MPa gives 50 Nm; the controlled maximum is 36 Nm.
MAX_TORQUE_NM = 36.0
STALL_TORQUE_AT_8MPA_NM = 50.0
RATED_PRESSURE_PA = 8.0e6
MOTOR_DISPLACEMENT_M3_PER_RAD = STALL_TORQUE_AT_8MPA_NM / RATED_PRESSURE_PA

# Table I: torsion spring 170-180 Nm/rad; each joint gets its own identified value (choice,
# spread over the published range).
SPRING_STIFFNESS_NM_PER_RAD = np.array([172.0, 178.0, 175.0, 170.0])

# Section II-E: AEDA-3300 encoders, 80 000 pulses per revolution. The paper also quotes a torque
# resolution of 2 mNm per pulse, which does not follow from its own figures: one pulse of
# 2 pi / 80 000 rad on a 170-180 N m/rad spring is 13-14 mNm (3.4 mNm with X4 decoding of
# 80 000 lines). The simulator quantises at one of 80 000 pulses per revolution, as stated;
# TORQUE_RESOLUTION_NM is what that gives. The DAQ configuration sets the real decoding.
ENCODER_PULSES_PER_REV = 80_000
ENCODER_RAD_PER_PULSE = 2.0 * math.pi / ENCODER_PULSES_PER_REV
TORQUE_RESOLUTION_NM = float(np.mean(SPRING_STIFFNESS_NM_PER_RAD)) * ENCODER_RAD_PER_PULSE

# Section II-F: passive high and low supply-pressure settings (values are a choice: the low
# setting is used while a subject is strapped in and limits torque to about 21 Nm).
SUPPLY_PRESSURE_HIGH_PA = 8.0e6
SUPPLY_PRESSURE_LOW_PA = 3.5e6

# Section II-C: brace sizes for arm circumferences of about 60/80/100/120 mm.
BRACE_SIZES_MM = (60, 80, 100, 120)

# Section II-D: elbow alignment range and the motor axis offset behind the arm axis.
ELBOW_ALIGNMENT_RANGE_M = 0.070
ELBOW_AXIS_OFFSET_M = 0.013


def joint_index(joint: int | str) -> int:
    """Return the 0-based index of a joint given as 1-4 or as 'q1'..'q4'.

    Raises ``ValueError`` naming the value and what is allowed.
    """
    if isinstance(joint, str):
        name = joint.strip().lower()
        if name in JOINT_NAMES:
            return JOINT_NAMES.index(name)
        if name.isdigit():
            joint = int(name)
        else:
            raise ValueError(f"joint {joint!r} is unknown; allowed: 1-4 or q1-q4")
    if isinstance(joint, bool) or not isinstance(joint, int) or not 1 <= joint <= N_JOINTS:
        raise ValueError(f"joint {joint!r} is unknown; allowed: 1-4 or q1-q4")
    return joint - 1


#: Table IV: ramp periods (s) of the tracking test's cycloids, per joint, slow and fast profile.
TRACKING_PERIODS_S = {"slow": (1.0, 1.0, 1.0, 1.0), "fast": (0.75, 0.5, 0.4, 0.25)}
