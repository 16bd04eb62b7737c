"""Joint torque loop: lead-lag controller with a Smith predictor (Fig. 9, Eq. 12 of the paper).

Design happens once, outside the tick, with python-control: the continuous lead-lag
``C(s) = k_i (1 + s Ti)/(s Ti) * k alpha (1 + s T)/(1 + s alpha T)`` and the 100 Hz second-order
Butterworth ``F(s)`` are discretised at 1 kHz (Tustin), the estimated motor plant ``P_hat(z)``
(identified from the simulated motor, see :mod:`controller.design.identify`) is used as it is, and
the
estimated delay ``t_d_hat`` is an integer number of ticks. :func:`design_margins` reports the
margins of the designed loop ``C * P_hat`` (no delay), as the paper does.

At run time :class:`TorqueLoop` evaluates, for all four joints at once::

    tau0_hat = P_hat u            (estimated response without delay)
    tau_hat  = z^-d tau0_hat      (estimated delayed response)
    tau_d    = F (tau - tau_hat)  (estimated disturbance, filtered)
    e        = r - tau0_hat - tau_d
    u        = C e                (valve command, V; limited to the amplifier range)

Every joint uses the same controller, as on the device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from controller.checks import check_int_range, check_positive, check_range
from controller.device import DT_S, N_JOINTS

__all__ = [
    "LeadLagDesign",
    "SmithPredictorDesign",
    "TorqueLoop",
    "butterworth2",
    "design_margins",
    "lead_lag",
]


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


@dataclass(frozen=True)
class SmithPredictorDesign:
    """A complete torque-loop design: controller, estimated plant, delay and filter."""

    controller: control.StateSpace  # discrete, dt = DT_S, V per N m
    plant_estimate: control.StateSpace  # discrete, strictly proper, N m per V, no delay
    delay_ticks: int
    filter: control.StateSpace  # discrete disturbance filter
    valve_limit_v: float = 10.0

    @classmethod
    def build(
        cls,
        plant_estimate: control.LTI,
        *,
        delay_ticks: int,
        lead_lag_design: LeadLagDesign | None = None,
        filter_cutoff_hz: float = 100.0,
        valve_limit_v: float = 10.0,
        dt_s: float = DT_S,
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
        if np.any(np.abs(np.asarray(p.D)) > 0):
            raise ValueError("plant_estimate must be strictly proper (no direct feedthrough)")
        return cls(c, p, int(delay_ticks), f, float(valve_limit_v))


def design_margins(design: SmithPredictorDesign) -> dict[str, float | None]:
    """Margins of the designed loop ``C * P_hat`` (without delay) and its closed-loop bandwidth.

    Returns ``phase_margin_deg``, ``gain_margin_db`` (None when infinite: the phase never
    crosses -180 deg), ``crossover_hz`` and ``bandwidth_hz`` (-3 dB of ``L / (1 + L)``).
    """
    loop = control.series(design.controller, design.plant_estimate)
    gm, pm, _wcg, wcp = control.margin(loop)
    closed = control.feedback(loop, 1)
    dt = float(design.controller.dt)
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


class TorqueLoop:
    """Run-time torque loop for all joints (vectorised), fed every tick.

    The controller, the plant estimate, the delay line and the filter are stacked into one
    discrete state ``x`` (one column per joint), so a tick costs two small matrix products::

        [x'; u] = M x + N [r; tau; u_sat]      (the u row uses the inputs r, tau only)

    with the valve limit applied to ``u`` before the estimated plant sees it.

    Parameters
    ----------
    design : SmithPredictorDesign
        The discretised design; all joints share it.
    n_joints : int
        Number of joints (4 on the LIMPACT).
    """

    def __init__(self, design: SmithPredictorDesign, n_joints: int = N_JOINTS) -> None:
        self.design = design
        c, p, f = design.controller, design.plant_estimate, design.filter
        Ac, Bc = np.asarray(c.A), np.asarray(c.B)[:, 0]
        Cc, Dc = np.asarray(c.C)[0], float(np.asarray(c.D)[0, 0])
        Ap, Bp, Cp = np.asarray(p.A), np.asarray(p.B)[:, 0], np.asarray(p.C)[0]
        Af, Bf = np.asarray(f.A), np.asarray(f.B)[:, 0]
        Cf, Df = np.asarray(f.C)[0], float(np.asarray(f.D)[0, 0])
        nc, npl, nf = Ac.shape[0], Ap.shape[0], Af.shape[0]
        d = design.delay_ticks
        n = nc + npl + nf + d
        ic, ip, i_f, idl = 0, nc, nc + npl, nc + npl + nf
        # Row vectors over x: tau0_hat, tau_hat (delayed), e, u.
        y0 = np.zeros(n)
        y0[ip:i_f] = Cp
        y_hat = np.zeros(n)
        if d > 0:
            y_hat[idl + d - 1] = 1.0
        else:
            y_hat[:] = y0
        # ed = tau - y_hat ; yd = Cf xf + Df ed ; e = r - y0 - yd
        e_x = -y0 + Df * y_hat
        e_x[i_f:idl] -= Cf
        e_r, e_t = 1.0, -Df
        u_x = Dc * e_x
        u_x[ic:ip] += Cc
        u_r, u_t = Dc * e_r, Dc * e_t
        A = np.zeros((n, n))
        B = np.zeros((n, 3))  # columns: r, tau, u_sat
        A[ic:ip, ic:ip] = Ac
        A[ic:ip] += np.outer(Bc, e_x)
        B[ic:ip, 0] = Bc * e_r
        B[ic:ip, 1] = Bc * e_t
        A[ip:i_f, ip:i_f] = Ap
        B[ip:i_f, 2] = Bp
        A[i_f:idl, i_f:idl] = Af
        A[i_f:idl] -= np.outer(Bf, y_hat)
        B[i_f:idl, 1] = Bf
        if d > 0:
            A[idl] = y0
            for k in range(1, d):
                A[idl + k, idl + k - 1] = 1.0
        # Augmented state [x; r; tau] so that one product gives x' (before the u_sat term),
        # u, tau0_hat and e:  z = M [x; r; tau].
        M = np.zeros((n + 3, n + 2))
        M[:n, :n] = A
        M[:n, n] = B[:, 0]
        M[:n, n + 1] = B[:, 1]
        M[n, :n] = u_x
        M[n, n], M[n, n + 1] = u_r, u_t
        M[n + 1, :n] = y0
        M[n + 2, :n] = e_x
        M[n + 2, n], M[n + 2, n + 1] = e_r, e_t
        self._M = M
        self._Bu = B[:, 2:3].copy()  # column: how u_sat enters x'
        self._n = n
        self._nc = nc
        self._nj = n_joints
        self._limit = design.valve_limit_v
        self.reset()

    def reset(self) -> None:
        """Clear every state (controller, estimate, delay line, filter)."""
        self._xa = np.zeros((self._n + 2, self._nj))
        self._z = np.zeros((self._n + 3, self._nj))
        self._bu_u = np.zeros((self._n, self._nj))
        self.u = np.zeros(self._nj)
        self.tau0_hat = np.zeros(self._nj)

    @property
    def x(self) -> np.ndarray:
        """The stacked state (controller, plant estimate, filter, delay line) per joint."""
        return self._xa[: self._n]

    def update(self, tau_ref_nm: np.ndarray, tau_meas_nm: np.ndarray) -> np.ndarray:
        """One tick: reference and measured torque (N m) in, valve command (V) out."""
        n = self._n
        xa = self._xa
        xa[n] = tau_ref_nm
        xa[n + 1] = tau_meas_nm
        z = np.matmul(self._M, xa, out=self._z)
        u = z[n]
        lim = self._limit
        u_sat = self.u
        np.minimum(np.maximum(u, -lim, out=u_sat), lim, out=u_sat)
        x_new = z[:n]
        bu = np.multiply(self._Bu, u_sat, out=self._bu_u)
        x_new += bu
        ul = u_sat.tolist()
        if max(ul) >= lim or min(ul) <= -lim:
            # Anti-windup: while saturated and the error pushes further out, the controller
            # states keep their value (conditional integration).
            e = z[n + 2]
            windup = (u != u_sat) & (np.sign(e) == np.sign(u))
            if windup.any():
                x_new[: self._nc, windup] = xa[: self._nc, windup]
        xa[:n] = x_new
        self.tau0_hat[:] = z[n + 1]
        return u_sat
