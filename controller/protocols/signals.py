"""Reference and perturbation signals for the LIMPACT, sampled on the controller's clock.

Pure functions that return new ``numpy.float64`` arrays sampled every ``dt_s`` seconds (the
controller's 1 kHz tick, :data:`controller.device.DT_S`, by default). They feed the offline
simulator, the experiments that reproduce Otten et al. 2015, and the protocol compiler:

- :func:`cycloid` - the smooth point-to-point joint reference of Section IV (Fig. 13); the
  abstract's 1.3 rad at 6.5 rad/s is a period of 0.4 s (:func:`cycloid_period_for_velocity`).
- :func:`prbs` - a maximum-length pseudo-random binary sequence; 14 bits at 1 kHz gives the
  paper's 61 mHz - 0.5 kHz torque excitation (:func:`prbs_band_hz`).
- :func:`multisine` - a flat-spectrum sum of cosines on the lines of one period, with Schroeder
  (low crest factor) or random phases, scaled to an rms or a peak value.
- :func:`ramp_and_hold` - a constant-velocity stretch (velocity perturbation, 5 rad/s and up).
- :func:`fade`, :func:`hold`, :func:`rest` - building blocks to join segments.

Sampling conventions. A *movement* (:func:`cycloid`, :func:`ramp_and_hold`) contains both its
first sample at t = 0 and a last sample at or just after its end, so it starts and ends exactly
on its start and end values. A *stationary* or *periodic* segment (:func:`hold`, :func:`rest`,
:func:`prbs`, :func:`multisine`) of duration D has D / dt samples, t = 0 .. D - dt, so that
whole periods repeat seamlessly and durations add up when segments are concatenated.

Durations that set a sample count (periods, bit periods, holds) must be a whole number of
samples; the error message gives the nearest allowed value instead of silently rounding.
Every argument is checked up front and a bad one raises ``ValueError`` with one line that names
the argument, the value and the allowed range (:mod:`controller.checks`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from controller.checks import check_finite, check_int_range, check_positive, check_range
from controller.device import DT_S, ROM_MAX_RAD, ROM_MIN_RAD

__all__ = [
    "MAX_AMPLITUDE_RAD",
    "MAX_DURATION_S",
    "MAX_SAMPLES",
    "MAX_VELOCITY_RAD_S",
    "PRBS_NBITS_RANGE",
    "crest_factor",
    "cycloid",
    "cycloid_peak_acceleration",
    "cycloid_peak_velocity",
    "cycloid_period_for_velocity",
    "cycloid_shape",
    "fade",
    "hold",
    "mls_bits",
    "multisine",
    "multisine_lines_hz",
    "prbs",
    "prbs_band_hz",
    "ramp_and_hold",
    "rest",
    "whole_samples",
]

FloatArray = NDArray[np.float64]

#: Largest movement amplitude: the widest range of motion of any joint (elbow, 135 deg). A
#: reference that moves further than any joint can is a mistake, whatever the joint.
MAX_AMPLITUDE_RAD = float(np.max(ROM_MAX_RAD - ROM_MIN_RAD))
#: Largest velocity of a movement reference. Reflex studies need 5 rad/s and more; the paper
#: reaches 6.5 rad/s; 20 rad/s leaves room without accepting absurd values.
MAX_VELOCITY_RAD_S = 20.0
#: Longest single duration argument (a period, hold, rest): one hour.
MAX_DURATION_S = 3600.0
#: Longest array any generator returns (2^25 samples = 256 MiB of float64, 9.3 h at 1 kHz).
MAX_SAMPLES = 2**25
#: Allowed register lengths of :func:`prbs` (inclusive).
PRBS_NBITS_RANGE = (2, 20)

# How far a duration / dt may sit from an integer and still count as whole samples (0.4 / 0.001
# is 400.00000000000006 in floating point).
_WHOLE_TOL = 1e-6


def _with_range(check: Callable[..., float], allowed: str, *args: Any, **kwargs: Any) -> float:
    """Run a check from :mod:`controller.checks`; add the allowed range to a NaN/non-number error.

    The shared checks say "x nan is not a finite number" without the range; the signal
    generators promise the range in every message.
    """
    try:
        return check(*args, **kwargs)
    except ValueError as err:
        if "allowed" in str(err):
            raise
        raise ValueError(f"{err}; {allowed}") from None


def _range(
    name: str,
    value: float,
    lo: float,
    hi: float,
    unit: str = "",
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """:func:`controller.checks.check_range` whose every message names the allowed range."""
    u = f" {unit}" if unit else ""
    allowed = (
        f"allowed {lo:g} {'<' if lo_open else '<='} {name} {'<' if hi_open else '<='} {hi:g}{u}"
    )
    return _with_range(
        check_range, allowed, name, value, lo, hi, unit, lo_open=lo_open, hi_open=hi_open
    )


def _positive(name: str, value: float, unit: str = "", *, hi: float = math.inf) -> float:
    """:func:`controller.checks.check_positive` whose every message names the allowed range."""
    u = f" {unit}" if unit else ""
    upper = "" if math.isinf(hi) else f" <= {hi:g}{u}"
    return _with_range(check_positive, f"allowed 0 < {name}{upper}", name, value, unit, hi=hi)


def _check_dt(dt_s: float) -> float:
    return _positive("dt_s", dt_s, "s", hi=1.0)


def _check_amplitude_rad(name: str, value: float) -> float:
    """A signed, non-zero movement amplitude with |value| <= MAX_AMPLITUDE_RAD."""
    allowed = f"allowed 0 < |{name}| <= {MAX_AMPLITUDE_RAD:g} rad"
    x = _with_range(check_finite, allowed, name, value, "rad")
    if x == 0.0 or abs(x) > MAX_AMPLITUDE_RAD:
        raise ValueError(f"{name} {x:g} rad is out of range; {allowed}")
    return x


def _check_samples(name: str, n: int) -> int:
    if n > MAX_SAMPLES:
        raise ValueError(
            f"{name} of {n} samples is too long; allowed <= {MAX_SAMPLES} samples "
            f"(shorten the signal or use a coarser dt_s)"
        )
    return n


def whole_samples(name: str, duration_s: float, dt_s: float = DT_S, *, min_samples: int = 0) -> int:
    """Return the number of samples ``duration_s / dt_s``, which must be a whole number.

    Parameters
    ----------
    name : str
        Argument name used in the error message.
    duration_s : float
        Duration in s, ``0 <= duration_s <= MAX_DURATION_S``.
    dt_s : float
        Sample period in s.
    min_samples : int
        Smallest allowed number of samples.

    Raises
    ------
    ValueError
        If the duration is not finite, out of range, not a whole number of samples, or shorter
        than ``min_samples`` samples; the message names the nearest allowed duration.
    """
    dt = _check_dt(dt_s)
    lo = min_samples * dt
    d = _range(name, duration_s, lo, MAX_DURATION_S, "s")
    ratio = d / dt
    n = round(ratio)
    if abs(ratio - n) > _WHOLE_TOL:
        nearest = max(n, min_samples) * dt
        raise ValueError(
            f"{name} {d:g} s is not a whole number of samples; allowed a multiple of "
            f"dt_s {dt:g} s (nearest {nearest:g} s)"
        )
    return _check_samples(name, n)


# --------------------------------------------------------------------------------------------
# Cycloid


def cycloid_peak_velocity(amplitude_rad: float, period_s: float) -> float:
    """Velocity of a cycloid at its midpoint ``T / 2``: ``2 h / T`` in rad/s.

    The sign follows the amplitude (a downward cycloid has a negative peak velocity).

    Parameters
    ----------
    amplitude_rad : float
        Displacement ``h`` in rad, non-zero, ``|h| <= MAX_AMPLITUDE_RAD``.
    period_s : float
        Ramp period ``T`` in s (time to reach ``h``), ``0 < T <= MAX_DURATION_S``.
    """
    h = _check_amplitude_rad("amplitude_rad", amplitude_rad)
    T = _positive("period_s", period_s, "s", hi=MAX_DURATION_S)
    return 2.0 * h / T


def cycloid_peak_acceleration(amplitude_rad: float, period_s: float) -> float:
    """Largest acceleration of a cycloid, reached at ``T / 4``: ``2 pi h / T^2`` in rad/s^2.

    The sign follows the amplitude. Arguments as in :func:`cycloid_peak_velocity`.
    """
    h = _check_amplitude_rad("amplitude_rad", amplitude_rad)
    T = _positive("period_s", period_s, "s", hi=MAX_DURATION_S)
    return 2.0 * math.pi * h / T**2


def cycloid_period_for_velocity(
    amplitude_rad: float, max_velocity_rad_s: float, *, dt_s: float | None = None
) -> float:
    """Period in s of the cycloid of amplitude ``h`` whose peak speed is ``max_velocity_rad_s``.

    ``T = 2 |h| / v_max``; 1.3 rad at 6.5 rad/s gives 0.4 s.

    Parameters
    ----------
    amplitude_rad : float
        Displacement ``h`` in rad, non-zero, ``|h| <= MAX_AMPLITUDE_RAD``.
    max_velocity_rad_s : float
        Peak speed in rad/s, ``0 < v_max <= MAX_VELOCITY_RAD_S``.
    dt_s : float or None
        If given, the period is rounded *up* to a whole number of samples (at least 2) so that
        it can be passed to :func:`cycloid` and the peak speed does not exceed ``v_max``.
    """
    h = _check_amplitude_rad("amplitude_rad", amplitude_rad)
    v = _positive("max_velocity_rad_s", max_velocity_rad_s, "rad/s", hi=MAX_VELOCITY_RAD_S)
    T = 2.0 * abs(h) / v
    if dt_s is None:
        return T
    dt = _check_dt(dt_s)
    n = max(2, math.ceil(T / dt - _WHOLE_TOL))
    return n * dt


def cycloid(
    amplitude_rad: float, period_s: float, *, dt_s: float = DT_S
) -> tuple[FloatArray, FloatArray]:
    """Cycloidal point-to-point reference from 0 to ``h`` in ``T`` seconds, and its velocity.

    ``s(t) = h (t/T - sin(2 pi t/T) / (2 pi))``, ``v(t) = (h/T) (1 - cos(2 pi t/T))`` for
    ``t = 0, dt, ..., T`` (``T / dt + 1`` samples, both ends included). Position and velocity
    are both smooth; the signal ends exactly at ``h`` with zero velocity. Peak velocity
    ``2 h / T`` at ``T / 2``, peak acceleration ``2 pi h / T^2`` at ``T / 4``. Add an offset to
    start elsewhere.

    Parameters
    ----------
    amplitude_rad : float
        Displacement ``h`` in rad; negative moves down. Non-zero, ``|h| <= MAX_AMPLITUDE_RAD``.
    period_s : float
        Ramp period ``T`` in s: a whole number of samples, at least 2 samples,
        ``T <= MAX_DURATION_S``.
    dt_s : float
        Sample period in s.

    Returns
    -------
    position_rad, velocity_rad_s : ndarray
        Arrays of shape ``(T / dt + 1,)``.
    """
    h = _check_amplitude_rad("amplitude_rad", amplitude_rad)
    dt = _check_dt(dt_s)
    n = whole_samples("period_s", period_s, dt, min_samples=2)
    fraction, rate = cycloid_shape(n)
    return h * fraction, (h / (n * dt)) * rate


def cycloid_shape(n: int) -> tuple[FloatArray, FloatArray]:
    """The cycloid without units, over ``n`` steps (``n + 1`` samples, both ends included).

    ``fraction = u - sin(2 pi u) / (2 pi)`` for ``u = 0, 1/n, ..., 1`` goes from 0 to exactly 1;
    ``rate = 1 - cos(2 pi u)`` is its derivative with respect to ``u`` (0 at both ends, 2 in the
    middle). A movement of ``h`` in any unit over ``T`` seconds is ``h * fraction`` with the
    velocity ``(h / T) * rate``: :func:`cycloid` for joint angles, the endpoint test's rail
    for a carriage in metres.

    Parameters
    ----------
    n : int
        Steps, ``2 <= n <= MAX_SAMPLES``.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 2 <= n <= MAX_SAMPLES:
        raise ValueError(f"n {n!r} is not allowed; allowed: an integer, 2 <= n <= {MAX_SAMPLES}")
    phase = 2.0 * math.pi * np.arange(n + 1) / n
    fraction = phase / (2.0 * math.pi) - np.sin(phase) / (2.0 * math.pi)
    rate = 1.0 - np.cos(phase)
    # sin(2 pi) and 1 - cos(2 pi) are not exactly 0 in floating point: pin the end.
    fraction[-1] = 1.0
    rate[-1] = 0.0
    return fraction, rate


# --------------------------------------------------------------------------------------------
# PRBS


def _check_nbits(nbits: int) -> int:
    return check_int_range("nbits", nbits, *PRBS_NBITS_RANGE)


def prbs_band_hz(nbits: int, bit_period_s: float = DT_S) -> tuple[float, float]:
    """Frequency band of an ``nbits`` PRBS whose bits last ``bit_period_s``.

    Returns ``(f0, f_max)`` in Hz: the lowest line ``f0 = 1 / (N Ts)`` (``N = 2^nbits - 1``)
    and the upper useful frequency ``1 / (2 Ts)``. Lines sit at ``k f0`` under a
    ``sinc^2(f Ts)`` envelope that is -3 dB near ``0.443 / Ts``. 14 bits at 1 ms gives
    61 mHz - 500 Hz, the band of the paper.

    Parameters
    ----------
    nbits : int
        Register length, 2..20.
    bit_period_s : float
        Bit period ``Ts`` in s, ``0 < Ts <= MAX_DURATION_S``.
    """
    nb = _check_nbits(nbits)
    Ts = _positive("bit_period_s", bit_period_s, "s", hi=MAX_DURATION_S)
    N = 2**nb - 1
    return 1.0 / (N * Ts), 1.0 / (2.0 * Ts)


# Feedback taps of a maximal-length shift register per register length (the table scipy uses
# for ``max_len_seq``; primitive polynomials of degree 2..20).
_MLS_TAPS: dict[int, tuple[int, ...]] = {
    2: (1,), 3: (2,), 4: (3,), 5: (3,), 6: (5,), 7: (6,), 8: (7, 6, 1), 9: (5,), 10: (7,),
    11: (9,), 12: (11, 10, 4), 13: (12, 11, 8), 14: (13, 12, 2), 15: (14,), 16: (15, 13, 4),
    17: (14,), 18: (11,), 19: (18, 17, 14), 20: (17,),
}  # fmt: skip


def mls_bits(nbits: int) -> NDArray[np.bool_]:
    """One period (``2^nbits - 1`` bits) of a maximum-length sequence, as booleans.

    The register starts all ones and each new bit is the XOR of the bit ``nbits`` places back
    and the bits at the register's taps: ``b[i + n] = b[i] ^ b[i + t1] ^ ...``. This is the
    sequence ``scipy.signal.max_len_seq(nbits)`` returns, computed without importing scipy
    (which takes most of a second). Exactly ``2^(nbits-1)`` bits of a period are ones.

    Parameters
    ----------
    nbits : int
        Register length, 2..20.
    """
    n = _check_nbits(nbits)
    length = 2**n - 1
    taps = _MLS_TAPS[n]
    bits = bytearray(length + n)
    bits[:n] = b"\x01" * n
    for i in range(length):
        b = bits[i]
        for t in taps:
            b ^= bits[i + t]
        bits[i + n] = b
    return np.frombuffer(bytes(bits[:length]), dtype=np.uint8).astype(bool)


def prbs(
    nbits: int,
    amplitude: float,
    *,
    bit_period_s: float = DT_S,
    periods: int = 1,
    dt_s: float = DT_S,
) -> FloatArray:
    """Maximum-length pseudo-random binary sequence mapped to ``+/- amplitude``.

    One period has ``N = 2^nbits - 1`` bits (:func:`mls_bits`: the sequence
    ``scipy.signal.max_len_seq`` gives with its default all-ones state, so it is deterministic);
    a 1 bit is ``+amplitude`` and a
    0 bit ``-amplitude``, so the mean is ``amplitude / N``. Each bit is held for
    ``bit_period_s`` (a whole number of samples). ``periods`` whole periods are returned, so
    that Fourier coefficients can be averaged over periods without a window.

    Parameters
    ----------
    nbits : int
        Register length, 2..20 (14 bits at 1 kHz: 61 mHz - 0.5 kHz, 16.383 s per period).
    amplitude : float
        Level of the two values in the signal's unit (N m for a torque PRBS), ``> 0``.
    bit_period_s : float
        Bit period ``Ts`` in s, a whole number (>= 1) of samples.
    periods : int
        Number of whole periods, ``>= 1``.
    dt_s : float
        Sample period in s.

    Returns
    -------
    ndarray
        Shape ``(periods * N * Ts / dt,)``, values exactly ``+amplitude`` or ``-amplitude``.
    """
    nb = _check_nbits(nbits)
    a = _positive("amplitude", amplitude)
    dt = _check_dt(dt_s)
    m = whole_samples("bit_period_s", bit_period_s, dt, min_samples=1)
    p = check_int_range("periods", periods, 1, MAX_SAMPLES)
    N = 2**nb - 1
    _check_samples("prbs", N * m * p)
    one_period = np.where(mls_bits(nb), a, -a).astype(np.float64)
    return np.tile(np.repeat(one_period, m), p)


# --------------------------------------------------------------------------------------------
# Multisine


def multisine_lines_hz(
    f_min_hz: float, f_max_hz: float, period_s: float, *, dt_s: float = DT_S
) -> FloatArray:
    """Frequencies in Hz of the lines :func:`multisine` excites: ``k / period_s`` in the band.

    Lines ``k f0`` (``k >= 1``, ``f0 = 1 / period_s``) with ``f_min <= k f0 <= f_max`` are
    used, except a line exactly at Nyquist (``0.5 / dt``): a sampled cosine there cannot carry
    an arbitrary phase, so it would break the flat spectrum. DC is never excited.

    Parameters
    ----------
    f_min_hz : float
        Lower band edge in Hz, ``0 <= f_min < f_max``.
    f_max_hz : float
        Upper band edge in Hz, ``f_min < f_max <= 0.5 / dt``.
    period_s : float
        Period in s: a whole number of samples, at least 2.
    dt_s : float
        Sample period in s.

    Raises
    ------
    ValueError
        On a bad argument or if no line falls inside the band.
    """
    dt = _check_dt(dt_s)
    nyquist = 0.5 / dt
    f_lo = _range("f_min_hz", f_min_hz, 0.0, nyquist, "Hz", hi_open=True)
    f_hi = _range("f_max_hz", f_max_hz, f_lo, nyquist, "Hz", lo_open=True)
    n = whole_samples("period_s", period_s, dt, min_samples=2)
    T = n * dt
    k_lo = max(1, math.ceil(f_lo * T - _WHOLE_TOL))
    k_hi = math.floor(f_hi * T + _WHOLE_TOL)
    if 2 * k_hi >= n:  # a line at Nyquist or above it
        k_hi = (n - 1) // 2
    if k_hi < k_lo:
        raise ValueError(
            f"band {f_lo:g}-{f_hi:g} Hz holds no line of period_s {T:g} s; allowed a band that "
            f"contains a multiple of 1/period_s = {1.0 / T:g} Hz below Nyquist {nyquist:g} Hz"
        )
    return np.arange(k_lo, k_hi + 1, dtype=np.float64) / T


def multisine(
    f_min_hz: float,
    f_max_hz: float,
    period_s: float,
    *,
    rms: float | None = None,
    peak: float | None = None,
    phase: Literal["schroeder", "random"] = "schroeder",
    seed: int | None = None,
    periods: int = 1,
    dt_s: float = DT_S,
) -> FloatArray:
    """Flat-spectrum multisine ``u(t) = sum_k A cos(2 pi k f0 t + phi_k)`` on whole periods.

    The lines are those of :func:`multisine_lines_hz` (``k f0`` inside ``[f_min, f_max]``,
    ``f0 = 1 / period_s``), all of the same amplitude ``A``. Phases are either Schroeder's
    ``phi_i = -pi i (i - 1) / F`` (``i = 1..F`` numbers the ``F`` excited lines; a low crest
    factor, deterministic) or random, ``phi_i ~ U[0, 2 pi)`` from
    ``numpy.random.default_rng(seed)``. The signal is scaled so that its rms (``A sqrt(F/2)``)
    or its sampled peak ``max |u|`` equals the requested value; give exactly one.

    Parameters
    ----------
    f_min_hz, f_max_hz : float
        Band edges in Hz, ``0 <= f_min < f_max <= 0.5 / dt``.
    period_s : float
        Period in s (sets the line spacing ``1 / period_s``): a whole number of samples.
    rms : float or None
        Requested rms in the signal's unit, ``> 0``.
    peak : float or None
        Requested peak ``max |u|`` in the signal's unit, ``> 0``.
    phase : {"schroeder", "random"}
        Phase choice. ``seed`` is only used by ``"random"``.
    seed : int or None
        Seed of the random phases (``None``: fresh entropy, not reproducible).
    periods : int
        Number of whole periods, ``>= 1``.
    dt_s : float
        Sample period in s.

    Returns
    -------
    ndarray
        Shape ``(periods * period_s / dt,)``.
    """
    lines_hz = multisine_lines_hz(f_min_hz, f_max_hz, period_s, dt_s=dt_s)
    dt = _check_dt(dt_s)
    n = whole_samples("period_s", period_s, dt, min_samples=2)
    if (rms is None) == (peak is None):
        raise ValueError(
            f"rms {rms!r} and peak {peak!r}: allowed exactly one of them, a number > 0"
        )
    target = _positive("rms", rms) if rms is not None else _positive("peak", peak or 0.0)
    if phase not in ("schroeder", "random"):
        raise ValueError(f"phase {phase!r} is unknown; allowed 'schroeder' or 'random'")
    p = check_int_range("periods", periods, 1, MAX_SAMPLES)
    _check_samples("multisine", n * p)

    F = lines_hz.size
    if phase == "schroeder":
        i = np.arange(1, F + 1, dtype=np.float64)
        phi = -math.pi * i * (i - 1.0) / F
    else:
        if seed is not None:
            seed = check_int_range("seed", seed, 0, 2**63 - 1)
        phi = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, F)

    # Build one period through the inverse real FFT: bin k of amplitude n A / 2 e^{i phi} is
    # A cos(2 pi k t / n + phi) in time. O(n log n) instead of O(n F).
    k = np.rint(lines_hz * n * dt).astype(np.int64)
    spectrum = np.zeros(n // 2 + 1, dtype=np.complex128)
    spectrum[k] = 0.5 * n * np.exp(1j * phi)
    unit = np.fft.irfft(spectrum, n)  # A = 1
    # The rms of a whole period is exact analytically; the peak must be measured on the samples.
    unit_level = math.sqrt(F / 2.0) if rms is not None else float(np.max(np.abs(unit)))
    return np.tile((target / unit_level) * unit, p)


def crest_factor(signal: ArrayLike) -> float:
    """Crest factor ``max |u| / rms(u)`` of a signal (dimensionless, >= 1).

    Parameters
    ----------
    signal : array_like
        Finite samples, not all zero (any shape; all samples count).
    """
    u = np.asarray(signal, dtype=np.float64)
    if u.size == 0:
        raise ValueError("signal of 0 samples is empty; allowed a signal of >= 1 sample")
    if not np.all(np.isfinite(u)):
        raise ValueError("signal contains NaN or inf; allowed finite samples only")
    rms_value = float(np.sqrt(np.mean(np.square(u))))
    if rms_value == 0.0:
        raise ValueError("signal rms 0 is out of range; allowed a signal with rms > 0")
    return float(np.max(np.abs(u))) / rms_value


# --------------------------------------------------------------------------------------------
# Ramp and hold


def _ramp_profile(
    t: FloatArray, distance: float, velocity: float, edge: float
) -> tuple[FloatArray, FloatArray]:
    """Unsigned ramp from 0 to ``distance`` at ``velocity`` starting at t = 0, edges ``edge``."""
    duration = distance / velocity + edge
    pos = np.zeros_like(t)
    vel = np.zeros_like(t)
    after = t >= duration
    pos[after] = distance
    if edge == 0.0:
        # Velocity is a step: the sample at the start of the ramp carries the full velocity and
        # the one at its end none (forward-difference convention).
        inside = (t >= 0.0) & (t < duration)
        pos[inside] = velocity * t[inside]
        vel[inside] = velocity
        return pos, vel

    def accel_phase(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
        # Written with tau / edge (never pi / edge) so that a subnormal edge cannot overflow.
        angle = math.pi * (tau / edge)
        p = velocity * (0.5 * tau - (edge / (2.0 * math.pi)) * np.sin(angle))
        v = 0.5 * velocity * (1.0 - np.cos(angle))
        return p, v

    rise = (t >= 0.0) & (t < edge)
    cruise = (t >= edge) & (t < duration - edge)
    fall = (t >= max(edge, duration - edge)) & (t < duration)
    pos[rise], vel[rise] = accel_phase(t[rise])
    pos[cruise] = velocity * (0.5 * edge + (t[cruise] - edge))
    vel[cruise] = velocity
    p_mirror, v_mirror = accel_phase(duration - t[fall])
    pos[fall] = distance - p_mirror
    vel[fall] = v_mirror
    return pos, vel


def ramp_and_hold(
    amplitude_rad: float,
    velocity_rad_s: float,
    hold_s: float,
    *,
    return_to_start: bool = True,
    settle_s: float = 0.0,
    edge_s: float = 0.0,
    dt_s: float = DT_S,
) -> tuple[FloatArray, FloatArray]:
    """Constant-velocity ramp-and-hold stretch (velocity perturbation), and its velocity.

    The reference moves from 0 to ``amplitude_rad`` at ``velocity_rad_s``, holds there for
    ``hold_s``, and (``return_to_start``) ramps back to 0 at the same speed and stays there for
    ``settle_s``. Samples run from t = 0 to the first sample at or after the end, so the
    signal starts at 0 and ends exactly on its final value.

    Edges: with ``edge_s = 0`` (default) the velocity is a step at each end of a ramp (a pure
    ramp; an infinite acceleration the valve will round off). With ``edge_s > 0`` the speed
    rises from 0 to ``velocity_rad_s`` along a raised cosine over ``edge_s`` and falls back the
    same way, so velocity is continuous and the peak acceleration is
    ``pi velocity / (2 edge_s)``. The cruise speed and the amplitude are unchanged: each ramp
    then lasts ``|amplitude| / velocity + edge_s``.

    Parameters
    ----------
    amplitude_rad : float
        Stretch amplitude in rad, negative moves down. Non-zero, ``|a| <= MAX_AMPLITUDE_RAD``.
    velocity_rad_s : float
        Ramp speed in rad/s, ``0 < v <= MAX_VELOCITY_RAD_S`` (20 rad/s).
    hold_s : float
        Time at the amplitude in s, ``0 <= hold_s <= MAX_DURATION_S``.
    return_to_start : bool
        Ramp back to 0 after the hold.
    settle_s : float
        Time at 0 after the return in s; must be 0 if ``return_to_start`` is false.
    edge_s : float
        Raised-cosine edge duration in s, ``0 <= edge_s <= |amplitude| / velocity``.
    dt_s : float
        Sample period in s.

    Returns
    -------
    position_rad, velocity_rad_s : ndarray
        Arrays of the same length; ``velocity`` is the analytic derivative.
    """
    a = _check_amplitude_rad("amplitude_rad", amplitude_rad)
    v = _positive("velocity_rad_s", velocity_rad_s, "rad/s", hi=MAX_VELOCITY_RAD_S)
    t_hold = _range("hold_s", hold_s, 0.0, MAX_DURATION_S, "s")
    t_settle = _range("settle_s", settle_s, 0.0, MAX_DURATION_S, "s")
    if not return_to_start and t_settle != 0.0:
        raise ValueError(
            f"settle_s {t_settle:g} s is out of range; allowed settle_s = 0 s when "
            f"return_to_start is False"
        )
    distance = abs(a)
    edge = _range("edge_s", edge_s, 0.0, distance / v, "s")
    dt = _check_dt(dt_s)

    ramp_s = distance / v + edge
    back_start_s = ramp_s + t_hold
    total_s = back_start_s + (ramp_s + t_settle if return_to_start else 0.0)
    n = math.ceil(total_s / dt - _WHOLE_TOL) + 1
    _check_samples("ramp_and_hold", n)

    t = np.arange(n, dtype=np.float64) * dt
    pos, vel = _ramp_profile(t, distance, v, edge)
    if return_to_start:
        pos_back, vel_back = _ramp_profile(t - back_start_s, distance, v, edge)
        pos -= pos_back
        vel -= vel_back
    # The last sample may sit up to _WHOLE_TOL samples before the end (rounding of the sample
    # count), and the return leaves a residue of about 1e-16: pin the final value.
    pos[-1] = 0.0 if return_to_start else distance
    vel[-1] = 0.0
    sign = math.copysign(1.0, a)
    return sign * pos, sign * vel


# --------------------------------------------------------------------------------------------
# Fades and constant segments


def fade(
    signal: ArrayLike, fade_in_s: float, fade_out_s: float, *, dt_s: float = DT_S
) -> FloatArray:
    """Apply a raised-cosine fade-in and fade-out to a signal; returns a new array.

    The weight is ``(1 - cos(pi t / T_in)) / 2`` for ``t < T_in`` (0 at the first sample), 1 in
    the middle (those samples are copied unchanged), and the mirror image over the last
    ``T_out`` seconds (0 at the last sample). Time runs along axis 0, so a ``(samples,
    joints)`` array fades all joints together.

    Parameters
    ----------
    signal : array_like
        Finite samples, time along axis 0, at least 2 samples.
    fade_in_s, fade_out_s : float
        Fade durations in s, ``>= 0``, together at most the signal's duration
        ``(samples - 1) dt``. Any duration works, not only whole samples.
    dt_s : float
        Sample period in s.
    """
    u = np.array(signal, dtype=np.float64)  # a copy
    if u.ndim == 0 or u.shape[0] < 2:
        raise ValueError(
            f"signal of shape {u.shape} is too short; allowed >= 2 samples along axis 0"
        )
    if not np.all(np.isfinite(u)):
        raise ValueError("signal contains NaN or inf; allowed finite samples only")
    dt = _check_dt(dt_s)
    duration = (u.shape[0] - 1) * dt
    t_in = _range("fade_in_s", fade_in_s, 0.0, duration, "s")
    t_out = _range("fade_out_s", fade_out_s, 0.0, duration - t_in, "s")

    t = np.arange(u.shape[0], dtype=np.float64) * dt
    weight = np.ones_like(t)
    if t_in > 0.0:
        m = t < t_in
        weight[m] = 0.5 * (1.0 - np.cos(math.pi * t[m] / t_in))
    if t_out > 0.0:
        to_end = duration - t
        m = to_end < t_out
        weight[m] *= 0.5 * (1.0 - np.cos(math.pi * to_end[m] / t_out))
    weight_shape = (-1,) + (1,) * (u.ndim - 1)
    return u * weight.reshape(weight_shape)


def hold(value: float, duration_s: float, *, dt_s: float = DT_S) -> FloatArray:
    """Constant ``value`` for ``duration_s`` seconds: ``duration_s / dt`` samples.

    Parameters
    ----------
    value : float
        The value held, finite, in the signal's unit.
    duration_s : float
        Duration in s, a whole number of samples, ``0 <= duration_s <= MAX_DURATION_S``
        (0 gives an empty array).
    dt_s : float
        Sample period in s.
    """
    x = _with_range(check_finite, "allowed any finite number", "value", value)
    n = whole_samples("duration_s", duration_s, dt_s)
    return np.full(n, x, dtype=np.float64)


def rest(duration_s: float, *, dt_s: float = DT_S) -> FloatArray:
    """Zeros for ``duration_s`` seconds (no perturbation); see :func:`hold`."""
    return hold(0.0, duration_s, dt_s=dt_s)
