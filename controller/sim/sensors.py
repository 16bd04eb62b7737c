"""Sensor models of the simulated LIMPACT: what the real sensors would report.

* spring-deflection encoder (AEDA-3300, 80 000 pulses/rev): deflection quantised to one pulse
  plus a little electrical noise; times the spring stiffness it is the torque measurement
  (about 2 mNm per pulse);
* motor encoder through the pulley drive (same encoder type, quantised);
* potentiometer: noisy, with a small calibration residual, the redundant angle sensor;
* pressure sensors on both motor ports and the supply: noisy.

The simulator fills a :class:`~controller.backend.SensorFrame` through :meth:`SensorModel.fill`.
"""

from __future__ import annotations

import numpy as np

from controller.backend import SensorFrame
from controller.device import ENCODER_RAD_PER_PULSE, N_JOINTS

__all__ = ["SensorModel"]


class SensorModel:
    """Noise and quantisation of the simulated sensors (seeded, so runs are reproducible).

    :meth:`fill` takes the true values as a (5, 4) array in the row order of
    :attr:`SensorFrame.ROWS` (motor angle, potentiometer angle - i.e. the true motor angle -,
    pressure A, pressure B, spring deflection) and writes what the sensors read.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        encoder_noise_pulses: float = 0.3,
        pot_noise_rad: float = 1.5e-3,
        pot_offset_rad: np.ndarray | None = None,
        pressure_noise_pa: float = 2.0e4,
    ) -> None:
        self.rng = rng
        self.encoder_noise_pulses = encoder_noise_pulses
        self.pot_noise_rad = pot_noise_rad
        self.pot_offset_rad = (
            np.array([1.0e-3, -0.8e-3, 0.5e-3, -1.2e-3])
            if pot_offset_rad is None
            else np.asarray(pot_offset_rad, dtype=float)
        )
        self.pressure_noise_pa = pressure_noise_pa
        n_rows = len(SensorFrame.ROWS)
        # Noise scale per row: electrical noise on the deflection encoder (the motor encoder's
        # own is negligible next to its quantisation), potentiometer, pressures.
        self._scale = np.zeros((n_rows, N_JOINTS))
        self._scale[4] = encoder_noise_pulses * ENCODER_RAD_PER_PULSE
        self._scale[1] = pot_noise_rad
        self._scale[2:4] = pressure_noise_pa
        self._bias = np.zeros((n_rows, N_JOINTS))
        self._bias[1] = self.pot_offset_rad
        # Precomputed noise blocks keep the per-tick cost low (one draw per 1000 ticks).
        self._block = 1000
        self._noise = np.empty((0, n_rows, N_JOINTS))
        self._i = self._block

    def _next_noise(self) -> np.ndarray:
        if self._i >= self._block:
            raw = self.rng.standard_normal((self._block, len(SensorFrame.ROWS), N_JOINTS))
            self._noise = raw * self._scale + self._bias
            self._i = 0
        row = self._noise[self._i]
        self._i += 1
        result: np.ndarray = row
        return result

    @staticmethod
    def _quantise(angle_rad: np.ndarray) -> np.ndarray:
        return np.round(angle_rad / ENCODER_RAD_PER_PULSE) * ENCODER_RAD_PER_PULSE

    def spring_torque(self, torque_nm: np.ndarray, stiffness: np.ndarray) -> np.ndarray:
        """Measured torque of a spring carrying ``torque_nm`` (N m), through the encoder."""
        noise = self._next_noise()[4]
        result: np.ndarray = self._quantise(torque_nm / stiffness + noise) * stiffness
        return result

    def fill(self, frame: SensorFrame, truth: np.ndarray, supply_pressure_pa: float) -> None:
        """Write one sample of every sensor into ``frame`` from the (5, 4) true values."""
        v = frame.values
        np.add(truth, self._next_noise(), out=v)
        enc = v[::4]  # rows 0 and 4: both encoders are quantised to one pulse
        enc *= _INV_PULSE
        np.round(enc, out=enc)
        enc *= ENCODER_RAD_PER_PULSE
        frame.supply_pressure_pa = supply_pressure_pa


_INV_PULSE = 1.0 / ENCODER_RAD_PER_PULSE
