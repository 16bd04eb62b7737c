"""Builds a station's controller process: picks the backend and the torque-loop design.

The real-time runtime (:mod:`controller.rt.runtime`) knows neither the simulator nor the
hardware; this module, the composition root of ``limpact controller`` and ``limpact doctor``,
hands it a backend factory and the torque-loop design as data:

* ``sim``: a :class:`~controller.sim.simulator.SimBackend` at the options' start pose, and the
  design identified on the simulated motors (:func:`controller.sim.design.sim_design`);
* ``daq``: :meth:`DaqBackend.from_config <controller.hw.daq.DaqBackend.from_config>`, and the
  design file the station's TOML names (``[torque_loop] design``). A station file without one
  runs on the simulated motors' design, and :func:`torque_loop_design` says so (the start-up
  line and the log show it): identify the real motors and name the file (docs/hardware.md).

Only the chosen backend's modules are imported: the DAQ process never loads the simulator.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from controller.backend import Backend
from controller.control.torque_loop import SmithPredictorDesign
from controller.rt.runtime import (
    DEFAULT_FOREARM_M,
    DEFAULT_UPPER_ARM_M,
    SIM_SUPPLY_PA,
    ControllerProcess,
    RuntimeOptions,
)

if TYPE_CHECKING:
    from controller.hw.config import DaqConfig

__all__ = ["backend_factory", "create_process", "torque_loop_design"]

logger = logging.getLogger(__name__)


def backend_factory(
    options: RuntimeOptions, config: DaqConfig | None = None
) -> Callable[[], Backend]:
    """A function that builds the backend ``options.backend`` names (imported only then).

    For ``daq``, ``config`` is the station file already read (else it is read here).
    """
    if options.backend == "sim":

        def make_sim() -> Backend:
            from controller.control.model import ExoModel
            from controller.sim.simulator import SimBackend

            plant = ExoModel(DEFAULT_UPPER_ARM_M, DEFAULT_FOREARM_M)
            backend = SimBackend(plant, q0_rad=np.array(options.start_pose_rad))
            backend.motors.set_supply_pressure(SIM_SUPPLY_PA[options.sim_supply])
            return backend

        return make_sim

    def make_daq() -> Backend:
        from controller.hw.daq import DaqBackend  # imports nidaqmx lazily, and only here

        if config is not None:
            return DaqBackend(config)
        assert options.daq_config is not None
        return DaqBackend.from_config(options.daq_config)

    return make_daq


def torque_loop_design(
    options: RuntimeOptions, config: DaqConfig | None = None
) -> tuple[SmithPredictorDesign, str]:
    """The torque-loop design for ``options`` and one line saying where it comes from.

    For ``daq``, ``config`` is the station file already read (else it is read here).

    Raises ``ValueError`` (naming the file) for a station file or design file that is bad.
    """
    from controller.sim.design import SIM_DESIGN_PATH, sim_design

    if options.backend == "daq":
        from controller.hw.config import load_daq_config

        assert options.daq_config is not None
        if config is None:
            config = load_daq_config(options.daq_config)
        path = config.torque_loop_design
        if path is not None:
            return SmithPredictorDesign.load(path), f"torque-loop design {path}"
        text = (
            f"torque-loop design of the simulated motors ({SIM_DESIGN_PATH.name}): the station "
            f"file {str(options.daq_config)!r} names no [torque_loop] design identified on this "
            "station's motors"
        )
        return sim_design(), text
    return sim_design(), f"torque-loop design of the simulated motors ({SIM_DESIGN_PATH.name})"


def create_process(options: RuntimeOptions) -> ControllerProcess:
    """:meth:`ControllerProcess.create` with the backend and design ``options`` ask for."""
    config = None
    if options.backend == "daq":  # the station file, read once for the design and the backend
        from controller.hw.config import load_daq_config

        assert options.daq_config is not None
        config = load_daq_config(options.daq_config)
    design, where = torque_loop_design(options, config)
    proc = ControllerProcess.create(options, backend_factory(options, config), design)
    if options.backend == "daq" and design.source.startswith("identified on the simulated"):
        # Said once the process is up (a refusal to start is one line of its own).
        logger.warning("station %r: %s", options.station, where)
    return proc
