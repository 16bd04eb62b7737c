"""The four motors on the device's one pump unit (controller.sim.hydraulics' shared supply).

Table III is measured one motor at a time (the bench of Fig. 11); on the device the four
valves share the pump. These tests run the same torque PRBS on all four locked motors and
check what the supply model predicts: the pump keeps up at small torques, and at 20 N m the
supply sags and the torque bandwidth falls.
"""

from __future__ import annotations

import numpy as np

from controller.design.bench import run_locked
from controller.design.identify import bandwidths, periodic_frf
from controller.device import DT_S, SUPPLY_PRESSURE_HIGH_PA
from controller.protocols.signals import prbs
from controller.sim.design import sim_design

NBITS = 12


def _run(amplitude_nm: float, shared: bool) -> tuple[float, np.ndarray]:
    ref = prbs(NBITS, amplitude_nm, periods=4)
    supply = np.empty(ref.size)
    tau = run_locked(ref, sim_design(), shared_supply=shared, supply_log_pa=supply)
    frf = periodic_frf(ref, tau[:, 0], 2**NBITS - 1, DT_S, skip_periods=1)
    bw = bandwidths(frf)["bandwidth_3db_hz"]
    assert bw is not None
    return float(bw), supply


def test_at_20_nm_on_one_supply_the_pressure_sags_and_the_bandwidth_falls() -> None:
    alone_bw, alone_ps = _run(20.0, shared=False)
    shared_bw, shared_ps = _run(20.0, shared=True)
    np.testing.assert_array_equal(alone_ps, SUPPLY_PRESSURE_HIGH_PA)
    assert float(np.median(shared_ps)) < 0.75 * SUPPLY_PRESSURE_HIGH_PA
    assert shared_ps.max() <= SUPPLY_PRESSURE_HIGH_PA
    assert shared_bw < 0.9 * alone_bw  # 14 bits: 59.7 against 81.0 Hz


def test_at_1_nm_the_pump_keeps_up_with_all_four_motors() -> None:
    alone_bw, _ = _run(1.0, shared=False)
    shared_bw, shared_ps = _run(1.0, shared=True)
    assert float(shared_ps.min()) > 0.95 * SUPPLY_PRESSURE_HIGH_PA
    assert abs(shared_bw - alone_bw) < 0.05 * alone_bw
