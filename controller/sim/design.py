"""The torque-loop design of the simulated motors, shipped as data.

``torque_loop_design.json`` beside this module is what
:func:`controller.design.bench.default_design` identifies on the simulated hydraulics
(``python -m controller.design.bench --write controller/sim/torque_loop_design.json`` rewrites
it; a test checks that it is current). The simulated backend's controller reads it, so neither
the controller process nor a dry-run identifies a plant or imports python-control at start-up.
"""

from __future__ import annotations

import functools
from pathlib import Path

from controller.control.torque_loop import SmithPredictorDesign

__all__ = ["SIM_DESIGN_PATH", "sim_design"]

#: The design file of the simulated motors.
SIM_DESIGN_PATH = Path(__file__).with_name("torque_loop_design.json")


@functools.cache
def sim_design() -> SmithPredictorDesign:
    """The torque-loop design identified on the simulated motors (read once)."""
    return SmithPredictorDesign.load(SIM_DESIGN_PATH)
