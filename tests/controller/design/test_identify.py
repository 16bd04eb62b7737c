"""Tests of the system identification helpers (controller.design.identify) on systems with known
answers: an ARX system, an FIR filter, a first-order low-pass and a pure delay.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.design.identify import FrequencyResponse, arx_fit, bandwidths, periodic_frf
from controller.device import DT_S
from controller.protocols.signals import prbs

# A stable ARX system: y(t) - 1.5 y(t-1) + 0.7 y(t-2) = 0.5 u(t-3) + 0.25 u(t-4)
A_TRUE = np.array([1.0, -1.5, 0.7])
B_TRUE = np.array([0.5, 0.25])
NK_TRUE = 3


def _arx_data(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    u = np.random.default_rng(seed).normal(size=n)
    num = np.concatenate([np.zeros(NK_TRUE), B_TRUE])
    return u, scipy.signal.lfilter(num, A_TRUE, u)


def _line_freqs(nbits: int = 14) -> np.ndarray:
    """The lines of an ``nbits`` PRBS period at 1 kHz, up to Nyquist."""
    n = 2**nbits - 1
    return np.arange(1, n // 2 + 1) / (n * DT_S)


# -------------------------------------------------------------------------------------- ARX


def test_arx_fit_recovers_a_known_system_from_noise_free_data() -> None:
    u, y = _arx_data()
    model = arx_fit(u, y, na=2, nb=2, nk=NK_TRUE, dt_s=DT_S)
    np.testing.assert_allclose(model.a, A_TRUE, atol=1e-9)
    np.testing.assert_allclose(model.b, B_TRUE, atol=1e-9)
    assert model.nk == NK_TRUE
    assert model.fit_pct == pytest.approx(100.0, abs=1e-6)


def test_arx_fit_with_the_wrong_delay_fits_worse() -> None:
    u, y = _arx_data()
    right = arx_fit(u, y, na=2, nb=2, nk=NK_TRUE, dt_s=DT_S)
    wrong = arx_fit(u, y, na=2, nb=2, nk=1, dt_s=DT_S)
    assert wrong.fit_pct < right.fit_pct - 1.0


def test_arx_transfer_function_with_and_without_the_delay() -> None:
    u, y = _arx_data()
    model = arx_fit(u, y, na=2, nb=2, nk=NK_TRUE, dt_s=DT_S)
    z = np.exp(2j * math.pi * np.array([3.0, 40.0, 170.0]) * DT_S)
    zi = 1.0 / z
    rational = (B_TRUE[0] + B_TRUE[1] * zi) / (1 + A_TRUE[1] * zi + A_TRUE[2] * zi**2)
    full = np.asarray(model.transfer_function()(z)).ravel()
    np.testing.assert_allclose(full, zi**NK_TRUE * rational, rtol=1e-8)
    undelayed = np.asarray(model.transfer_function(include_delay=False)(z)).ravel()
    np.testing.assert_allclose(undelayed, zi * rational, rtol=1e-8)


def test_arx_fit_refuses_bad_arguments() -> None:
    u, y = _arx_data(200)
    with pytest.raises(ValueError, match="na"):
        arx_fit(u, y, na=0, nb=2, nk=1, dt_s=DT_S)
    with pytest.raises(ValueError, match="equal length"):
        arx_fit(u, y[:-1], na=2, nb=2, nk=1, dt_s=DT_S)
    with pytest.raises(ValueError, match="too few"):
        arx_fit(u[:30], y[:30], na=2, nb=2, nk=1, dt_s=DT_S)


# --------------------------------------------------------------------------- periodic FRF


def test_periodic_frf_of_a_fir_filter_driven_by_a_prbs() -> None:
    nbits = 10
    n = 2**nbits - 1
    taps = np.array([0.4, 0.3, -0.2, 0.1, 0.05])
    u = prbs(nbits, 1.0, periods=4)
    y = scipy.signal.lfilter(taps, [1.0], u)
    frf = periodic_frf(u, y, n, DT_S, skip_periods=1)
    # every PRBS line is excited: k / (N dt), k = 1 .. N // 2
    np.testing.assert_allclose(frf.freqs_hz, np.arange(1, n // 2 + 1) / (n * DT_S))
    w = 2 * math.pi * frf.freqs_hz * DT_S
    expected = np.exp(-1j * np.outer(w, np.arange(taps.size))) @ taps
    np.testing.assert_allclose(frf.response, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(frf.coherence, 1.0, atol=1e-9)


def test_periodic_frf_coherence_drops_with_output_noise() -> None:
    nbits = 10
    n = 2**nbits - 1
    u = prbs(nbits, 1.0, periods=6)
    y = scipy.signal.lfilter([0.5, 0.5], [1.0], u)
    y = y + np.random.default_rng(1).normal(0.0, 1.0, y.size)
    frf = periodic_frf(u, y, n, DT_S, skip_periods=1)
    assert float(np.mean(frf.coherence)) < 0.9
    assert np.all(frf.coherence <= 1.0 + 1e-12)


def test_periodic_frf_needs_two_periods() -> None:
    u = prbs(6, 1.0, periods=2)
    with pytest.raises(ValueError, match="2 whole periods"):
        periodic_frf(u, u, 63, DT_S, skip_periods=1)


# ------------------------------------------------------------------------------ bandwidths


@pytest.mark.parametrize("bins_per_decade", [40, None])
@pytest.mark.parametrize("corner_hz", [20.0, 55.0, 130.0])
def test_bandwidth_of_a_first_order_low_pass_is_its_corner(
    corner_hz: float, bins_per_decade: int | None
) -> None:
    f = _line_freqs()
    h = 1.0 / (1.0 + 1j * f / corner_hz)
    bw = bandwidths(FrequencyResponse(f, h, np.ones(f.size)), bins_per_decade=bins_per_decade)
    assert bw["bandwidth_3db_hz"] == pytest.approx(corner_hz, rel=0.02)
    assert bw["bandwidth_90deg_hz"] is None  # a first-order lag never reaches -90 deg


@pytest.mark.parametrize("bins_per_decade", [40, None])
@pytest.mark.parametrize("delay_s", [0.002, 0.005, 0.010])
def test_bandwidth_of_a_pure_delay_is_its_minus_90_deg_point(
    delay_s: float, bins_per_decade: int | None
) -> None:
    f = _line_freqs()
    h = np.exp(-2j * math.pi * f * delay_s)
    bw = bandwidths(FrequencyResponse(f, h, np.ones(f.size)), bins_per_decade=bins_per_decade)
    assert bw["bandwidth_90deg_hz"] == pytest.approx(1.0 / (4.0 * delay_s), rel=0.02)
    assert bw["bandwidth_3db_hz"] is None  # its gain is flat


def test_bandwidths_of_a_low_pass_with_delay_measured_through_periodic_frf() -> None:
    # a discrete first-order low-pass (corner 50 Hz) behind a 3-tick delay, identified with a
    # PRBS: both readings come out where the known response puts them
    nbits = 12
    n = 2**nbits - 1
    corner_hz = 50.0
    a = math.exp(-2 * math.pi * corner_hz * DT_S)
    u = prbs(nbits, 1.0, periods=3)
    y = scipy.signal.lfilter([0.0, 0.0, 0.0, 1.0 - a], [1.0, -a], u)
    bw = bandwidths(periodic_frf(u, y, n, DT_S, skip_periods=1))
    f = np.linspace(1.0, 400.0, 400_000)
    zi = np.exp(-2j * math.pi * f * DT_S)
    h = (1.0 - a) * zi**3 / (1.0 - a * zi)
    f3 = float(f[np.argmax(np.abs(h) < 1 / math.sqrt(2))])
    f90 = float(f[np.argmax(np.unwrap(np.angle(h)) < -math.pi / 2)])
    assert bw["bandwidth_3db_hz"] == pytest.approx(f3, rel=0.03)
    assert bw["bandwidth_90deg_hz"] == pytest.approx(f90, rel=0.03)
