"""The built-in protocol library: valid, compilable, documented, short, and safe in a dry-run."""

from __future__ import annotations

import numpy as np
import pytest

from controller.control.safety import SafetyLimits
from controller.control.tick import Mode
from controller.design.experiments import TRACKING_PERIODS_S
from controller.device import DT_S, N_JOINTS
from controller.protocols.dryrun import DryRunReport, dry_run
from controller.protocols.library import (
    BUILTIN_NAMES,
    ELBOW_STRETCH_AMPLITUDE_RAD,
    ELBOW_STRETCH_SEED,
    ELBOW_STRETCH_START_POSE_RAD,
    MULTISINE_PEAK_NM,
    MULTISINE_PERIOD_S,
    PRBS_AMPLITUDE_NM,
    builtin_protocol,
    builtin_protocols,
)
from controller.protocols.protocol import (
    MAX_PROGRAM_S,
    CompiledProgram,
    Protocol,
    compile_protocol,
    protocol_mode,
    validate,
)
from controller.rt.runtime import SIM_START_POSE_RAD

REQUIRED = {
    "torque-bandwidth-prbs": Mode.TORQUE,
    "tracking-cycloids": Mode.POSITION,
    "elbow-stretch-series": Mode.POSITION,
    "multisine-0.2-20hz": Mode.TORQUE,
}
PATIENT = SafetyLimits()  # default patient limits: 20 N m per joint, the device ROM
#: Where the simulated arm rests before a position program moves it to its start pose.
REST_POSE = np.array(SIM_START_POSE_RAD)


def compiled(protocol: Protocol) -> CompiledProgram:
    """The program as a trial would play it (position programs start at the rest pose)."""
    now = REST_POSE if protocol_mode(protocol) == Mode.POSITION else None
    return compile_protocol(protocol, PATIENT, current_pose_rad=now)


def span(prog: CompiledProgram, ev) -> slice:
    i0 = round(ev.onset_s / DT_S)
    return slice(i0, i0 + round(ev.duration_s / DT_S))


@pytest.fixture(scope="module")
def dry_runs() -> dict[str, tuple[CompiledProgram, DryRunReport]]:
    """One full dry-run of every built-in protocol on the default simulated arm."""
    out = {}
    for name, protocol in builtin_protocols().items():
        prog = compiled(protocol)
        now = REST_POSE if prog.mode == Mode.POSITION else None
        out[name] = (prog, dry_run(prog, limits=PATIENT, start_pose_rad=now))
    return out


def test_the_library_holds_the_required_protocols_under_their_own_names():
    lib = builtin_protocols()
    assert set(REQUIRED) <= set(lib)
    assert tuple(lib) == BUILTIN_NAMES
    for name, protocol in lib.items():
        assert protocol.name == name
    for name, mode in REQUIRED.items():
        assert protocol_mode(lib[name]) == mode


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_each_protocol_validates_against_device_and_patient_limits(name):
    protocol = builtin_protocol(name)
    assert validate(protocol) == []
    assert [p.as_dict() for p in validate(protocol, PATIENT)] == []


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_each_protocol_is_described_with_its_source(name):
    text = builtin_protocol(name).description
    assert len(text) > 200
    assert "Otten et al. 2015" in text
    assert "Section" in text
    assert "hoice" in text  # says which numbers are our own choices


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_each_protocol_compiles_and_fits_in_the_program_buffer(name):
    prog = compiled(builtin_protocol(name))
    assert prog.mode == REQUIRED[name]
    assert prog.duration_s <= MAX_PROGRAM_S
    assert 20.0 <= prog.duration_s <= 120.0  # short enough for a quick dry-run
    assert prog.events
    for arr in (prog.ref_angle_rad, prog.ref_velocity_rad_s, prog.ref_torque_nm):
        assert arr.shape == (prog.n_samples, N_JOINTS) and np.all(np.isfinite(arr))


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_each_dry_run_completes_without_a_trip_and_below_the_torque_limit(name, dry_runs):
    prog, report = dry_runs[name]
    assert report.trip is None, report.trip
    assert report.completed
    assert report.simulated_s == pytest.approx(prog.duration_s, abs=0.01)
    for joint in report.joints:
        assert joint.peak_torque_nm < joint.torque_limit_nm == 20.0
        assert joint.closest_to_limit_rad > 0.0
    # nothing within 20 % of a torque limit either
    assert report.warnings == []


def test_the_torque_protocols_really_perturb_the_arm(dry_runs):
    for name in ("torque-bandwidth-prbs", "multisine-0.2-20hz"):
        _, report = dry_runs[name]
        assert all(j.peak_velocity_rad_s > 0.05 for j in report.joints), name


def test_the_prbs_visits_each_joint_in_turn_at_its_level():
    protocol = builtin_protocol("torque-bandwidth-prbs")
    prog = compiled(protocol)
    assert [e.block_index for e in prog.events] == [0, 1, 2, 3]
    for ev in prog.events:
        tau = prog.ref_torque_nm[span(prog, ev)]
        j = protocol.blocks[ev.block_index].joints[0] - 1
        others = [k for k in range(N_JOINTS) if k != j]
        assert np.all(tau[:, others] == 0.0)
        assert np.max(np.abs(tau[:, j])) == pytest.approx(PRBS_AMPLITUDE_NM)
        # faded in and out: starts and ends at zero torque
        assert tau[0, j] == 0.0 and abs(tau[-1, j]) < 0.01


def test_the_cycloids_use_the_table_iv_ramp_periods():
    protocol = builtin_protocol("tracking-cycloids")
    prog = compiled(protocol)
    assert len(prog.events) == 8
    for k, ev in enumerate(prog.events):
        profile = "slow" if k < 4 else "fast"
        j = k % 4
        b = protocol.blocks[ev.block_index]
        assert b.joints == (j + 1,) and b.period_s == TRACKING_PERIODS_S[profile][j]
        # out in one ramp period, hold, back in one ramp period
        assert ev.duration_s == pytest.approx(2 * b.period_s + b.hold_s + 2 * DT_S)
        qd = prog.ref_velocity_rad_s[span(prog, ev), j]
        assert np.max(np.abs(qd)) == pytest.approx(2 * abs(b.amplitude) / b.period_s, rel=1e-3)


def test_the_stretch_series_reaches_its_nominal_velocities_in_the_reference():
    protocol = builtin_protocol("elbow-stretch-series")
    prog = compiled(protocol)
    reached: dict[float, int] = {}
    start = ELBOW_STRETCH_START_POSE_RAD[3]
    for ev in prog.events:
        v_nominal = protocol.blocks[ev.block_index].velocity_rad_s
        s = span(prog, ev)
        qd = prog.ref_velocity_rad_s[s, 3]
        q = prog.ref_angle_rad[s, 3]
        assert np.max(np.abs(qd)) == pytest.approx(v_nominal)
        # the angle itself moves at that speed (not only the velocity channel)
        assert np.max(np.abs(np.diff(q))) / DT_S == pytest.approx(v_nominal, rel=1e-6)
        assert q.min() == pytest.approx(start + ELBOW_STRETCH_AMPLITUDE_RAD)
        assert np.all(prog.ref_velocity_rad_s[s, :3] == 0.0)
        reached[v_nominal] = reached.get(v_nominal, 0) + 1
    assert sorted(reached) == [1.0, 2.5, 5.0]
    assert set(reached.values()) == {5}


def test_the_stretch_order_is_random_seeded_and_recorded():
    protocol = builtin_protocol("elbow-stretch-series")
    a, b = compiled(protocol), compiled(protocol)
    assert a.seed == ELBOW_STRETCH_SEED and protocol.randomize_order
    assert a.order == b.order
    assert a.order != sorted(a.order)
    assert [(e.block_index, e.repetition) for e in a.events] == a.order


def test_the_multisine_has_its_power_in_0_2_to_20_hz():
    protocol = builtin_protocol("multisine-0.2-20hz")
    prog = compiled(protocol)
    (ev,) = prog.events
    tau = prog.ref_torque_nm[span(prog, ev)]
    period_n = round(MULTISINE_PERIOD_S / DT_S)
    assert tau.shape[0] % period_n == 0
    assert np.max(np.abs(tau)) == pytest.approx(MULTISINE_PEAK_NM, rel=1e-6)
    steady = tau[period_n:-period_n]  # whole periods between the fades
    freqs = np.fft.rfftfreq(steady.shape[0], DT_S)
    in_band = (freqs >= 0.2 - 1e-9) & (freqs <= 20.0 + 1e-9)
    for j in range(N_JOINTS):
        power = np.abs(np.fft.rfft(steady[:, j])) ** 2
        assert power[in_band].sum() / power.sum() > 0.999
        # flat: every 0.2 Hz line of the band is excited, with the same power
        lines = power[in_band & (np.abs(freqs / 0.2 - np.round(freqs / 0.2)) < 1e-6)]
        assert lines.size == 100
        assert lines.min() > 0.99 * lines.max()
    corr = np.corrcoef(steady.T)
    assert np.max(np.abs(corr - np.eye(N_JOINTS))) < 0.2


@pytest.mark.parametrize("bad", ["nope", "TORQUE-BANDWIDTH-PRBS", "", None, 3])
def test_unknown_names_are_refused_naming_the_value_and_the_choices(bad):
    with pytest.raises(ValueError) as err:
        builtin_protocol(bad)
    msg = str(err.value)
    assert repr(bad) in msg
    for name in BUILTIN_NAMES:
        assert name in msg
