"""Dry-runs of a session use the fit's weight-support linkage (Section II-B), and what that does
to the issue-17 target "shoulder protocols of up to 10 N m on a 75 kg patient pass the dry-run
gate with the support linkage set from the fit".

The linkage carries the exoskeleton's base (``controller.sim.support``, docs/plant.md "The
weight-support linkage"): it takes the weight off the patient's shoulder, not off the shoulder
motors. So the shoulder holding torque, and with it the gate's verdict on a 10 N m shoulder
protocol, are the same with and without it; the target is recorded as a strict xfail.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest

from controller.control.tick import Mode
from controller.sim.runner import build_simulation
from server.core.errors import ConflictError
from server.db.models import Fit, Patient, Protocol
from server.domain.fit import GRAVITY_M_S2, FitInputs, compute_fit
from server.domain.protocols import session_arm
from server.trials.dryruns import dry_run_for, fit_body_mass_kg, support_r1_m
from tests.server.conftest import FIT

BODY_MASS_KG = 75.0
START_POSE_RAD = np.array([0.35, 0.35, 0.0, 1.4])  # a protocol's default start pose
PRBS_10NM: dict[str, Any] = {
    "name": "shoulder prbs 10 N m",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q2"],
            "amplitude_nm": 10.0,
            "prbs_bits": 8,
            "bit_period_s": 0.004,
            "periods": 1,
            "fade_in_s": 0.1,
            "fade_out_s": 0.1,
        }
    ],
}


def _fit(*, with_linkage: bool = True) -> tuple[Fit, Patient]:
    """A default fit (tests.server.conftest.FIT) of a 75 kg patient, stored as the server does
    (``crud.fits.record_fit``: inputs under "request"/"si", the result's plain JSON)."""
    mm = 1e-3
    inputs = FitInputs(
        upper_arm_length_m=FIT["upper_arm_length_mm"] * mm,
        forearm_length_m=FIT["forearm_length_mm"] * mm,
        upper_arm_circumference_m=FIT["upper_arm_circumference_mm"] * mm,
        forearm_circumference_m=FIT["forearm_circumference_mm"] * mm,
        body_mass_kg=BODY_MASS_KG,
        weight_support_fraction=FIT["weight_support_fraction"],
        elbow_axis_offset_m=FIT["elbow_axis_offset_mm"] * mm,
    )
    result = compute_fit(inputs).as_dict()
    if not with_linkage:
        del result["spring_r1_m"]
    fit = Fit(inputs={"request": dict(FIT), "si": inputs.as_dict()}, result=result)
    return fit, Patient(code="P-75", birth_year=1960, body_mass_kg=BODY_MASS_KG)


def _protocol(body: dict[str, Any], joint: str = "q2") -> Protocol:
    b = copy.deepcopy(body)
    b["blocks"][0]["joints"] = [joint]
    b["name"] = f"{joint} prbs 10 N m"
    return Protocol(name=b["name"], version=1, kind="torque", body=b, duration_s=2.0)


def _holding_torque_nm(fit: Fit, r1: float | None) -> np.ndarray:
    """The measured shoulder torques (q1, q2) holding the patient's arm at the start pose:
    torque mode, zero reference, the last 0.2 s of 0.5 s."""
    arm = session_arm({"body_mass_kg": BODY_MASS_KG}, fit.result)
    sim = build_simulation(
        upper_arm_m=arm.upper_arm_m,
        forearm_m=arm.forearm_m,
        load=arm.load,
        q0_rad=START_POSE_RAD,
        support_r1_m=r1,
    )
    n = 500
    log = sim.run_program(
        np.tile(START_POSE_RAD, (n, 1)), ref_tau_nm=np.zeros((n, 4)), mode=Mode.TORQUE
    )
    assert not sim.station.tripped
    return np.asarray(log.tau_meas_nm[-200:, :2].mean(axis=0))


def test_a_dry_run_for_a_session_carries_the_fits_linkage() -> None:
    fit, patient = _fit()
    r1 = fit.result["spring_r1_m"]
    assert support_r1_m(fit.result) == pytest.approx(r1)
    elbow = copy.deepcopy(PRBS_10NM)
    elbow["blocks"][0]["amplitude_nm"] = 3.0
    report = dry_run_for(_protocol(elbow, "q4"), fit, patient)
    assert report.completed and report.trip is None
    # the fit's F_g = g (8 kg + 0.5 x arm): the patient's shoulder carries half the arm
    assert report.support_force_n == pytest.approx(fit.result["support_force_n"], rel=1e-9)
    half_arm_n = 0.5 * GRAVITY_M_S2 * fit.result["arm_mass_kg"]
    assert report.shoulder_load_n == pytest.approx(half_arm_n, rel=1e-9)
    assert report.as_dict()["support_force_n"] == report.support_force_n
    # a fit stored without a spring setting: no linkage, the shoulder carries everything
    bare_fit, _ = _fit(with_linkage=False)
    bare = dry_run_for(_protocol(elbow, "q4"), bare_fit, patient)
    assert bare.support_force_n == 0.0
    assert bare.shoulder_load_n == pytest.approx(
        GRAVITY_M_S2 * (8.0 + fit.result["arm_mass_kg"]), rel=1e-9
    )


@pytest.mark.parametrize("bad", [0.02, "x", True, float("nan")])
def test_a_fit_whose_spring_setting_is_not_a_linkage_setting_is_a_conflict(bad: object) -> None:
    with pytest.raises(ConflictError, match="spring_r1_m"):
        support_r1_m({"spring_r1_m": bad})
    assert support_r1_m({}) is None and support_r1_m(None) is None


@pytest.mark.parametrize("joint", ["q1", "q2"])
def test_the_linkage_takes_the_weight_off_the_shoulder_not_off_the_shoulder_motors(
    joint: str,
) -> None:
    fit, patient = _fit()
    bare_fit, _ = _fit(with_linkage=False)
    r1 = fit.result["spring_r1_m"]
    hold_with = _holding_torque_nm(fit, r1)
    hold_without = _holding_torque_nm(fit, None)
    figures = (
        f"75 kg patient, r1 = {r1 * 1e3:.1f} mm (F_g = {fit.result['support_force_n']:.1f} N); "
        f"shoulder holding torque q1, q2 at the start pose: with the linkage "
        f"{hold_with[0]:.2f}, {hold_with[1]:.2f} N m, without {hold_without[0]:.2f}, "
        f"{hold_without[1]:.2f} N m"
    )
    assert hold_with[1] > 10.0, figures  # the arm and the exoskeleton hang on the motors
    np.testing.assert_array_equal(hold_with, hold_without, err_msg=figures)
    with_l = dry_run_for(_protocol(PRBS_10NM, joint), fit, patient)
    without = dry_run_for(_protocol(PRBS_10NM, joint), bare_fit, patient)
    peaks_with = [round(j.peak_torque_nm, 2) for j in with_l.joints]
    peaks_without = [round(j.peak_torque_nm, 2) for j in without.joints]
    figures += (
        f"; 10 N m PRBS on {joint}: peaks q1..q4 with {peaks_with} N m (trip {with_l.trip}), "
        f"without {peaks_without} N m (trip {without.trip})"
    )
    assert peaks_with == peaks_without, figures
    assert (with_l.trip is None) == (without.trip is None), figures
    # today both trip at the 20 N m limit: holding torque plus 10 N m is above it
    assert without.trip is not None and without.trip["fault"] == "TORQUE_LIMIT", figures
    print(figures)


@pytest.mark.xfail(
    strict=True,
    reason="issue 17 target not reachable by the linkage: it carries the base (Section II-B), "
    "the shoulder motors still hold about 12 N m of arm and exoskeleton at the start pose",
)
@pytest.mark.parametrize("joint", ["q1", "q2"])
def test_target_a_10_nm_shoulder_protocol_passes_the_gate_with_the_fits_linkage(
    joint: str,
) -> None:
    fit, patient = _fit()
    report = dry_run_for(_protocol(PRBS_10NM, joint), fit, patient)
    j = int(joint[1]) - 1
    peak, limit = report.joints[j].peak_torque_nm, report.joints[j].torque_limit_nm
    assert report.trip is None, f"trip {report.trip}, peak {peak:.2f} N m, limit {limit:.1f}"
    assert peak < limit, f"peak {peak:.2f} N m, limit {limit:.1f} N m"


def test_a_dry_run_uses_the_body_mass_the_fit_was_computed_with() -> None:
    """The clinician may type a body mass into the fit that differs from the patient's record:
    the dry-run's arm is the fit's (it was read from the wrong place of the stored inputs and
    the patient's record was used instead)."""
    fit, _ = _fit()
    lighter = Patient(code="P-50", birth_year=1960, body_mass_kg=50.0)
    assert fit_body_mass_kg(fit, lighter) == BODY_MASS_KG  # the fit's SI inputs win
    elbow = copy.deepcopy(PRBS_10NM)
    elbow["blocks"][0]["amplitude_nm"] = 3.0
    report = dry_run_for(_protocol(elbow, "q4"), fit, lighter)
    with_fit_mass = GRAVITY_M_S2 * (8.0 + fit.result["arm_mass_kg"]) - report.support_force_n
    assert report.shoulder_load_n == pytest.approx(with_fit_mass, rel=1e-9)
    # a fit stored without SI inputs: the request's mass, else the patient's record
    bare = Fit(inputs={"request": {"body_mass_kg": 80.0}}, result=fit.result)
    assert fit_body_mass_kg(bare, lighter) == 80.0
    assert fit_body_mass_kg(Fit(inputs={"request": {}}, result=fit.result), lighter) == 50.0
    assert fit_body_mass_kg(Fit(inputs={}, result=fit.result), None) is None
    with pytest.raises(ConflictError, match="arm model"):
        dry_run_for(_protocol(elbow, "q4"), Fit(inputs={}, result=fit.result), None)
