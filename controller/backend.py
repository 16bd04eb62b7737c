"""The interface between the control tick and whatever produces sensor data.

The tick never knows which backend it runs on (the ros2_control idea of state and command
interfaces): it reads a :class:`SensorFrame`, computes, and writes an :class:`ActuatorCommand`.
Both are preallocated and filled in place so that the 1 kHz path allocates nothing.

Backends: ``controller.sim.simulator.SimBackend`` (the simulated plant) and
``controller.hw.daq.DaqBackend``
(NI hardware through ``nidaqmx``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from controller.device import N_JOINTS

__all__ = ["ActuatorCommand", "Backend", "SensorFrame"]


def _zeros() -> np.ndarray:
    return np.zeros(N_JOINTS)


class SensorFrame:
    """Raw sensor values of one sample, already scaled to SI units by the backend.

    The joint angle is not measured directly: it is the motor angle minus the spring deflection
    (motor shaft -> torsion spring -> joint flange, Fig. 6 of the paper).

    The five per-joint rows (:attr:`ROWS`) are views into one (5, 4) float64 array,
    :attr:`values`; pass ``buffer`` to place that array inside a larger one (the station puts it
    in its telemetry sample, so publishing the sensors costs no copy). Write into the rows
    (``frame.motor_angle_rad[:] = ...``), do not rebind them.
    """

    ROWS = (
        "motor_angle_rad",
        "potentiometer_angle_rad",
        "pressure_a_pa",
        "pressure_b_pa",
        "spring_deflection_rad",
    )
    __slots__ = (*ROWS, "estop_pressed", "supply_pressure_pa", "values")

    def __init__(
        self,
        *,
        buffer: np.ndarray | None = None,
        supply_pressure_pa: float = 0.0,
        estop_pressed: bool = False,
    ) -> None:
        shape = (len(self.ROWS), N_JOINTS)
        if buffer is None:
            buffer = np.zeros(shape)
        elif buffer.shape != shape or buffer.dtype != np.float64:
            raise ValueError(f"buffer must be float64 of shape {shape}; got {buffer.shape}")
        self.values = buffer
        self.motor_angle_rad = buffer[0]
        self.potentiometer_angle_rad = buffer[1]
        self.pressure_a_pa = buffer[2]
        self.pressure_b_pa = buffer[3]
        self.spring_deflection_rad = buffer[4]
        self.supply_pressure_pa = float(supply_pressure_pa)
        self.estop_pressed = bool(estop_pressed)

    def joint_angle_rad(self, out: np.ndarray) -> np.ndarray:
        """Write the joint angles (motor angle minus spring deflection) into ``out``."""
        np.subtract(self.motor_angle_rad, self.spring_deflection_rad, out=out)
        return out


@dataclass
class ActuatorCommand:
    """What the tick asks the hardware to do in one sample."""

    valve_command_v: np.ndarray = field(default_factory=_zeros)
    power_enable: bool = False
    beacon: bool = False
    watchdog_toggle: bool = False


class Backend(Protocol):
    """A source of sensor frames and a sink of actuator commands, one of each per tick."""

    def read(self, frame: SensorFrame) -> None:
        """Fill ``frame`` with the newest sensor values (never blocks for long)."""

    def write(self, command: ActuatorCommand) -> None:
        """Apply ``command``; for a simulation this also advances the plant by one tick."""

    def safe_state(self) -> None:
        """Do what the hardware does when power is disabled: valves neutral, power off."""

    def close(self) -> None:
        """Release the hardware or the simulation."""
