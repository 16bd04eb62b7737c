"""Tests of the joint torque loop (controller.control.torque_loop): Eq. 12, the discretisation, the
Butterworth filter, the fused run-time Smith predictor, saturation, anti-windup and margins.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import control
import numpy as np
import pytest

from controller.control.torque_loop import SmithPredictorDesign, TorqueLoop
from controller.design.bench import default_design
from controller.design.torque_design import (
    LeadLagDesign,
    as_lti,
    build_design,
    butterworth2,
    design_margins,
    lead_lag,
)
from controller.device import DT_S, N_JOINTS

# Section IV-D of the paper: Ti = 8 ms, T = 69 ms, alpha = 0.15, k_i k = 60 mV/Nm, peak phase
# lead at 6 Hz.
PAPER_TI_S = 0.008
PAPER_T_S = 0.069
PAPER_ALPHA = 0.15
PAPER_GAIN_V_PER_NM = 0.060
PAPER_PEAK_LEAD_HZ = 6.0


def _freq_response(sys: control.LTI, freqs_hz: np.ndarray) -> np.ndarray:
    """Complex response of a continuous or discrete system at ``freqs_hz``."""
    w = 2j * math.pi * np.asarray(freqs_hz, dtype=float)
    x = np.exp(w * float(sys.dt)) if sys.isdtime(strict=True) else w
    num, den = control.tfdata(sys)
    return np.polyval(np.ravel(num[0][0]), x) / np.polyval(np.ravel(den[0][0]), x)


def _toy_plant() -> control.StateSpace:
    """A strictly proper, stable second-order plant (N m per V) that is not the identified one."""
    return control.ss(control.tf([0.0, 2.0, 1.5], [1.0, -1.6, 0.68], DT_S))


@pytest.fixture(scope="module")
def identified_plant() -> control.StateSpace:
    return as_lti(default_design().plant_estimate)


# ------------------------------------------------------------------------- lead-lag, Eq. 12


def test_default_lead_lag_parameters_are_the_papers() -> None:
    d = LeadLagDesign()
    assert d.lag_time_constant_s == PAPER_TI_S
    assert d.lead_time_constant_s == PAPER_T_S
    assert d.lead_ratio == PAPER_ALPHA
    assert d.gain_v_per_nm == PAPER_GAIN_V_PER_NM


def test_lead_lag_high_frequency_gain_is_ki_times_k() -> None:
    c = lead_lag(LeadLagDesign())
    gain = np.abs(_freq_response(c, np.array([1e4, 1e5])))
    np.testing.assert_allclose(gain, PAPER_GAIN_V_PER_NM, rtol=1e-3)


def test_lead_lag_low_frequency_is_an_integrator_of_gain_ki_k_alpha_over_ti() -> None:
    c = lead_lag(LeadLagDesign())
    f = np.array([1e-4, 1e-3])
    h = _freq_response(c, f)
    np.testing.assert_allclose(
        np.abs(h) * 2 * math.pi * f, PAPER_GAIN_V_PER_NM * PAPER_ALPHA / PAPER_TI_S, rtol=1e-3
    )
    np.testing.assert_allclose(np.angle(h, deg=True), -90.0, atol=0.05)


def test_lead_peak_phase_is_at_6_hz() -> None:
    design = LeadLagDesign()
    assert design.peak_lead_frequency_hz == pytest.approx(
        1.0 / (2 * math.pi * PAPER_T_S * math.sqrt(PAPER_ALPHA))
    )
    assert design.peak_lead_frequency_hz == pytest.approx(PAPER_PEAK_LEAD_HZ, abs=0.1)
    # the lead's own phase, with the lag part (known from Ti) taken out of Eq. 12, peaks there
    f = np.logspace(-1, 3, 20001)
    c = _freq_response(lead_lag(design), f)
    s = 2j * math.pi * f
    lag = (1 + s * PAPER_TI_S) / (s * PAPER_TI_S)
    lead_phase = np.angle(c / lag, deg=True)
    f_peak = float(f[np.argmax(lead_phase)])
    assert f_peak == pytest.approx(design.peak_lead_frequency_hz, rel=0.01)
    # alpha = 0.15 gives a maximum lead of asin((1 - a) / (1 + a))
    expected_lead_deg = math.degrees(math.asin((1 - PAPER_ALPHA) / (1 + PAPER_ALPHA)))
    assert float(np.max(lead_phase)) == pytest.approx(expected_lead_deg, abs=0.05)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"lead_ratio": 0.0},
        {"lead_ratio": 1.0},
        {"lag_time_constant_s": 0.0},
        {"lead_time_constant_s": -0.1},
        {"gain_v_per_nm": float("nan")},
    ],
)
def test_lead_lag_design_refuses_bad_values(kwargs: dict[str, float]) -> None:
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        LeadLagDesign(**kwargs)


# ---------------------------------------------------------------- discretisation and filter


def test_tustin_controller_matches_the_continuous_one_below_100_hz() -> None:
    design = build_design(_toy_plant(), delay_ticks=0)
    assert as_lti(design.controller).isdtime(strict=True)
    assert design.controller.dt == DT_S
    f = np.linspace(0.5, 100.0, 400)
    hc = _freq_response(lead_lag(LeadLagDesign()), f)
    hd = _freq_response(as_lti(design.controller), f)
    np.testing.assert_allclose(np.abs(hd) / np.abs(hc), 1.0, atol=0.01)
    np.testing.assert_allclose(np.angle(hd / hc, deg=True), 0.0, atol=1.0)
    # Tustin maps s = 0 to z = 1 (the integrator stays one) and the lead pole s = -1/(alpha T)
    # to (1 - h) / (1 + h), h = dt / (2 alpha T)
    poles = np.sort(np.real(control.poles(as_lti(design.controller))))
    h = DT_S / (2 * PAPER_ALPHA * PAPER_T_S)
    np.testing.assert_allclose(poles, sorted([(1 - h) / (1 + h), 1.0]), atol=1e-9)


def test_butterworth_is_minus_3_db_at_its_cutoff() -> None:
    f = butterworth2(100.0)
    h = _freq_response(f, np.array([0.1, 100.0, 1000.0]))
    assert abs(h[0]) == pytest.approx(1.0, abs=1e-6)
    assert 20 * math.log10(abs(h[1])) == pytest.approx(-3.0103, abs=1e-3)
    assert 20 * math.log10(abs(h[2])) == pytest.approx(-40.0, abs=0.1)  # second order
    # the discretised filter of the design: still about -3 dB at 100 Hz (Tustin warps a little)
    design = build_design(_toy_plant(), delay_ticks=0)
    hd = _freq_response(as_lti(design.filter), np.array([100.0]))
    assert 20 * math.log10(abs(hd[0])) == pytest.approx(-3.0, abs=0.5)


def test_build_refuses_a_continuous_or_proper_plant() -> None:
    with pytest.raises(ValueError, match="discrete"):
        build_design(control.ss(control.tf([1.0], [1.0, 1.0])), delay_ticks=0)
    with pytest.raises(ValueError, match="strictly proper"):
        build_design(control.ss(control.tf([1.0, 0.5], [1.0, -0.5], DT_S)), delay_ticks=0)
    with pytest.raises(ValueError, match="delay_ticks"):
        build_design(_toy_plant(), delay_ticks=-1)


# ------------------------------------------------------------ fused loop vs plain equations


class PlainSmithPredictor:
    """The Smith predictor of Fig. 9 evaluated step by step, as the equations read.

    tau0_hat = P_hat u; tau_hat = tau0_hat delayed d ticks; tau_d = F (tau - tau_hat);
    e = r - tau0_hat - tau_d; u = C e, limited to the valve range. ``anti_windup=False``
    integrates the controller state also while saturated (for comparison).
    """

    def __init__(self, design: SmithPredictorDesign, *, anti_windup: bool = True) -> None:
        def mats(sys: control.StateSpace) -> tuple[np.ndarray, ...]:
            return tuple(np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))

        self.c = mats(design.controller)
        self.p = mats(design.plant_estimate)
        self.f = mats(design.filter)
        self.d = design.delay_ticks
        self.limit = design.valve_limit_v
        self.anti_windup = anti_windup
        self.xc = np.zeros((self.c[0].shape[0], N_JOINTS))
        self.xp = np.zeros((self.p[0].shape[0], N_JOINTS))
        self.xf = np.zeros((self.f[0].shape[0], N_JOINTS))
        self.line = [np.zeros(N_JOINTS) for _ in range(self.d)]
        self.tau0_hat = np.zeros(N_JOINTS)

    def update(self, r: np.ndarray, tau: np.ndarray) -> np.ndarray:
        ac, bc, cc, dc = self.c
        ap, bp, cp, _ = self.p
        af, bf, cf, df = self.f
        tau0_hat = (cp @ self.xp)[0]
        tau_hat = self.line[0] if self.d > 0 else tau0_hat
        ed = tau - tau_hat
        tau_d = (cf @ self.xf)[0] + df[0, 0] * ed
        self.xf = af @ self.xf + np.outer(bf[:, 0], ed)
        e = r - tau0_hat - tau_d
        u = (cc @ self.xc)[0] + dc[0, 0] * e
        u_sat = np.clip(u, -self.limit, self.limit)
        xc_new = ac @ self.xc + np.outer(bc[:, 0], e)
        if self.anti_windup:
            hold = (u != u_sat) & (np.sign(e) == np.sign(u))
            xc_new[:, hold] = self.xc[:, hold]
        self.xc = xc_new
        self.xp = ap @ self.xp + np.outer(bp[:, 0], u_sat)
        if self.d > 0:
            self.line = [*self.line[1:], tau0_hat]
        self.tau0_hat = tau0_hat
        return u_sat


def _random_inputs(n: int, seed: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    r = np.cumsum(rng.normal(0.0, 0.3, (n, N_JOINTS)), axis=0)
    tau = r + rng.normal(0.0, 1.0, (n, N_JOINTS))
    yield from zip(r, tau, strict=True)


@pytest.mark.parametrize("delay_ticks", [0, 2])
@pytest.mark.parametrize("plant", ["identified", "toy"])
def test_fused_loop_equals_the_plain_smith_predictor(
    delay_ticks: int, plant: str, identified_plant: control.StateSpace
) -> None:
    p_hat = identified_plant if plant == "identified" else _toy_plant()
    design = build_design(p_hat, delay_ticks=delay_ticks, valve_limit_v=1e9)
    fused = TorqueLoop(design)
    plain = PlainSmithPredictor(design)
    us = []
    for r, tau in _random_inputs(1500, seed=delay_ticks):
        u_fused = fused.update(r, tau).copy()
        u_plain = plain.update(r, tau)
        scale = max(1.0, float(np.max(np.abs(u_plain))))
        np.testing.assert_allclose(u_fused, u_plain, rtol=0, atol=1e-9 * scale)
        tau_scale = max(1.0, float(np.max(np.abs(plain.tau0_hat))))
        np.testing.assert_allclose(fused.tau0_hat, plain.tau0_hat, rtol=0, atol=1e-9 * tau_scale)
        us.append(u_plain)
    # the inputs exercised the loop (no saturation, non-trivial outputs per joint)
    assert np.all(np.std(np.array(us), axis=0) > 1e-3)


def test_delay_changes_the_output() -> None:
    # the same inputs through d = 0 and d = 2 give different commands (the delay is used)
    outs = []
    for d in (0, 2):
        loop = TorqueLoop(build_design(_toy_plant(), delay_ticks=d))
        outs.append(np.array([loop.update(r, t).copy() for r, t in _random_inputs(200, 5)]))
    assert np.max(np.abs(outs[0] - outs[1])) > 1e-3


# ----------------------------------------------------------------- saturation, anti-windup


def test_valve_command_is_clamped_at_the_valve_limit() -> None:
    limit = 2.5
    loop = TorqueLoop(build_design(_toy_plant(), delay_ticks=0, valve_limit_v=limit))
    ref = np.array([1e3, -1e3, 50.0, -50.0])
    outs = np.array([loop.update(ref, np.zeros(N_JOINTS)).copy() for _ in range(200)])
    assert np.max(np.abs(outs)) <= limit
    np.testing.assert_array_equal(outs[-1], [limit, -limit, limit, -limit])


def _ticks_to_leave_saturation(loop: TorqueLoop | PlainSmithPredictor, limit: float) -> int:
    """Saturate for 2 s (the torque does not follow: motor blocked), then reverse the error."""
    tau = np.zeros(N_JOINTS)
    push = np.full(N_JOINTS, 50.0)
    for _ in range(2000):
        u = loop.update(push, tau)
    assert np.all(u == limit)
    for k in range(1, 5000):
        u = loop.update(-push, tau)
        if np.all(u < limit):
            return k
    return 5000


def test_anti_windup_leaves_saturation_promptly_when_the_error_reverses() -> None:
    limit = 2.0
    design = build_design(_toy_plant(), delay_ticks=0, valve_limit_v=limit)
    fused_ticks = _ticks_to_leave_saturation(TorqueLoop(design), limit)
    assert fused_ticks <= 5  # within a few milliseconds
    # the same scenario without anti-windup stays saturated far longer: the test can fail
    wound_ticks = _ticks_to_leave_saturation(PlainSmithPredictor(design, anti_windup=False), limit)
    assert wound_ticks > 20 * fused_ticks
    # and the plain model with the same anti-windup rule agrees with the fused loop
    plain_ticks = _ticks_to_leave_saturation(PlainSmithPredictor(design), limit)
    assert plain_ticks == fused_ticks


def test_reset_clears_the_loop() -> None:
    loop = TorqueLoop(build_design(_toy_plant(), delay_ticks=2))
    first = [loop.update(r, t).copy() for r, t in _random_inputs(50, 9)]
    loop.reset()
    again = [loop.update(r, t).copy() for r, t in _random_inputs(50, 9)]
    np.testing.assert_array_equal(np.array(first), np.array(again))


# ------------------------------------------------------------------------------- margins


def test_design_margins_are_finite_for_the_default_design() -> None:
    design = default_design()
    m = design_margins(design)
    for key in ("phase_margin_deg", "gain_margin_db", "crossover_hz", "bandwidth_hz"):
        value = m[key]
        assert value is not None and math.isfinite(value), key
    # cross-check the phase margin on a dense frequency grid of C * P_hat
    f = np.logspace(0, math.log10(499.0), 200_000)
    loop = _freq_response(as_lti(design.controller), f) * _freq_response(
        as_lti(design.plant_estimate), f
    )
    i = int(np.nonzero(np.abs(loop) < 1.0)[0][0])
    assert f[i] == pytest.approx(m["crossover_hz"], rel=0.01)
    pm = 180.0 + math.degrees(float(np.unwrap(np.angle(loop))[i]))
    assert pm == pytest.approx(m["phase_margin_deg"], abs=0.5)


# ------------------------------------------------------------------------ bumpless start


def _valve_commands_holding(loop: TorqueLoop, held_nm: np.ndarray, ticks: int) -> np.ndarray:
    """Valve commands while the reference equals the torque the springs hold (N m)."""
    return np.array([loop.update(held_nm, held_nm).copy() for _ in range(ticks)])


def test_a_start_on_the_held_torque_leaves_the_valves_still() -> None:
    design = default_design()
    held = np.array([11.2, 12.2, 0.5, -3.0])
    cold = TorqueLoop(design)  # a reset without the torque: the loop takes it for a disturbance
    cold_u = _valve_commands_holding(cold, held, 50)
    warm = TorqueLoop(design)
    warm.reset(held)
    warm_u = _valve_commands_holding(warm, held, 50)
    # from rest on the held torque the commands stay at (floating-point) zero; from zero they
    # open the valves for about 10 ms, which is the jolt a patient feels at power-on
    assert np.max(np.abs(warm_u)) < 1e-9 * np.max(np.abs(cold_u)) + 1e-12
    assert np.max(np.abs(cold_u)) > 0.1  # V: the test can fail
    # the disturbance estimate starts at the held torque: the first error is zero
    assert np.allclose(warm.tau0_hat, 0.0)


def test_a_warm_start_still_follows_a_reference_step_like_a_cold_one_from_zero() -> None:
    design = default_design()
    held = np.full(N_JOINTS, 8.0)
    warm = TorqueLoop(design)
    warm.reset(held)
    cold = TorqueLoop(design)
    step = np.full(N_JOINTS, 2.0)
    # the same step on top of a held torque (warm) and from zero (cold): the same commands
    warm_u = np.array([warm.update(held + step, held).copy() for _ in range(30)])
    cold_u = np.array([cold.update(step, np.zeros(N_JOINTS)).copy() for _ in range(30)])
    np.testing.assert_allclose(warm_u, cold_u, atol=1e-9)


@pytest.mark.parametrize(
    "bad", [np.zeros(3), np.array([1.0, np.nan, 0.0, 0.0]), np.array([np.inf, 0, 0, 0])]
)
def test_a_bad_held_torque_is_refused_naming_it(bad: np.ndarray) -> None:
    loop = TorqueLoop(default_design())
    with pytest.raises(ValueError, match=r"tau_meas_nm .* is not allowed; allowed: 4 finite"):
        loop.reset(bad)
