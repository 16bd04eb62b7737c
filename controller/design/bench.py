"""The motor test bench of Fig. 11: one hydraulic motor with its output locked.

Used to identify the estimated motor plant for the Smith predictor (open loop with a weak
stabilising feedback, PRBS on the valve) and to measure the torque bandwidth of the controlled
motor (PRBS on the torque reference). All four simulated motors run side by side; the bench uses
the plant and the spring-deflection sensor model of the simulator, and the same
:class:`~controller.control.torque_loop.TorqueLoop` class as the tick.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from controller.control.torque_loop import SmithPredictorDesign, TorqueLoop
from controller.device import DT_S, N_JOINTS
from controller.protocols.signals import prbs
from controller.sim.hydraulics import HydraulicMotors, HydraulicParams
from controller.sim.sensors import SensorModel

if TYPE_CHECKING:
    from controller.design.identify import ArxModel

# The identification and the design (python-control, scipy) are imported by the functions that
# use them: running the locked motor with a given design (the torque-bandwidth experiment) does
# not need them, and importing them takes seconds.

__all__ = [
    "IDENTIFICATION_AMPLITUDES_NM",
    "default_design",
    "identify_plant",
    "run_locked",
]

IDENTIFICATION_AMPLITUDES_NM = (1.0, 5.0, 10.0, 15.0, 20.0)


def run_locked(
    torque_ref_nm: np.ndarray,
    design: SmithPredictorDesign,
    *,
    params: HydraulicParams | None = None,
    seed: int = 0,
    measured_stiffness_nm_per_rad: np.ndarray | None = None,
    shared_supply: bool = False,
    supply_log_pa: np.ndarray | None = None,
) -> np.ndarray:
    """Run the controlled motors with locked outputs; return the measured torques (n, 4).

    ``torque_ref_nm`` is (n,) (same reference on every motor) or (n, 4).
    ``shared_supply``: the four motors on the device's one pump unit (its pressure sags when
    they draw more than it delivers) instead of four benches each alone on it (the default, as
    Fig. 11's bench). ``supply_log_pa``, if given ((n,)), receives the supply pressure of
    every tick.
    ``measured_stiffness_nm_per_rad``: the stiffness the torque measurement multiplies the
    spring deflection by (None: the plant's own, a calibrated sensor); a plant whose springs
    differ from what the controller believes passes the believed (nominal) one.
    """
    ref = np.asarray(torque_ref_nm, dtype=float)
    if ref.ndim == 1:
        ref = np.repeat(ref[:, None], N_JOINTS, axis=1)
    # By default each motor stands for one motor on the bench, alone on the pump unit.
    motors = HydraulicMotors(params, shared_supply=shared_supply)
    sensors = SensorModel(np.random.default_rng(seed))
    loop = TorqueLoop(design)
    zero = np.zeros(N_JOINTS)
    out = np.empty_like(ref)
    tau_meas = np.zeros(N_JOINTS)
    believed = (
        None
        if measured_stiffness_nm_per_rad is None
        else np.asarray(measured_stiffness_nm_per_rad, dtype=float) / motors.k_spring
    )
    for i in range(ref.shape[0]):
        u = loop.update(ref[i], tau_meas)
        tau = motors.step(u, zero, zero)
        tau_meas = sensors.spring_torque(tau, motors.k_spring)
        if believed is not None:
            tau_meas = tau_meas * believed
        out[i] = tau_meas
        if supply_log_pa is not None:
            supply_log_pa[i] = motors.supply_pressure_pa
    return out


def _open_loop_data(
    amplitude_v: float, nbits: int, params: HydraulicParams | None, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Valve PRBS of ``amplitude_v`` around a weak torque feedback that keeps the spring centred."""
    excitation = prbs(nbits, amplitude_v, periods=3)
    motors = HydraulicMotors(params, shared_supply=False)
    sensors = SensorModel(np.random.default_rng(seed))
    zero = np.zeros(N_JOINTS)
    n = excitation.size
    u_log = np.empty(n)
    y_log = np.empty(n)
    tau_meas = np.zeros(N_JOINTS)
    kp = 0.01  # V per N m: far below the loop gain, only prevents drift of the integrator
    for i in range(n):
        u = excitation[i] - kp * tau_meas
        tau = motors.step(u, zero, zero)
        u_log[i] = u[0]
        tau_meas = sensors.spring_torque(tau, motors.k_spring)
        y_log[i] = tau_meas[0]
    return u_log, y_log


def identify_plant(
    *,
    amplitudes_nm: tuple[float, ...] = IDENTIFICATION_AMPLITUDES_NM,
    nbits: int = 11,
    na: int = 4,
    nb: int = 4,
    params: HydraulicParams | None = None,
    seed: int = 1,
) -> dict[float, ArxModel]:
    """Identify ARX models of the locked motor (valve V -> spring torque N m) per amplitude.

    The valve PRBS amplitude for a torque amplitude A is chosen so that the torque swing is of
    the order of A (the plant is an integrator: a bit held for one tick moves the torque by
    about ``gain * u * dt``). For each amplitude the input delay ``nk`` with the best fit wins.
    """
    from controller.design.identify import arx_fit

    models: dict[float, ArxModel] = {}
    for amp in amplitudes_nm:
        amplitude_v = 0.05 * amp
        u, y = _open_loop_data(amplitude_v, nbits, params, seed)
        best: ArxModel | None = None
        for nk in range(1, 8):
            m = arx_fit(u, y, na, nb, nk, DT_S)
            if best is None or m.fit_pct > best.fit_pct:
                best = m
        assert best is not None
        models[amp] = best
    return models


def _gain_at(model: ArxModel, freq_hz: float) -> float:
    tf = model.transfer_function(include_delay=False)
    z = np.exp(2j * math.pi * freq_hz * DT_S)
    return float(abs(np.asarray(tf(z))))


@functools.lru_cache(maxsize=4)
def default_design(
    params: HydraulicParams | None = None, smith_delay_ticks: int | None = None
) -> SmithPredictorDesign:
    """The torque-loop design used everywhere: identified plant, paper's lead-lag.

    As in Section IV-B, of the models identified at 1-20 Nm the one with the lowest gain near
    crossover is chosen, so that the predicted output is underestimated and the loop leans on
    the lead-lag rather than on the model.

    The Smith predictor's dead time is what the identification found: the chosen model's input
    delay ``nk`` less the one tick its undelayed estimate keeps (the DAQ's output latch and the
    hose's transport delay give ``nk = 2``, docs/plant.md). ``smith_delay_ticks`` overrides it.
    """
    import control

    from controller.design.torque_design import build_design

    models = identify_plant(params=params)
    # The 1 Nm data are dominated by friction (lowest coherence, as in the paper's Fig. 12),
    # so the choice is made among the models of 5 Nm and up.
    candidates = [m for amp, m in models.items() if amp >= 5.0] or list(models.values())
    chosen = min(candidates, key=lambda m: _gain_at(m, 30.0))
    plant = control.ss(chosen.transfer_function(include_delay=False))
    where = "default" if params is None else "non-default"
    return build_design(
        plant,
        delay_ticks=chosen.nk - 1 if smith_delay_ticks is None else smith_delay_ticks,
        source=(
            f"identified on the simulated motors ({where} HydraulicParams) by "
            "controller.design.bench.default_design"
        ),
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m controller.design.bench --write FILE``: identify and write the design."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m controller.design.bench")
    parser.add_argument("--write", required=True, help="the design file to write (JSON)")
    args = parser.parse_args(argv)
    path = default_design().save(args.write)
    print(f"wrote the torque-loop design identified on the simulated motors to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
