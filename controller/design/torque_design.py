"""The torque loop's design, made offline with python-control (Fig. 9, Eq. 12 of the paper).

The continuous lead-lag ``C(s) = k_i (1 + s Ti)/(s Ti) * k alpha (1 + s T)/(1 + s alpha T)`` and
the 100 Hz second-order Butterworth ``F(s)`` are discretised at 1 kHz (Tustin); the estimated
motor plant ``P_hat(z)`` (identified from the motor, :mod:`controller.design.identify`) is used
as it is and the estimated delay is an integer number of ticks. :func:`build_design` returns the
plain-matrix :class:`~controller.control.torque_loop.SmithPredictorDesign` the run-time loop
reads; :func:`design_margins` reports the margins of the designed loop ``C * P_hat`` (no delay),
as the paper does. The controller process never imports this module: it reads a design file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from controller.checks import check_int_range, check_positive, check_range
from controller.control.torque_loop import DiscreteStateSpace, SmithPredictorDesign
from controller.device import DT_S

__all__ = ["LeadLagDesign", "as_lti", "build_design", "butterworth2", "design_margins", "lead_lag"]


@dataclass(frozen=True)
class LeadLagDesign:
    """Lead-lag parameters of Eq. 12 with the paper's values as defaults (Section IV-D)."""

    lag_time_constant_s: float = 0.008  # Ti
    lead_time_constant_s: float = 0.069  # T
    lead_ratio: float = 0.15  # alpha, 0 < alpha < 1
    gain_v_per_nm: float = 0.060  # k_i * k = 60 mV/Nm

    def __post_init__(self) -> None:
        check_positive("lag_time_constant_s", self.lag_time_constant_s, "s", hi=10.0)
        check_positive("lead_time_constant_s", self.lead_time_constant_s, "s", hi=10.0)
        check_range("lead_ratio", self.lead_ratio, 0.0, 1.0, lo_open=True, hi_open=True)
        check_positive("gain_v_per_nm", self.gain_v_per_nm, "V/Nm", hi=10.0)

    @property
    def peak_lead_frequency_hz(self) -> float:
        """Frequency of the lead's maximum phase, 1 / (2 pi T sqrt(alpha))."""
        return 1.0 / (2.0 * math.pi * self.lead_time_constant_s * math.sqrt(self.lead_ratio))


def lead_lag(design: LeadLagDesign) -> control.TransferFunction:
    """Continuous lead-lag controller of Eq. 12 (V per N m).

    The gain is split so that ``k_i * k`` equals ``design.gain_v_per_nm``; the lead's static gain
    ``k alpha`` and its high-frequency gain ``k`` follow from Eq. 12 as written.
    """
    ti = design.lag_time_constant_s
    t = design.lead_time_constant_s
    a = design.lead_ratio
    s = control.tf("s")
    lag = (1 + s * ti) / (s * ti)
    lead = a * (1 + s * t) / (1 + s * a * t)
    return design.gain_v_per_nm * lag * lead


def butterworth2(cutoff_hz: float) -> control.TransferFunction:
    """Second-order Butterworth low-pass (damping 1/sqrt(2)) with unit static gain."""
    check_positive("cutoff_hz", cutoff_hz, "Hz")
    w = 2.0 * math.pi * cutoff_hz
    s = control.tf("s")
    return w * w / (s * s + math.sqrt(2.0) * w * s + w * w)


def build_design(
    plant_estimate: control.LTI,
    *,
    delay_ticks: int,
    lead_lag_design: LeadLagDesign | None = None,
    filter_cutoff_hz: float = 100.0,
    valve_limit_v: float = 10.0,
    dt_s: float = DT_S,
    source: str = "",
) -> SmithPredictorDesign:
    """Discretise the controller and filter (Tustin) and pair them with the plant estimate."""
    check_int_range("delay_ticks", delay_ticks, 0, 100)
    check_range("filter_cutoff_hz", filter_cutoff_hz, 1.0, 0.5 / dt_s, "Hz", hi_open=True)
    lld = lead_lag_design or LeadLagDesign()
    c = control.ss(control.sample_system(lead_lag(lld), dt_s, method="tustin"))
    f = control.ss(control.sample_system(butterworth2(filter_cutoff_hz), dt_s, "tustin"))
    p = control.ss(plant_estimate)
    if not p.isdtime() or not math.isclose(float(p.dt), dt_s):
        raise ValueError(f"plant_estimate must be discrete with dt {dt_s} s")
    return SmithPredictorDesign(  # refuses a plant estimate with feedthrough
        DiscreteStateSpace.of(c, "controller"),
        DiscreteStateSpace.of(p, "plant_estimate"),
        int(delay_ticks),
        DiscreteStateSpace.of(f, "filter"),
        float(valve_limit_v),
        source,
    )


def as_lti(sys: DiscreteStateSpace) -> control.StateSpace:
    """A design's system as a python-control state-space system (for analysis)."""
    return control.ss(sys.A, sys.B, sys.C, sys.D, sys.dt)


def design_margins(design: SmithPredictorDesign) -> dict[str, float | None]:
    """Margins of the designed loop ``C * P_hat`` (without delay) and its closed-loop bandwidth.

    Returns ``phase_margin_deg``, ``gain_margin_db`` (None when infinite: the phase never
    crosses -180 deg), ``crossover_hz`` and ``bandwidth_hz`` (-3 dB of ``L / (1 + L)``).
    """
    loop = control.series(as_lti(design.controller), as_lti(design.plant_estimate))
    gm, pm, _wcg, wcp = control.margin(loop)
    closed = control.feedback(loop, 1)
    dt = design.controller.dt
    freqs = np.logspace(-1, math.log10(0.499 / dt), 4000)
    mag = np.abs(np.asarray(closed(np.exp(2j * math.pi * freqs * dt))))
    ref = mag[0]
    below = np.nonzero(mag < ref / math.sqrt(2.0))[0]
    # first crossing below -3 dB after any resonance peak
    bw = float(freqs[below[0]]) if below.size else None
    gm_db = None if (gm is None or not np.isfinite(gm)) else 20.0 * math.log10(gm)
    return {
        "phase_margin_deg": float(pm) if np.isfinite(pm) else None,
        "gain_margin_db": gm_db,
        "crossover_hz": float(wcp) / (2 * math.pi) if np.isfinite(wcp) else None,
        "bandwidth_hz": bw,
    }
