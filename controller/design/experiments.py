"""Experiments that reproduce the paper's results on the simulated LIMPACT (``limpact sim ...``).

* :func:`tracking` - the four-cycloid tracking test of Fig. 13/14 and Table V;
* :func:`torque_bandwidth` - PRBS torque identification on the locked motor, Table III / Fig. 12;
* :func:`gravity` - the wrist-force test of Section V-D with and without gravity compensation;
* :func:`cycloid` - the abstract's 1.3 rad cycloid at 6.5 rad/s.

Each returns a plain dict (JSON-ready) with the paper's values alongside ours. Every figure is
produced by the one controller (:class:`~controller.control.tick.Controller`) driving the simulated
plant
through the offline runner.

Every experiment takes an optional ``plant`` (:class:`~controller.sim.runner.PlantVariant`): a
perturbed plant driven by the nominal controller, for :mod:`controller.design.sensitivity`.
Without it (the default) the results are those of the nominal plant, as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from controller import device
from controller.checks import check_int_range, check_range
from controller.control.model import (
    CONTROLLER_MASS_ERROR,
    GRAVITY_TEST_POSES_RAD,
    ArmLoad,
    ExoModel,
    rescue_dummy_arm,
    wrist_vertical_force,
)
from controller.device import DT_S, JOINT_NAMES, MAX_TORQUE_NM, N_JOINTS, TRACKING_PERIODS_S
from controller.protocols.protocol import MAX_PROTOCOL_VELOCITY_RAD_S
from controller.protocols.signals import cycloid as cycloid_signal
from controller.protocols.signals import cycloid_period_for_velocity, prbs
from controller.sim.design import sim_design
from controller.sim.runner import PlantVariant, RunLog, Simulation, build_simulation

if TYPE_CHECKING:
    # The identification and design tools (python-control, scipy) take seconds to import; only
    # the torque-bandwidth experiment uses them, so the others start their run at once.
    from controller.design.identify import FrequencyResponse

__all__ = [
    "CALIBRATED_ON",
    "MODEL_ERROR_MASS_SD",
    "MODEL_ERROR_SEEDS",
    "MODEL_ERROR_STIFFNESS_SD",
    "PAPER_TABLE_III",
    "PAPER_TABLE_V",
    "TRACKING_AMPLITUDES_RAD",
    "TRACKING_MODEL_ERROR_SEEDS",
    "TRACKING_PERIODS_S",
    "TRACKING_START_RAD",
    "ExperimentTrippedError",
    "ModelError",
    "cycloid",
    "gravity",
    "model_error",
    "provenance",
    "torque_bandwidth",
    "tracking",
]

# Table III: amplitude (N m) -> (-3 dB bandwidth, -90 deg bandwidth) in Hz.
PAPER_TABLE_III = {
    1.0: (54.0, 37.0),
    5.0: (138.0, 74.0),
    10.0: (124.0, 56.0),
    15.0: (92.0, 56.0),
    20.0: (84.0, 54.0),
}
PAPER_DESIGN = {"phase_margin_deg": 114.0, "gain_margin_db": None, "bandwidth_hz": 56.0}

# Table V, tracking error (mrad) per joint: profile -> (Sim, Exp., Exp. D.).
PAPER_TABLE_V: dict[str, dict[str, list[float | None]]] = {
    "slow": {
        "tracking_error_mrad_sim": [22, 10, 3, 3],
        "tracking_error_mrad_exp": [50, 20, 20, 14],
        "tracking_error_mrad_exp_dummy": [68, 58, 18, 28],
        "overshoot_pct_exp": [-3, -2, -1, 1],
        "static_error_mrad_exp": [46, 15, 12, 12],
        "coupling_error_mrad_exp": [23, 15, 8, 6],
    },
    "fast": {
        "tracking_error_mrad_sim": [33, 56, 20, 22],
        "tracking_error_mrad_exp": [77, 89, 69, 96],
        "tracking_error_mrad_exp_dummy": [109, 131, 70, 87],
        "overshoot_pct_exp": [-10, 5, 3, 4],
        "static_error_mrad_exp": [None, None, 11, 12],
        "coupling_error_mrad_exp": [64, 43, 43, 9],
    },
}

# Start pose and cycloid amplitudes of the tracking test (choice: large movements that show
# the working area, as in Fig. 14, all inside Table I's ROM).
TRACKING_START_RAD = np.deg2rad(np.array([20.0, 20.0, -35.0, 80.0]))
TRACKING_AMPLITUDES_RAD = np.deg2rad(np.array([50.0, 25.0, 70.0, 20.0]))
TRACKING_HOLD_S = 2.0
SETTLING_BAND_RAD = 0.002


#: Which experiments the simulator's free parameters were chosen on (docs/plant.md): there the
#: result is not a prediction (``"predicted": false``), elsewhere it is.
CALIBRATED_ON: dict[str, str] = {
    "tracking": "the link friction was chosen to give Table V's static errors",
    "torque-bandwidth": "the motor friction, the valve's flow at full stroke and the oil's "
    "compliance were fitted on Table III (controller/design/calibrate.py)",
    "gravity": "the controller's mass error (+10 % proximal, -10 % forearm) was chosen to give "
    "the paper's mean with compensation",
}


def provenance(experiment: str) -> dict[str, Any]:
    """``{"predicted": bool, "calibrated_on": str | None}`` for an experiment's result."""
    how = CALIBRATED_ON.get(experiment)
    return {"predicted": how is None, "calibrated_on": how}


# The seeded model error of the gravity test: what the lab would get wrong when it enters the
# controller's model. Set before the first run and not adjusted on its result: each lumped
# mass of the exoskeleton off by a normal factor of 10 % sd (the issue's +/-10 %), each
# series spring's stiffness by 5 % sd (a spring's tolerance); both clipped at 3 sd.
MODEL_ERROR_MASS_SD = 0.10
MODEL_ERROR_STIFFNESS_SD = 0.05
MODEL_ERROR_SEEDS = 8
# The tracking test's seeds: each is a whole 20-40 s run, so fewer than the gravity test's.
TRACKING_MODEL_ERROR_SEEDS = 4
_MODEL_ERROR_MAX_SEEDS = 64


@dataclass(frozen=True)
class ModelError:
    """One draw of the controller's model error: mass factor per body, stiffness factor per
    joint (what the controller believes over the truth)."""

    seed: int
    mass_scale: dict[str, float]
    stiffness_scale: tuple[float, float, float, float]

    def as_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "mass_scale": {k: round(v, 4) for k, v in self.mass_scale.items()},
            "stiffness_scale": [round(v, 4) for v in self.stiffness_scale],
        }


def model_error(seed: int) -> ModelError:
    """The model error of ``seed`` (>= 0), the same for the same seed on every machine."""
    seed = check_int_range("model error seed", seed, 0, 2**31 - 1)
    rng = np.random.default_rng([seed, 0x5EED])  # apart from the sensor noise's seed
    mass = {
        body: float(np.clip(rng.normal(1.0, MODEL_ERROR_MASS_SD), 0.7, 1.3))
        for body in CONTROLLER_MASS_ERROR
    }
    k = np.clip(rng.normal(1.0, MODEL_ERROR_STIFFNESS_SD, N_JOINTS), 0.85, 1.15)
    return ModelError(seed, mass, (float(k[0]), float(k[1]), float(k[2]), float(k[3])))


class ExperimentTrippedError(RuntimeError):
    """The safety layer stopped an experiment; the message is its account of the trip."""


def _load(name: str, upper_arm_m: float, forearm_m: float) -> ArmLoad | None:
    if name == "none":
        return None
    if name == "dummy":
        return rescue_dummy_arm(upper_arm_m, forearm_m)
    raise ValueError(f"load {name!r} is unknown; allowed: none, dummy")


def _plant_kwargs(plant: PlantVariant | None) -> dict[str, Any]:
    """The :func:`build_simulation` arguments of ``plant`` (none for the nominal plant)."""
    return {} if plant is None else plant.simulation_kwargs()


def _settling_time_ms(err: np.ndarray, final: float) -> float | None:
    """Time after which |err - final| stays below the 2 mrad band; None if it never does."""
    outside = np.nonzero(np.abs(err - final) >= SETTLING_BAND_RAD)[0]
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    if last >= err.size - 50:  # still outside at the end of the hold: never settled
        return None
    return (last + 1) * DT_S * 1000.0


def tracking_reference(profile: str) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """Reference of the four-cycloid test: (ref_q (n,4), ref_qd (n,4), phases).

    Each joint in turn moves through its cycloid and is then held for 2 s; ``phases`` lists
    ``(joint, start_tick, end_of_ramp_tick)`` per phase, the phase ending where the next starts.
    """
    if profile not in TRACKING_PERIODS_S:
        raise ValueError(f"profile {profile!r} is unknown; allowed: slow, fast")
    periods = TRACKING_PERIODS_S[profile]
    lead_in = 500
    hold_n = round(TRACKING_HOLD_S / DT_S)
    total = lead_in + sum(round(T / DT_S) + 1 + hold_n for T in periods)
    ref_q = np.tile(TRACKING_START_RAD, (total, 1))
    ref_qd = np.zeros((total, N_JOINTS))
    phases: list[tuple[int, int, int]] = []
    i = lead_in
    for j in range(N_JOINTS):
        pos, vel = cycloid_signal(float(TRACKING_AMPLITUDES_RAD[j]), periods[j])
        n = pos.size
        ref_q[i : i + n, j] = TRACKING_START_RAD[j] + pos
        ref_q[i + n :, j] = TRACKING_START_RAD[j] + TRACKING_AMPLITUDES_RAD[j]
        ref_qd[i : i + n, j] = vel
        phases.append((j, i, i + n))
        i += n + hold_n
    return ref_q, ref_qd, phases


def _tracking_run(
    profile: str,
    arm: ArmLoad | None,
    *,
    upper_arm_m: float,
    forearm_m: float,
    seed: int,
    plant: PlantVariant | None,
    model: ModelError | None,
) -> tuple[list[dict[str, Any]], bool, RunLog, Simulation, int]:
    """One run of the four-cycloid test: the per-joint metrics of Table V, whether it stayed
    stable, the run's log, the simulation and the program's length (ticks).

    ``model``: the controller's model is off by this draw (its masses and its belief of the
    spring stiffnesses); None: the controller knows the plant's masses and springs."""
    ref_q, ref_qd, phases = tracking_reference(profile)
    sim = build_simulation(
        upper_arm_m=upper_arm_m,
        forearm_m=forearm_m,
        load=arm,
        q0_rad=TRACKING_START_RAD,
        seed=seed,
        controller_mass_scale=None if model is None else model.mass_scale,
        **_plant_kwargs(plant),
    )
    if model is not None:  # the stiffness the controller believes, over the truth
        sim.controller.spring_stiffness *= np.asarray(model.stiffness_scale)
    log = sim.run_program(ref_q, ref_qd)
    err = log.ref_q_rad - log.q_rad
    bounds = [p[1] for p in phases] + [ref_q.shape[0]]
    joints = []
    for k, (j, start, ramp_end) in enumerate(phases):
        end = bounds[k + 1]
        e = err[start:end, j]
        h = float(TRACKING_AMPLITUDES_RAD[j])
        target = TRACKING_START_RAD[j] + h
        hold = log.q_rad[ramp_end:end, j]
        overshoot = 100.0 * float(np.max(np.sign(h) * (hold - target))) / abs(h)
        final = float(np.mean(err[end - 200 : end, j]))
        settling = _settling_time_ms(err[ramp_end:end, j], final)
        coupling = 0.0
        coupling_from = None
        for kk, (jj, s2, _) in enumerate(phases):
            if jj == j:
                continue
            e2 = err[s2 : bounds[kk + 1], j]
            c = float(np.max(np.abs(e2 - e2[0])))
            if c > coupling:
                coupling, coupling_from = c, jj + 1
        joints.append(
            {
                "joint": j + 1,
                "tracking_error_mrad": 1000.0 * float(np.max(np.abs(e))),
                "overshoot_pct": overshoot,
                "static_error_mrad": 1000.0 * abs(final),
                "settling_time_ms": settling,
                "coupling_error_mrad": 1000.0 * coupling,
                "coupling_from_joint": coupling_from,
            }
        )
    stable = bool(
        not sim.station.tripped
        and log.ticks.size == ref_q.shape[0] + 1
        and np.all(np.isfinite(log.q_rad))
        and np.max(np.abs(err)) < 0.5
    )
    return joints, stable, log, sim, ref_q.shape[0]


# The metrics whose spread over the model-error seeds the tracking experiment reports.
_TRACKING_SPREAD_KEYS = (
    "tracking_error_mrad",
    "overshoot_pct",
    "static_error_mrad",
    "coupling_error_mrad",
)


def tracking(
    profile: str = "slow",
    load: str = "none",
    *,
    upper_arm_m: float = 0.30,
    forearm_m: float = 0.22,
    seed: int = 0,
    keep_traces: bool = False,
    plant: PlantVariant | None = None,
    model_error_seeds: int = TRACKING_MODEL_ERROR_SEEDS,
) -> dict[str, Any]:
    """The tracking experiment of Section V-B/C with the metrics of Table V.

    ``keep_traces``: also return the run's time series under ``"traces"`` (numpy arrays, not
    JSON: ``t_s`` (n,), ``ref_q_rad`` and ``q_rad`` (n, 4)) for the plot.

    ``model_error_seeds`` (0-64): the test is also run with the seeded model error of each
    seed 0..N-1 (:func:`model_error`: the controller's masses and spring stiffnesses, the same
    draws as the gravity test's), and ``"with_model_error"`` gives each joint's metrics over
    the seeds (min, median, max, and per seed). That part is a prediction: nothing was chosen
    on it. The nominal run (the controller knows the plant) keeps the keys it always had.
    """
    n_seeds = check_int_range("model-error-seeds", model_error_seeds, 0, _MODEL_ERROR_MAX_SEEDS)
    arm = _load(load, upper_arm_m, forearm_m)

    def run(model: ModelError | None) -> tuple[list[dict[str, Any]], bool, RunLog, Simulation, int]:
        return _tracking_run(
            profile,
            arm,
            upper_arm_m=upper_arm_m,
            forearm_m=forearm_m,
            seed=seed,
            plant=plant,
            model=model,
        )

    joints, stable, log, sim, n_program = run(None)
    column = "tracking_error_mrad_exp_dummy" if load == "dummy" else "tracking_error_mrad_exp"
    paper = PAPER_TABLE_V[profile]
    for row in joints:
        j = row["joint"] - 1
        row["paper_tracking_error_mrad_sim"] = paper["tracking_error_mrad_sim"][j]
        row["paper_tracking_error_mrad_exp"] = paper[column][j]
    result: dict[str, Any] = {
        "profile": profile,
        "load": load,
        "amplitudes_deg": np.rad2deg(TRACKING_AMPLITUDES_RAD).round(1).tolist(),
        "start_deg": np.rad2deg(TRACKING_START_RAD).round(1).tolist(),
        "periods_s": list(TRACKING_PERIODS_S[profile]),
        "joints": joints,
        "stable": stable,
        "safety": sim.station.describe_faults(),
        "realtime_factor": log.realtime_factor,
        **provenance("tracking"),
    }
    if n_seeds:
        errors = [model_error(k) for k in range(n_seeds)]
        runs = [run(e) for e in errors]
        per_joint = []
        for j in range(N_JOINTS):
            spread: dict[str, Any] = {"joint": j + 1}
            for key in _TRACKING_SPREAD_KEYS:
                values = np.array([r[0][j][key] for r in runs])
                spread[key] = {
                    "min": float(values.min()),
                    "median": float(np.median(values)),
                    "max": float(values.max()),
                    "per_seed": values.round(3).tolist(),
                }
            spread["paper_tracking_error_mrad_exp"] = paper[column][j]
            per_joint.append(spread)
        result["with_model_error"] = {
            "seeds": n_seeds,
            "mass_sd": MODEL_ERROR_MASS_SD,
            "stiffness_sd": MODEL_ERROR_STIFFNESS_SD,
            "joints": per_joint,
            "stable": [bool(r[1]) for r in runs],
            "errors": [e.as_dict() for e in errors],
            "predicted": True,
        }
    if keep_traces:
        result["traces"] = _traces(log, n_program)
    return result


def _traces(log: RunLog, n: int) -> dict[str, np.ndarray]:
    """The first ``n`` samples of a run (the program's; the log has one more, after it ended)
    for a plot: time from the first sample, reference and measured angles."""
    return {
        "t_s": (log.ticks[:n] - log.ticks[0]) * DT_S,
        "ref_q_rad": np.array(log.ref_q_rad[:n]),
        "q_rad": np.array(log.q_rad[:n]),
    }


def torque_bandwidth(
    amplitudes_nm: list[float] | tuple[float, ...] = (1.0, 5.0, 10.0, 15.0, 20.0),
    *,
    nbits: int = 14,
    repetitions: int = 5,
    seed: int = 0,
    plant: PlantVariant | None = None,
) -> tuple[dict[str, Any], dict[float, FrequencyResponse]]:
    """PRBS torque identification of the controlled motor with its output locked (Fig. 11).

    Per amplitude: one period to let transients die out, then ``repetitions`` periods averaged
    into the H1 estimate and coherence; the -3 dB and -90 deg bandwidths (Section V-A) are read
    from the response smoothed over 5 lines.

    With ``plant``, its hydraulics run under its ``design`` (default: the shipped one), and the
    torque is measured as the controller would: the spring deflection times the nominal
    stiffness. (The link-side fields of ``plant`` do not matter here: the output is locked.)
    """
    if not amplitudes_nm:
        raise ValueError("give at least one amplitude")
    for a in amplitudes_nm:
        check_range("amplitude", a, 0.0, MAX_TORQUE_NM, "Nm", lo_open=True)
    check_int_range("bits", nbits, 6, 16)
    check_int_range("repetitions", repetitions, 2, 20)
    from controller.design.bench import run_locked
    from controller.design.identify import bandwidths, periodic_frf

    # The identified design is data (controller/sim/torque_loop_design.json, the one
    # bench.default_design() identifies: tests/controller/test_process.py checks they agree);
    # nothing is re-identified per command.
    design = sim_design() if plant is None or plant.design is None else plant.design
    params = None if plant is None else plant.params
    believed = None if plant is None else device.SPRING_STIFFNESS_NM_PER_RAD
    n = 2**nbits - 1
    rows = []
    frfs: dict[float, FrequencyResponse] = {}
    for a in amplitudes_nm:
        ref = prbs(nbits, float(a), periods=repetitions + 1)
        tau = run_locked(
            ref, design, seed=seed, params=params, measured_stiffness_nm_per_rad=believed
        )
        frf = periodic_frf(ref, tau[:, 0], n, DT_S, skip_periods=1)
        frfs[float(a)] = frf
        bw = bandwidths(frf)
        paper = PAPER_TABLE_III.get(float(a))
        rows.append(
            {
                "amplitude_nm": float(a),
                "bandwidth_3db_hz": bw["bandwidth_3db_hz"],
                "bandwidth_90deg_hz": bw["bandwidth_90deg_hz"],
                "mean_coherence_2_100hz": float(
                    np.mean(frf.coherence[(frf.freqs_hz >= 2) & (frf.freqs_hz <= 100)])
                ),
                "paper_bandwidth_3db_hz": paper[0] if paper else None,
                "paper_bandwidth_90deg_hz": paper[1] if paper else None,
            }
        )
    from controller.design.torque_design import design_margins  # python-control, at the end

    margins = design_margins(design)
    result = {
        "amplitudes": rows,
        "design": {
            "phase_margin_deg": margins["phase_margin_deg"],
            "gain_margin_db": margins["gain_margin_db"],
            "bandwidth_hz": margins["bandwidth_hz"],
            "crossover_hz": margins["crossover_hz"],
            "paper": PAPER_DESIGN,
            "note": "gain_margin_db null means infinite (the loop phase never reaches -180 deg)",
        },
        "prbs": {"bits": nbits, "repetitions": repetitions, "band_hz": [1.0 / (n * DT_S), 500.0]},
        **provenance("torque-bandwidth"),
    }
    return result, frfs


def plot_bandwidth(frfs: dict[float, FrequencyResponse], path: str) -> None:
    """Write :func:`controller.design.figures.bandwidth_figure` of ``frfs`` to ``path``."""
    from controller.design import figures

    figures.save(figures.bandwidth_figure(frfs, PAPER_TABLE_III), path)


def _held_wrist_force(
    exo: ExoModel,
    q: np.ndarray,
    *,
    compensate: bool,
    mass_scale: dict[str, float],
    stiffness_scale: np.ndarray | None,
    seed: int,
    plant: PlantVariant | None,
) -> float:
    """The vertical wrist force holding the arm locked at ``q`` (see :func:`gravity`), N."""
    sim = build_simulation(
        upper_arm_m=exo.upper_arm_m,
        forearm_m=exo.forearm_m,
        q0_rad=q,
        controller_mass_scale=mass_scale,
        seed=seed,
        **_plant_kwargs(plant),
    )
    # Powered on, the station is in zero-impedance mode (IDLE): it asks for G_r(q); without
    # compensation that is zero torque.
    sim.controller.gravity_compensation = compensate
    if stiffness_scale is not None:  # the stiffness the controller believes, over the truth
        sim.controller.spring_stiffness *= stiffness_scale
    sim.backend.lock(True)
    log = sim.run(600)
    # What the springs deliver: the controller measures k_believed x deflection.
    tau = np.mean(log.tau_meas_nm[400:], axis=0)
    if stiffness_scale is not None:
        tau = tau / stiffness_scale
    return wrist_vertical_force(exo, q, exo.gravity(q) - tau)


def gravity(
    *,
    upper_arm_m: float = 0.30,
    forearm_m: float = 0.22,
    seed: int = 0,
    plant: PlantVariant | None = None,
    model_error_seeds: int = MODEL_ERROR_SEEDS,
) -> dict[str, Any]:
    """Wrist force over the test poses without and with model-based gravity compensation.

    The wrist is held (all joints locked) while the controller runs: without compensation it
    asks for zero torque, with compensation it runs zero-impedance mode on a model whose masses
    are off by CONTROLLER_MASS_ERROR. The force is what balances the true gravity torques
    minus the spring torques the motors actually deliver, averaged over 0.2 s after 0.4 s.

    ``model_error_seeds`` (0-64): the compensated test is also run with the seeded model error
    of each seed 0..N-1 (:func:`model_error`: masses and spring stiffnesses), under
    ``"with_model_error"``; that part is a prediction (nothing was chosen on it).
    """
    n_seeds = check_int_range("model-error-seeds", model_error_seeds, 0, _MODEL_ERROR_MAX_SEEDS)
    exo = ExoModel(upper_arm_m, forearm_m)
    out: dict[str, Any] = {}
    for label in ("without", "with"):
        forces = [
            _held_wrist_force(
                exo,
                q,
                compensate=label == "with",
                mass_scale=CONTROLLER_MASS_ERROR,
                stiffness_scale=None,
                seed=seed,
                plant=plant,
            )
            for q in GRAVITY_TEST_POSES_RAD
        ]
        f = np.asarray(forces)
        out[label] = {
            "mean_n": float(f.mean()),
            "std_n": float(f.std(ddof=1)),
            "per_pose_n": f.round(2).tolist(),
        }
    if n_seeds:
        errors = [model_error(k) for k in range(n_seeds)]
        per_seed = np.array(
            [
                [
                    _held_wrist_force(
                        exo,
                        q,
                        compensate=True,
                        mass_scale=e.mass_scale,
                        stiffness_scale=np.asarray(e.stiffness_scale),
                        seed=seed,
                        plant=plant,
                    )
                    for q in GRAVITY_TEST_POSES_RAD
                ]
                for e in errors
            ]
        )
        out["with_model_error"] = {
            "seeds": n_seeds,
            "mass_sd": MODEL_ERROR_MASS_SD,
            "stiffness_sd": MODEL_ERROR_STIFFNESS_SD,
            "mean_n": float(per_seed.mean()),
            "std_n": float(per_seed.std(ddof=1)) if per_seed.size > 1 else 0.0,
            "per_seed_mean_n": per_seed.mean(axis=1).round(2).tolist(),
            "per_seed_pose_n": per_seed.round(2).tolist(),
            "errors": [e.as_dict() for e in errors],
            "predicted": True,
        }
    out["paper"] = {
        "without": {"mean_n": 45.0, "std_n": 6.0},
        "with": {"mean_n": 1.0, "std_n": 8.0},
    }
    out["controller_mass_error"] = CONTROLLER_MASS_ERROR
    out["poses_deg"] = np.rad2deg(GRAVITY_TEST_POSES_RAD).round(1).tolist()
    out.update(provenance("gravity"))
    return out


def cycloid(
    joint: int | str = 4,
    amplitude_rad: float = 1.3,
    max_velocity_rad_s: float = 6.5,
    *,
    load: str = "none",
    seed: int = 0,
    keep_traces: bool = False,
    plant: PlantVariant | None = None,
) -> dict[str, Any]:
    """One joint through a cycloid of the given amplitude and peak velocity (the abstract).

    ``keep_traces``: also return the run's time series under ``"traces"`` (as :func:`tracking`).
    """
    j = device.joint_index(joint)
    span = float(device.ROM_MAX_RAD[j] - device.ROM_MIN_RAD[j])
    margin = math.radians(5.0)
    check_range("amplitude", abs(amplitude_rad), 0.0, span - 2 * margin, "rad", lo_open=True)
    check_range(
        "max-velocity", max_velocity_rad_s, 0.0, MAX_PROTOCOL_VELOCITY_RAD_S, "rad/s", lo_open=True
    )
    period = cycloid_period_for_velocity(abs(amplitude_rad), max_velocity_rad_s, dt_s=DT_S)
    centre = 0.5 * float(device.ROM_MAX_RAD[j] + device.ROM_MIN_RAD[j])
    start = TRACKING_START_RAD.copy()
    start[j] = centre - 0.5 * amplitude_rad
    pos, vel = cycloid_signal(float(amplitude_rad), period)
    lead, tail = 300, 700
    n = lead + pos.size + tail
    ref_q = np.tile(start, (n, 1))
    ref_qd = np.zeros((n, N_JOINTS))
    ref_q[lead : lead + pos.size, j] += pos
    ref_q[lead + pos.size :, j] += amplitude_rad
    ref_qd[lead : lead + pos.size, j] = vel
    sim = build_simulation(
        load=_load(load, 0.30, 0.22), q0_rad=start, seed=seed, **_plant_kwargs(plant)
    )
    log = sim.run_program(ref_q, ref_qd)
    if sim.station.tripped:
        raise ExperimentTrippedError(sim.station.describe_faults())
    e = np.abs(ref_q[lead:, j] - log.q_rad[lead:n, j])
    result: dict[str, Any] = {
        "joint": j + 1,
        "joint_name": JOINT_NAMES[j],
        "amplitude_rad": float(amplitude_rad),
        "max_velocity_rad_s": float(max_velocity_rad_s),
        "period_s": period,
        "max_tracking_error_mrad": 1000.0 * float(e.max()),
        "max_tracking_error_pct": 100.0 * float(e.max()) / abs(amplitude_rad),
        "peak_measured_velocity_rad_s": float(np.max(np.abs(log.qd_rad_s[:, j]))),
        "paper_max_tracking_error_pct": 7.0,
        **provenance("cycloid"),
    }
    if keep_traces:
        result["traces"] = _traces(log, n)
    return result
