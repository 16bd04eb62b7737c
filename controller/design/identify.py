"""System identification used to design and to verify the torque loop.

* :func:`arx_fit` fits a discrete ARX model ``A(q) y = B(q) u(t - nk)`` by least squares; it is
  how the estimated motor plant ``P_hat`` of the Smith predictor is obtained from PRBS data, as
  the paper did with its measured motor.
* :func:`periodic_frf` estimates the H1 frequency response ``S_uy / S_uu`` and the coherence of a
  periodic excitation, averaging the Fourier terms over whole periods (the paper repeated its
  PRBS five times).
* :func:`bandwidths` reads the -3 dB and -90 deg bandwidths off a frequency response as in
  Section V-A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from controller.checks import check_int_range

if TYPE_CHECKING:
    import control

__all__ = ["ArxModel", "FrequencyResponse", "arx_fit", "bandwidths", "periodic_frf"]


@dataclass(frozen=True)
class ArxModel:
    """A fitted ARX model: polynomial coefficients, delay and fit quality."""

    a: np.ndarray  # [1, a1, ..., a_na]
    b: np.ndarray  # [b0, ..., b_{nb-1}] applied to u(t - nk - i)
    nk: int
    dt_s: float
    fit_pct: float  # one-step-ahead normalised fit

    def transfer_function(self, *, include_delay: bool = True) -> control.TransferFunction:
        """The model as a discrete transfer function; without the delay beyond one tick.

        With ``include_delay=False`` the input delay is reduced to a single tick (strictly
        proper), which is the undelayed estimate the Smith predictor needs; the remaining
        ``nk - 1`` ticks are the estimated dead time.
        """
        delay = self.nk if include_delay else 1
        na = len(self.a) - 1
        nb = len(self.b)
        order = max(na, nb - 1 + delay)
        num = np.zeros(order + 1)
        num[delay : delay + nb] = self.b
        den = np.zeros(order + 1)
        den[: na + 1] = self.a
        import control  # here: python-control takes seconds to import; the FRFs do not need it

        return control.tf(num, den, self.dt_s)


def arx_fit(u: np.ndarray, y: np.ndarray, na: int, nb: int, nk: int, dt_s: float) -> ArxModel:
    """Least-squares ARX fit of ``y`` to ``u`` (both 1-D, same length)."""
    check_int_range("na", na, 1, 20)
    check_int_range("nb", nb, 1, 20)
    check_int_range("nk", nk, 1, 100)
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError(f"u and y must be 1-D of equal length; got {u.shape} and {y.shape}")
    start = max(na, nb + nk - 1)
    n = u.size - start
    if n < 10 * (na + nb):
        raise ValueError(f"{u.size} samples are too few for an ARX({na},{nb},{nk}) fit")
    cols = [-y[start - i : start - i + n] for i in range(1, na + 1)]
    cols += [u[start - nk - i : start - nk - i + n] for i in range(nb)]
    phi = np.column_stack(cols)
    target = y[start : start + n]
    theta, *_ = np.linalg.lstsq(phi, target, rcond=None)
    resid = target - phi @ theta
    spread = max(float(np.linalg.norm(target - target.mean())), 1e-30)
    fit = 100.0 * (1.0 - float(np.linalg.norm(resid)) / spread)
    a = np.concatenate([[1.0], theta[:na]])
    return ArxModel(a=a, b=theta[na:].copy(), nk=nk, dt_s=dt_s, fit_pct=float(fit))


@dataclass(frozen=True)
class FrequencyResponse:
    """An estimated frequency response with its coherence."""

    freqs_hz: np.ndarray
    response: np.ndarray  # complex H1
    coherence: np.ndarray

    @property
    def gain_db(self) -> np.ndarray:
        result: np.ndarray = 20.0 * np.log10(np.maximum(np.abs(self.response), 1e-300))
        return result

    @property
    def phase_deg(self) -> np.ndarray:
        result: np.ndarray = np.rad2deg(np.unwrap(np.angle(self.response)))
        return result

    def log_smoothed(self, bins_per_decade: int = 40) -> FrequencyResponse:
        """Average the complex response and the coherence in logarithmic frequency bins.

        This is the smoothing of a Bode diagram: it does not depend on how many lines the
        excitation has, so a 11-bit and a 14-bit PRBS give the same curve.
        """
        check_int_range("bins_per_decade", bins_per_decade, 1, 1000)
        f = self.freqs_hz
        edges = np.logspace(
            np.log10(f[0]) - 1e-9,
            np.log10(f[-1]) + 1e-9,
            max(2, int(np.ceil(np.log10(f[-1] / f[0]) * bins_per_decade)) + 1),
        )
        idx = np.digitize(f, edges) - 1
        counts = np.bincount(idx, minlength=edges.size - 1)
        keep = counts > 0

        def avg(x: np.ndarray) -> np.ndarray:
            return np.bincount(idx, weights=x, minlength=edges.size - 1)[keep] / counts[keep]

        h = avg(self.response.real) + 1j * avg(self.response.imag)
        return FrequencyResponse(avg(f), h, avg(self.coherence))


def periodic_frf(
    u: np.ndarray, y: np.ndarray, period_samples: int, dt_s: float, *, skip_periods: int = 0
) -> FrequencyResponse:
    """H1 estimate and coherence from a periodic excitation repeated over whole periods.

    Each period gives one Fourier spectrum ``U_p, Y_p``; ``S_uy = mean(conj(U_p) Y_p)``,
    ``S_uu = mean(|U_p|^2)``, ``S_yy = mean(|Y_p|^2)``; H1 = S_uy / S_uu and coherence
    ``|S_uy|^2 / (S_uu S_yy)``. Lines without excitation (``S_uu`` negligible) are dropped, as is
    the DC line.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    n = period_samples
    periods = u.size // n - skip_periods
    if periods < 2:
        raise ValueError(f"need at least 2 whole periods after skipping; have {periods}")
    sl = slice(skip_periods * n, (skip_periods + periods) * n)
    U = np.fft.rfft(u[sl].reshape(periods, n), axis=1)
    Y = np.fft.rfft(y[sl].reshape(periods, n), axis=1)
    suu = np.mean(np.abs(U) ** 2, axis=0)
    syy = np.mean(np.abs(Y) ** 2, axis=0)
    suy = np.mean(np.conj(U) * Y, axis=0)
    freqs = np.fft.rfftfreq(n, dt_s)
    keep = suu > 1e-9 * suu[1:].max()
    keep[0] = False
    h = suy[keep] / suu[keep]
    coh = np.abs(suy[keep]) ** 2 / np.maximum(suu[keep] * syy[keep], 1e-300)
    return FrequencyResponse(freqs[keep], h, coh)


def bandwidths(
    frf: FrequencyResponse, *, bins_per_decade: int | None = 40
) -> dict[str, float | None]:
    """-3 dB and -90 deg bandwidths (Hz) of a frequency response.

    -3 dB: the first frequency where the gain falls below 0.708 of its low-frequency value
    (mean of the lowest lines). -90 deg: where the unwrapped phase first crosses -90 deg
    (linear interpolation), each crossing sustained over three bins. The response is first
    averaged in logarithmic bins (:meth:`FrequencyResponse.log_smoothed`, like the smoothed
    Bode diagram of Fig. 12);
    ``bins_per_decade=None`` uses the raw lines.
    """
    if bins_per_decade is not None:
        frf = frf.log_smoothed(bins_per_decade)
    h = frf.response
    f = frf.freqs_hz
    mag = np.abs(h)
    ref = float(np.mean(mag[: max(3, min(10, mag.size // 100))]))
    # A crossing counts when the gain stays below the line for three bins in a row, so that a
    # single dip of a nonlinear (friction) distortion is not read as the bandwidth.
    low = mag < ref / math.sqrt(2.0)
    sustained = low[:-2] & low[1:-1] & low[2:] if low.size >= 3 else low
    below = np.nonzero(sustained)[0]
    bw3 = None
    if below.size:
        i = int(below[0])
        if i == 0:
            bw3 = float(f[0])
        else:
            m0, m1 = mag[i - 1], mag[i]
            target = ref / math.sqrt(2.0)
            bw3 = float(f[i - 1] + (f[i] - f[i - 1]) * (m0 - target) / (m0 - m1))
    phase = np.rad2deg(np.unwrap(np.angle(h)))
    cross = np.nonzero(phase < -90.0)[0]
    bw90 = None
    if cross.size:
        i = int(cross[0])
        if i == 0:
            bw90 = float(f[0])
        else:
            p0, p1 = phase[i - 1], phase[i]
            bw90 = float(f[i - 1] + (f[i] - f[i - 1]) * (p0 + 90.0) / (p0 - p1))
    return {"bandwidth_3db_hz": bw3, "bandwidth_90deg_hz": bw90}
