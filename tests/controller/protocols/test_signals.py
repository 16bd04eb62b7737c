"""Tests of controller.protocols.signals: reference and perturbation signal generators."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.device import DT_S
from controller.protocols import signals
from controller.protocols.signals import (
    MAX_AMPLITUDE_RAD,
    crest_factor,
    cycloid,
    cycloid_peak_acceleration,
    cycloid_peak_velocity,
    cycloid_period_for_velocity,
    fade,
    hold,
    mls_bits,
    multisine,
    multisine_lines_hz,
    prbs,
    prbs_band_hz,
    ramp_and_hold,
    rest,
)

FAST = settings(max_examples=40, deadline=None)


# ------------------------------------------------------------------------------------- PRBS


@pytest.mark.parametrize("nbits", [2, 5, 10, 14])
@pytest.mark.parametrize("bit_samples", [1, 3])
def test_prbs_period_is_2n_minus_1_bits(nbits: int, bit_samples: int) -> None:
    n_bits = 2**nbits - 1
    period_len = n_bits * bit_samples
    u = prbs(nbits, 1.0, bit_period_s=bit_samples * DT_S, periods=3)
    assert u.shape == (3 * period_len,)
    np.testing.assert_array_equal(u[:period_len], u[period_len : 2 * period_len])
    np.testing.assert_array_equal(u[:period_len], u[2 * period_len :])
    bits = u[:period_len:bit_samples]
    # Each bit is held for bit_samples samples.
    np.testing.assert_array_equal(np.repeat(bits, bit_samples), u[:period_len])
    # A maximum-length sequence has 2^(n-1) ones and 2^(n-1) - 1 zeros.
    assert np.count_nonzero(bits > 0) == 2 ** (nbits - 1)
    # No shorter period: the sequence differs from every cyclic shift of itself.
    if nbits <= 10:
        for shift in range(1, n_bits):
            assert not np.array_equal(bits, np.roll(bits, shift))


@FAST
@given(
    nbits=st.integers(2, 12),
    amplitude=st.floats(1e-3, 100.0),
    bit_samples=st.integers(1, 4),
)
def test_prbs_values_are_exactly_plus_minus_amplitude(
    nbits: int, amplitude: float, bit_samples: int
) -> None:
    u = prbs(nbits, amplitude, bit_period_s=bit_samples * DT_S)
    assert u.dtype == np.float64
    assert set(np.unique(u).tolist()) == {-amplitude, amplitude}


def test_prbs_spectrum_is_flat_on_lines_with_small_dc() -> None:
    nbits, amplitude = 10, 2.0
    n_bits = 2**nbits - 1
    u = prbs(nbits, amplitude)
    spectrum = np.abs(np.fft.rfft(u))
    lines = spectrum[1:]
    # One bit per sample: every line k/(N Ts) has the same magnitude A sqrt(N + 1).
    np.testing.assert_allclose(lines, amplitude * math.sqrt(n_bits + 1), rtol=1e-9)
    # DC is the mean A/N times N samples: far below the lines.
    assert spectrum[0] == pytest.approx(amplitude, rel=1e-9)
    assert spectrum[0] < 0.05 * lines.min()


def test_prbs_held_bits_follow_sinc_envelope_on_lines_k_over_n_ts() -> None:
    nbits, bit_samples = 8, 4
    n_bits = 2**nbits - 1
    bit_period_s = bit_samples * DT_S
    u = prbs(nbits, 1.0, bit_period_s=bit_period_s)
    freqs = np.fft.rfftfreq(u.size, DT_S)
    f0, f_useful = prbs_band_hz(nbits, bit_period_s)
    # The FFT bins of one period are exactly the lines k / (N Ts).
    assert freqs[1] == pytest.approx(f0, rel=1e-12)
    assert f_useful == pytest.approx(0.5 / bit_period_s)
    spectrum = np.abs(np.fft.rfft(u))
    k = np.arange(spectrum.size)
    # Zero-order hold of the bits: |sin(pi k / N) / (m sin(pi k / (N m)))|.
    with np.errstate(invalid="ignore", divide="ignore"):
        envelope = np.abs(
            np.sin(np.pi * k / n_bits) / (bit_samples * np.sin(np.pi * k / (n_bits * bit_samples)))
        )
    off_null = (k > 0) & (k % n_bits != 0)
    flattened = spectrum[off_null] / envelope[off_null]
    np.testing.assert_allclose(flattened, flattened[0], rtol=1e-8)
    # The envelope's nulls at multiples of 1/Ts carry no energy.
    nulls = (k > 0) & (k % n_bits == 0)
    assert np.all(spectrum[nulls] < 1e-9 * flattened[0])


@pytest.mark.parametrize("nbits", range(2, 21))
def test_mls_bits_is_scipys_maximum_length_sequence(nbits: int) -> None:
    import scipy.signal

    expected, _ = scipy.signal.max_len_seq(nbits)
    bits = mls_bits(nbits)
    assert bits.dtype == np.bool_
    np.testing.assert_array_equal(bits, expected.astype(bool))
    # A maximum-length sequence: one more one than zeros per period.
    assert int(bits.sum()) == 2 ** (nbits - 1)


@pytest.mark.parametrize("nbits", [1, 21, 14.5, True])
def test_mls_bits_refuses_a_register_length_outside_2_to_20(nbits: Any) -> None:
    with pytest.raises((ValueError, TypeError), match="nbits"):
        mls_bits(nbits)


def test_prbs_band_of_the_paper() -> None:
    f0, f_max = prbs_band_hz(14, 1e-3)
    assert f0 == pytest.approx(1.0 / 16.383)
    assert round(f0 * 1000) == 61  # 61 mHz
    assert f_max == pytest.approx(500.0)


# ------------------------------------------------------------------------------------- Cycloid


@pytest.mark.parametrize("amplitude_rad", [1.3, -0.7, 0.05])
def test_cycloid_endpoints_and_length(amplitude_rad: float) -> None:
    pos, vel = cycloid(amplitude_rad, 0.4)
    assert pos.shape == vel.shape == (401,)
    assert pos[0] == 0.0
    assert vel[0] == 0.0
    assert pos[-1] == amplitude_rad
    assert vel[-1] == 0.0
    steps = np.diff(pos) * np.sign(amplitude_rad)
    assert np.all(steps >= 0.0)  # monotonic towards the target


def test_cycloid_peak_velocity_at_half_period() -> None:
    h, T = 1.3, 0.4
    pos, vel = cycloid(h, T)
    i_peak = int(np.argmax(np.abs(vel)))
    assert i_peak == 200
    assert vel[i_peak] == pytest.approx(2 * h / T, rel=1e-12)
    assert cycloid_peak_velocity(h, T) == pytest.approx(vel[i_peak], rel=1e-12)
    assert pos[i_peak] == pytest.approx(h / 2, rel=1e-12)
    accel = np.gradient(vel, DT_S)
    assert int(np.argmax(accel)) == pytest.approx(100, abs=1)
    assert accel.max() == pytest.approx(cycloid_peak_acceleration(h, T), rel=1e-3)


def test_cycloid_period_for_velocity_matches_abstract() -> None:
    assert cycloid_period_for_velocity(1.3, 6.5) == pytest.approx(0.4)
    # Rounded up to whole samples, the peak never exceeds the requested speed.
    period_s = cycloid_period_for_velocity(1.0, 3.0, dt_s=DT_S)
    assert period_s == pytest.approx(0.667)
    _, vel = cycloid(1.0, period_s)
    assert np.abs(vel).max() <= 3.0
    assert np.abs(vel).max() > 2.99
    assert cycloid_period_for_velocity(-1.0, 3.0) == pytest.approx(2.0 / 3.0)


@FAST
@given(
    amplitude_rad=st.floats(-MAX_AMPLITUDE_RAD, MAX_AMPLITUDE_RAD).filter(lambda h: abs(h) > 1e-3),
    n=st.integers(2, 3000),
)
def test_cycloid_velocity_is_derivative_of_position(amplitude_rad: float, n: int) -> None:
    T = n * DT_S
    pos, vel = cycloid(amplitude_rad, T)
    assert pos.shape == (n + 1,)
    assert pos[-1] == amplitude_rad
    central = (pos[2:] - pos[:-2]) / (2 * DT_S)
    # Central-difference error <= dt^2 / 6 max|s'''|, with max|s'''| = |h| (2 pi / T)^2 / T.
    bound = DT_S**2 / 6 * abs(amplitude_rad) * (2 * math.pi / T) ** 2 / T
    assert np.max(np.abs(central - vel[1:-1])) <= 1.01 * bound + 1e-9
    # The integral of the velocity (trapezoid rule) gives the amplitude.
    assert np.trapezoid(vel, dx=DT_S) == pytest.approx(amplitude_rad, rel=1e-6, abs=1e-12)


def test_cycloid_respects_dt_s() -> None:
    pos, vel = cycloid(1.0, 0.5, dt_s=0.01)
    assert pos.shape == (51,)
    assert vel[25] == pytest.approx(4.0)


@given(n=st.integers(2, 5000))
@settings(max_examples=40, deadline=None)
def test_cycloid_shape_runs_from_0_to_1_and_its_rate_integrates_to_1(n: int) -> None:
    fraction, rate = signals.cycloid_shape(n)
    assert fraction.shape == rate.shape == (n + 1,)
    assert fraction[0] == 0.0 and fraction[-1] == 1.0
    assert rate[0] == 0.0 and rate[-1] == 0.0
    assert np.all(np.diff(fraction) >= 0)  # never moves back
    assert np.max(rate) <= 2.0 and (n % 2 or rate[n // 2] == pytest.approx(2.0))
    assert np.trapezoid(rate, dx=1.0 / n) == pytest.approx(1.0, rel=1e-9)
    # it is the cycloid of amplitude 1 over n samples of 1 s
    pos, vel = cycloid(1.0, float(n), dt_s=1.0) if n <= 3600 else (fraction, rate / n)
    np.testing.assert_allclose(pos, fraction, atol=1e-12)
    np.testing.assert_allclose(vel, rate / n, atol=1e-12)


@pytest.mark.parametrize("n", [1, 0, -3, 2.5, True, 2**25 + 1])
def test_cycloid_shape_refuses_a_bad_step_count_naming_it(n: Any) -> None:
    with pytest.raises(ValueError, match=r"n .* is not allowed; allowed: an integer, 2 <= n"):
        signals.cycloid_shape(n)


# ------------------------------------------------------------------------------------- Multisine


def _line_bins(u: np.ndarray, lines_hz: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    return np.rint(lines_hz * u.size * dt_s).astype(int)


@pytest.mark.parametrize("phase", ["schroeder", "random"])
def test_multisine_energy_only_on_chosen_lines(phase: str) -> None:
    f_min, f_max, T = 3.0, 40.0, 2.0
    u = multisine(f_min, f_max, T, rms=1.0, phase=phase, seed=7)  # type: ignore[arg-type]
    lines = multisine_lines_hz(f_min, f_max, T)
    assert lines[0] == pytest.approx(f_min)
    assert lines[-1] == pytest.approx(f_max)
    np.testing.assert_allclose(np.diff(lines), 1 / T)
    spectrum = np.fft.rfft(u)
    bins = _line_bins(u, lines)
    on = np.zeros(spectrum.size, dtype=bool)
    on[bins] = True
    line_amplitude = 2 * np.abs(spectrum[on]) / u.size
    # Flat: every chosen line has the same amplitude A = rms sqrt(2 / F).
    np.testing.assert_allclose(line_amplitude, math.sqrt(2 / lines.size), rtol=1e-9)
    assert np.max(np.abs(spectrum[~on])) < 1e-9 * np.abs(spectrum[on]).min()


def test_multisine_schroeder_phases_follow_formula() -> None:
    u = multisine(1.0, 20.0, 1.0, rms=1.0)
    lines = multisine_lines_hz(1.0, 20.0, 1.0)
    F = lines.size
    i = np.arange(1, F + 1)
    expected = -np.pi * i * (i - 1) / F
    measured = np.angle(np.fft.rfft(u)[_line_bins(u, lines)])
    np.testing.assert_allclose(np.angle(np.exp(1j * (measured - expected))), 0.0, atol=1e-9)


@FAST
@given(
    k_lo=st.integers(1, 50),
    width=st.integers(1, 100),
    level=st.floats(0.01, 50.0),
    use_rms=st.booleans(),
    phase=st.sampled_from(["schroeder", "random"]),
)
def test_multisine_meets_requested_rms_or_peak(
    k_lo: int, width: int, level: float, use_rms: bool, phase: Any
) -> None:
    T = 1.0
    kwargs: dict[str, Any] = {"rms": level} if use_rms else {"peak": level}
    u = multisine(k_lo / T, (k_lo + width) / T, T, phase=phase, seed=3, **kwargs)
    assert u.shape == (1000,)
    if use_rms:
        assert math.sqrt(np.mean(u**2)) == pytest.approx(level, rel=1e-9)
    else:
        assert np.max(np.abs(u)) == pytest.approx(level, rel=1e-12)
    assert abs(np.mean(u)) < 1e-9 * level  # no DC


def test_schroeder_crest_factor_below_random_phases() -> None:
    args = (1.0, 50.0, 1.0)
    schroeder_cf = crest_factor(multisine(*args, rms=1.0))
    random_cf = [crest_factor(multisine(*args, rms=1.0, phase="random", seed=s)) for s in range(12)]
    assert schroeder_cf < min(random_cf)
    assert schroeder_cf < 0.75 * float(np.median(random_cf))


def test_multisine_random_phases_are_deterministic_for_a_seed() -> None:
    a = multisine(2.0, 30.0, 1.0, peak=1.0, phase="random", seed=42)
    b = multisine(2.0, 30.0, 1.0, peak=1.0, phase="random", seed=42)
    c = multisine(2.0, 30.0, 1.0, peak=1.0, phase="random", seed=43)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_multisine_periods_repeat_and_nyquist_line_left_out() -> None:
    one = multisine(5.0, 20.0, 0.2, rms=0.5)
    three = multisine(5.0, 20.0, 0.2, rms=0.5, periods=3)
    np.testing.assert_array_equal(three, np.tile(one, 3))
    lines = multisine_lines_hz(400.0, 500.0, 0.1)
    assert lines[-1] == pytest.approx(490.0)
    lines_coarse = multisine_lines_hz(0.0, 25.0, 0.2, dt_s=0.02)
    assert lines_coarse[0] == pytest.approx(5.0)  # DC is never a line
    assert lines_coarse[-1] == pytest.approx(20.0)  # 25 Hz is Nyquist at dt 0.02 s


def test_crest_factor_of_known_signals() -> None:
    t = np.arange(1000) * DT_S
    assert crest_factor(np.sin(2 * np.pi * 5 * t)) == pytest.approx(math.sqrt(2), rel=1e-9)
    assert crest_factor(prbs(6, 3.0)) == pytest.approx(1.0)
    assert crest_factor([0.0, 0.0, 0.0, 4.0]) == pytest.approx(2.0)


# ------------------------------------------------------------------------------------- Ramp


@pytest.mark.parametrize("velocity", [5.0, 6.5, 20.0])
def test_ramp_and_hold_velocity_and_amplitude(velocity: float) -> None:
    amplitude, hold_s, settle_s = 1.3, 0.5, 0.25
    pos, vel = ramp_and_hold(amplitude, velocity, hold_s, settle_s=settle_s)
    ramp_s = amplitude / velocity
    total_s = 2 * ramp_s + hold_s + settle_s
    assert pos.shape == vel.shape == (math.ceil(total_s / DT_S - 1e-6) + 1,)
    assert pos[0] == 0.0
    assert pos[-1] == 0.0
    assert pos.max() == pytest.approx(amplitude)
    assert set(np.unique(vel).tolist()) <= {-velocity, 0.0, velocity}
    # The ramp lasts amplitude / velocity: the velocity is non-zero for that long each way.
    assert np.count_nonzero(vel > 0) * DT_S == pytest.approx(ramp_s, abs=DT_S)
    assert np.count_nonzero(vel < 0) * DT_S == pytest.approx(ramp_s, abs=DT_S)
    at_hold = (np.arange(pos.size) * DT_S > ramp_s + DT_S) & (
        np.arange(pos.size) * DT_S < ramp_s + hold_s
    )
    np.testing.assert_array_equal(pos[at_hold], amplitude)


def test_ramp_forward_difference_equals_velocity_on_grid_aligned_ramp() -> None:
    pos, vel = ramp_and_hold(-1.0, 5.0, 0.3, settle_s=0.1)  # 0.2 s ramps: whole samples
    forward = np.diff(pos) / DT_S
    np.testing.assert_allclose(forward, vel[:-1], atol=1e-9)
    assert pos.min() == pytest.approx(-1.0)


def test_ramp_with_edges_keeps_speed_and_amplitude_and_is_continuous() -> None:
    amplitude, velocity, edge_s = 0.8, 8.0, 0.04
    pos, vel = ramp_and_hold(amplitude, velocity, 0.2, edge_s=edge_s, return_to_start=False)
    ramp_s = amplitude / velocity + edge_s
    assert pos.shape == (math.ceil((ramp_s + 0.2) / DT_S - 1e-6) + 1,)
    assert pos[-1] == amplitude
    assert vel.max() == pytest.approx(velocity)
    assert vel[0] == 0.0
    peak_accel = math.pi * velocity / (2 * edge_s)
    assert np.max(np.abs(np.diff(vel))) <= 1.001 * peak_accel * DT_S
    # Raised-cosine edge; the central difference is low by about (pi dt / edge)^2 / 6 = 1e-3.
    assert np.gradient(vel, DT_S).max() == pytest.approx(peak_accel, rel=2e-3)
    central = (pos[2:] - pos[:-2]) / (2 * DT_S)
    # Central-difference error <= dt^2 / 6 max|p'''|, that is (velocity / 2) (pi / edge)^2.
    bound = DT_S**2 / 6 * 0.5 * velocity * (math.pi / edge_s) ** 2
    assert np.max(np.abs(central - vel[1:-1])) <= 1.01 * bound


@FAST
@given(
    amplitude=st.floats(-2.0, 2.0).filter(lambda a: abs(a) > 0.01),
    velocity=st.floats(0.5, 20.0),
    edge_frac=st.floats(0.0, 1.0),
    back=st.booleans(),
)
def test_ramp_integral_of_velocity_is_amplitude(
    amplitude: float, velocity: float, edge_frac: float, back: bool
) -> None:
    edge_s = edge_frac * abs(amplitude) / velocity
    pos, vel = ramp_and_hold(amplitude, velocity, 0.05, edge_s=edge_s, return_to_start=back)
    final = 0.0 if back else amplitude
    assert pos[0] == 0.0
    assert pos[-1] == final
    assert np.all(np.isfinite(pos))
    assert np.max(np.abs(pos)) <= abs(amplitude) * (1 + 1e-12)
    assert np.max(np.abs(vel)) <= velocity * (1 + 1e-12)
    # Sum of velocity samples (forward Euler) reproduces the displacement to within one sample
    # per ramp edge.
    assert abs(np.sum(vel) * DT_S - final) <= (2 if back else 1) * velocity * DT_S * (1 + 1e-9)
    if not back:
        assert np.all(np.diff(pos) * math.copysign(1, amplitude) >= -1e-15)


# ------------------------------------------------------------------------------------- Fade


def test_fade_shape_and_untouched_middle() -> None:
    rng = np.random.default_rng(0)
    u = rng.normal(size=1001)
    original = u.copy()
    out = fade(u, 0.2, 0.1)
    np.testing.assert_array_equal(u, original)  # input unchanged
    assert out is not u
    ramp = fade(np.ones(1001), 0.2, 0.1)
    assert ramp[0] == 0.0
    assert ramp[-1] == 0.0
    assert ramp[100] == pytest.approx(0.5)  # half way into the fade-in
    assert ramp[950] == pytest.approx(0.5)  # half way into the fade-out
    t = np.arange(200) * DT_S
    np.testing.assert_allclose(ramp[:200], 0.5 * (1 - np.cos(np.pi * t / 0.2)))
    assert np.all(np.diff(ramp[:201]) > 0)
    np.testing.assert_array_equal(out[200:901], u[200:901])


def test_fade_two_dimensional_and_zero_length() -> None:
    u = np.ones((101, 4))
    out = fade(u, 0.05, 0.0)
    np.testing.assert_array_equal(out[:, 0], out[:, 3])
    assert out[0, 2] == 0.0
    assert out[-1, 2] == 1.0
    np.testing.assert_array_equal(fade(u, 0.0, 0.0), u)


def test_hold_and_rest_lengths_add_up() -> None:
    pos, _ = cycloid(0.5, 0.3)
    seq = np.concatenate([rest(0.2), pos, hold(0.5, 0.4)])
    assert seq.size == 200 + 301 + 400
    assert np.all(seq[:200] == 0.0)
    assert np.all(seq[-400:] == 0.5)
    assert hold(1.0, 0.0).size == 0
    assert rest(1.0, dt_s=0.01).size == 100


# ------------------------------------------------------------------------------------- Errors

NAN = float("nan")

BAD_ARGUMENTS: list[tuple[str, Callable[[], object], str, str]] = [
    # (case, call, message starts with, allowed-range fragment)
    ("cycloid negative period", lambda: cycloid(1.0, -0.4), "period_s -0.4 s", "<= 3600 s"),
    ("cycloid zero amplitude", lambda: cycloid(0.0, 0.4), "amplitude_rad 0 rad", "0 < |"),
    ("cycloid amplitude NaN", lambda: cycloid(NAN, 0.4), "amplitude_rad nan", "2.35619 rad"),
    ("cycloid amplitude too big", lambda: cycloid(3.0, 0.4), "amplitude_rad 3 rad", "2.35619"),
    ("cycloid period NaN", lambda: cycloid(1.0, NAN), "period_s nan", "0.002 <= period_s"),
    ("cycloid one sample", lambda: cycloid(1.0, 0.001), "period_s 0.001 s", "0.002 <="),
    ("cycloid non-whole period", lambda: cycloid(1.0, 0.4005), "period_s 0.4005 s", "multiple"),
    ("cycloid dt zero", lambda: cycloid(1.0, 0.4, dt_s=0.0), "dt_s 0 s", "0 < dt_s <= 1 s"),
    ("peak velocity period 0", lambda: cycloid_peak_velocity(1.0, 0.0), "period_s 0 s", "0 <"),
    (
        "period for zero velocity",
        lambda: cycloid_period_for_velocity(1.3, 0.0),
        "max_velocity_rad_s 0 rad/s",
        "<= 20 rad/s",
    ),
    (
        "period for velocity too high",
        lambda: cycloid_period_for_velocity(1.3, 25.0),
        "max_velocity_rad_s 25 rad/s",
        "<= 20 rad/s",
    ),
    ("prbs nbits 1", lambda: prbs(1, 1.0), "nbits 1", "2 <= nbits <= 20"),
    ("prbs nbits 21", lambda: prbs(21, 1.0), "nbits 21", "2 <= nbits <= 20"),
    ("prbs nbits 2.5", lambda: prbs(2.5, 1.0), "nbits 2.5", "2-20"),  # type: ignore[arg-type]
    ("prbs nbits NaN", lambda: prbs(NAN, 1.0), "nbits nan", "2-20"),  # type: ignore[arg-type]
    ("prbs zero amplitude", lambda: prbs(5, 0.0), "amplitude 0", "0 < amplitude"),
    ("prbs amplitude NaN", lambda: prbs(5, NAN), "amplitude nan", "0 < amplitude"),
    (
        "prbs non-integer bit period",
        lambda: prbs(5, 1.0, bit_period_s=0.0015),
        "bit_period_s 0.0015 s",
        "multiple of dt_s 0.001 s",
    ),
    (
        "prbs zero bit period",
        lambda: prbs(5, 1.0, bit_period_s=0.0),
        "bit_period_s 0 s",
        "0.001 <= bit_period_s",
    ),
    ("prbs zero periods", lambda: prbs(5, 1.0, periods=0), "periods 0", "1 <= periods"),
    (
        "prbs band negative bit period",
        lambda: prbs_band_hz(14, -1.0),
        "bit_period_s -1 s",
        "0 < bit_period_s",
    ),
    (
        "multisine band above Nyquist",
        lambda: multisine(1.0, 600.0, 1.0, rms=1.0),
        "f_max_hz 600 Hz",
        "<= 500 Hz",
    ),
    (
        "multisine f_min >= f_max",
        lambda: multisine(50.0, 10.0, 1.0, rms=1.0),
        "f_max_hz 10 Hz",
        "50 < f_max_hz",
    ),
    (
        "multisine f_min NaN",
        lambda: multisine(NAN, 10.0, 1.0, rms=1.0),
        "f_min_hz nan",
        "0 <= f_min_hz < 500 Hz",
    ),
    (
        "multisine no line in band",
        lambda: multisine(0.1, 0.5, 1.0, rms=1.0),
        "band 0.1-0.5 Hz",
        "multiple of 1/period_s = 1 Hz",
    ),
    (
        "multisine non-whole period",
        lambda: multisine(1.0, 10.0, 1.0005, rms=1.0),
        "period_s 1.0005 s",
        "multiple of dt_s",
    ),
    (
        "multisine negative period",
        lambda: multisine(1.0, 10.0, -1.0, rms=1.0),
        "period_s -1 s",
        "0.002 <= period_s",
    ),
    ("multisine negative rms", lambda: multisine(1.0, 10.0, 1.0, rms=-1.0), "rms -1", "0 < rms"),
    (
        "multisine rms and peak",
        lambda: multisine(1.0, 10.0, 1.0, rms=1.0, peak=1.0),
        "rms 1.0 and peak 1.0",
        "exactly one",
    ),
    (
        "multisine neither rms nor peak",
        lambda: multisine(1.0, 10.0, 1.0),
        "rms None and peak None",
        "exactly one",
    ),
    (
        "multisine unknown phase",
        lambda: multisine(1.0, 10.0, 1.0, rms=1.0, phase="chirp"),  # type: ignore[arg-type]
        "phase 'chirp'",
        "'schroeder' or 'random'",
    ),
    (
        "multisine negative seed",
        lambda: multisine(1.0, 10.0, 1.0, rms=1.0, phase="random", seed=-1),
        "seed -1",
        "0 <= seed",
    ),
    (
        "ramp zero velocity",
        lambda: ramp_and_hold(1.0, 0.0, 1.0),
        "velocity_rad_s 0 rad/s",
        "<= 20 rad/s",
    ),
    (
        "ramp velocity above cap",
        lambda: ramp_and_hold(1.0, 25.0, 1.0),
        "velocity_rad_s 25 rad/s",
        "<= 20 rad/s",
    ),
    (
        "ramp velocity NaN",
        lambda: ramp_and_hold(1.0, NAN, 1.0),
        "velocity_rad_s nan",
        "<= 20 rad/s",
    ),
    ("ramp zero amplitude", lambda: ramp_and_hold(0.0, 5.0, 1.0), "amplitude_rad 0 rad", "0 < |"),
    ("ramp negative hold", lambda: ramp_and_hold(1.0, 5.0, -1.0), "hold_s -1 s", "0 <= hold_s"),
    (
        "ramp edge too long",
        lambda: ramp_and_hold(1.0, 5.0, 1.0, edge_s=0.3),
        "edge_s 0.3 s",
        "edge_s <= 0.2 s",
    ),
    (
        "ramp settle without return",
        lambda: ramp_and_hold(1.0, 5.0, 1.0, return_to_start=False, settle_s=1.0),
        "settle_s 1 s",
        "settle_s = 0 s",
    ),
    ("fade in too long", lambda: fade(np.ones(101), 0.2, 0.0), "fade_in_s 0.2 s", "<= 0.1 s"),
    (
        "fades longer than signal together",
        lambda: fade(np.ones(101), 0.06, 0.06),
        "fade_out_s 0.06 s",
        "<= 0.04 s",
    ),
    ("fade negative", lambda: fade(np.ones(101), -0.01, 0.0), "fade_in_s -0.01 s", "0 <="),
    ("fade one sample", lambda: fade(np.ones(1), 0.0, 0.0), "signal of shape (1,)", ">= 2"),
    ("fade NaN signal", lambda: fade([0.0, NAN, 1.0], 0.0, 0.0), "signal contains NaN", "finite"),
    ("hold negative", lambda: hold(1.0, -1.0), "duration_s -1 s", "0 <= duration_s"),
    ("hold non-whole", lambda: hold(1.0, 0.0005), "duration_s 0.0005 s", "multiple of dt_s"),
    ("hold NaN value", lambda: hold(NAN, 1.0), "value nan", "finite"),
    ("rest NaN", lambda: rest(NAN), "duration_s nan", "0 <= duration_s <= 3600 s"),
    ("crest factor empty", lambda: crest_factor([]), "signal of 0 samples", ">= 1 sample"),
    ("crest factor zeros", lambda: crest_factor(np.zeros(5)), "signal rms 0", "rms > 0"),
]


@pytest.mark.parametrize(
    ("call", "starts", "allowed"),
    [pytest.param(c, s, a, id=case) for case, c, s, a in BAD_ARGUMENTS],
)
def test_bad_argument_message_names_value_and_range(
    call: Callable[[], object], starts: str, allowed: str
) -> None:
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(starts), message
    assert "allowed" in message, message
    assert allowed in message, message


def test_module_exports_exist() -> None:
    for name in signals.__all__:
        assert hasattr(signals, name), name
