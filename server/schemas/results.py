"""A finished trial's results on the wire: its recorded signals, and their analysis.

Everything is SI as recorded (rad, rad/s, N m, Pa, V); the frequency response is in Hz, dB and
degrees (the units of a Bode diagram), the coherence 0..1. Times are seconds from the
recording's first sample; ``program_offset_s`` is where the program's first sample is.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "FrequencyResponsePublic",
    "SignalChannel",
    "TrackingJointPublic",
    "TrialAnalysisPublic",
    "TrialSignals",
]


class SignalChannel(BaseModel):
    """One channel's values (aligned with ``t_s``) and unit; null where not a number."""

    unit: str
    values: list[float | None]


class TrialSignals(BaseModel):
    """Recorded channels in a time window, min/max-decimated when it holds more samples than
    ``max_points``: each bucket gives its minimum and maximum, in the order they occurred, at its
    first and last sample time."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "t_s": [0.0, 0.001, 0.002],
                    "channels": {
                        "tau_meas_q4": {"unit": "N m", "values": [0.01, 0.52, 1.1]},
                        "q_q4": {"unit": "rad", "values": [1.2, 1.200004, 1.200011]},
                    },
                    "decimated": False,
                    "rows_total": 3,
                    "rows_recording": 6200,
                    "duration_s": 6.199,
                    "t0_s": 0.0,
                    "t1_s": 0.002,
                    "program_offset_s": 0.004,
                }
            ]
        }
    )

    t_s: list[float] = Field(description="time of each point, s from the recording's start")
    channels: dict[str, SignalChannel]
    decimated: bool = Field(description="false: every recorded sample of the window is here")
    rows_total: int = Field(description="recorded samples in the window")
    rows_recording: int = Field(description="samples in the whole recording")
    duration_s: float = Field(description="time of the recording's last sample")
    t0_s: float = Field(description="time of the window's first sample")
    t1_s: float = Field(description="time of the window's last sample")
    program_offset_s: float | None = Field(
        description="time of the program's first sample; null if none was recorded"
    )


class FrequencyResponsePublic(BaseModel):
    """The estimated torque frequency response of one joint in one block (Fig. 12)."""

    joint: str
    block_index: int
    label: str
    signal: str = Field(description="the block kind: torque_prbs or torque_multisine")
    amplitude_nm: float
    input_channel: str
    output_channel: str
    method: Literal["periodic", "welch"] = Field(
        description="periodic: one segment per whole period, averaged; welch: Hann segments"
    )
    segments: int = Field(description="segments (periods) averaged")
    lines: int = Field(description="excited frequency lines before the logarithmic smoothing")
    band_hz: list[float] = Field(description="lowest and highest excited line, Hz")
    freqs_hz: list[float]
    gain_db: list[float]
    phase_deg: list[float]
    coherence: list[float]
    bandwidth_3db_hz: float | None = Field(description="null: the gain never falls 3 dB")
    bandwidth_90deg_hz: float | None = Field(description="null: the phase never reaches -90 deg")
    low_frequency_gain_db: float = Field(
        description="mean gain of the lowest excited lines (3 to 10 of them), dB"
    )
    mean_coherence: float = Field(description="mean coherence over the excited lines")


class TrackingJointPublic(BaseModel):
    """Reference against measured angle of one joint over the played program (Fig. 13)."""

    joint: str
    perturbed: bool = Field(description="a block of the protocol moves this joint")
    reference_channel: str
    measured_channel: str
    samples: int
    rms_error_rad: float
    max_error_rad: float
    max_error_at_s: float


class TrialAnalysisPublic(BaseModel):
    """What a finished trial's recording shows, by the protocol's kind."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "trial_id": "3f0c8f8e-2d7a-4c11-9a55-0b6f1c2d3e4f",
                    "protocol_kind": "position",
                    "kind": "tracking",
                    "program_offset_s": 0.004,
                    "samples_played": 8100,
                    "frequency_responses": [],
                    "tracking": [
                        {
                            "joint": "q4",
                            "perturbed": True,
                            "reference_channel": "ref_q_q4",
                            "measured_channel": "q_q4",
                            "samples": 8100,
                            "rms_error_rad": 0.0042,
                            "max_error_rad": 0.0121,
                            "max_error_at_s": 3.412,
                        }
                    ],
                    "notes": [],
                    "computed_in_s": 0.08,
                    "cached": False,
                }
            ]
        }
    )

    trial_id: str
    protocol_kind: str = Field(description="torque or position")
    kind: Literal["frequency_response", "tracking", "none"]
    program_offset_s: float | None
    samples_played: int = Field(description="program samples found in the recording")
    frequency_responses: list[FrequencyResponsePublic]
    tracking: list[TrackingJointPublic]
    notes: list[str] = Field(description="what could not be analysed, and why")
    computed_in_s: float = Field(description="time the analysis took when it was computed")
    cached: bool = Field(description="answered from the cache of analyses")
