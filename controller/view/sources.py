"""Where the view's poses come from: the station's live link, or a trial's recording.

Both give a :class:`Frame` (measured and reference angles, measured torques, the safety state
and the latched faults). The live source attaches read-only: it calls ``newest()`` and reads the
controller's heartbeat, and never writes a command, a program or the server's heartbeat.

The recording format is the server's (server/trials/recording.py, which the controller may not
import): an Arrow IPC *stream* file with an int64 ``tick`` column and float32 columns named as
the telemetry channels (``q_q1`` .. ``q_q4``, ``ref_q_q1`` .., ``tau_meas_q1`` ..,
``safety_state``, ``faults_latched``, ...). A file cut short by a killed writer is read up to
its last complete batch. If the server changes that format, :func:`read_recording` must follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from controller.control.safety import Fault, SafetyState
from controller.device import N_JOINTS, RATE_HZ
from controller.rt.link import LinkClient

__all__ = ["Frame", "LiveSource", "Recording", "read_recording"]

_GROUPS = ("q", "ref_q", "tau_meas")
_SCALARS = ("safety_state", "faults_latched")


@dataclass(frozen=True)
class Frame:
    """One pose of the scene."""

    tick: int
    q_rad: npt.NDArray[np.float64]
    ref_q_rad: npt.NDArray[np.float64]
    tau_nm: npt.NDArray[np.float64]
    safety_state: int
    faults_latched: int

    def state_text(self) -> str:
        """``OK`` / ``ARMED`` / ``RUNNING`` / ``FAULT: TORQUE_LIMIT`` ... for the view."""
        try:
            state = SafetyState(self.safety_state)
        except ValueError:
            return f"unknown state {self.safety_state}"
        if state in (SafetyState.OFF, SafetyState.IDLE):
            return f"OK ({state.name})"
        if state in (SafetyState.FAULT, SafetyState.ESTOP):
            names = [f.name for f in Fault if f and (self.faults_latched & f) and f.name]
            return f"{state.name}: {', '.join(names) if names else 'no fault bit latched'}"
        return state.name


def _columns(names: tuple[str, ...]) -> list[int]:
    index = {n: i for i, n in enumerate(names)}
    wanted = [f"{g}_q{j + 1}" for g in _GROUPS for j in range(N_JOINTS)] + list(_SCALARS)
    missing = [n for n in wanted if n not in index]
    if missing:
        raise ValueError(f"the telemetry lacks the channels {', '.join(missing)}")
    return [index[n] for n in wanted]


def _frame(tick: int, row: npt.NDArray[np.float64]) -> Frame:
    n = N_JOINTS
    state = row[3 * n]
    faults = row[3 * n + 1]
    return Frame(
        tick=int(tick),
        q_rad=row[0:n].astype(np.float64),
        ref_q_rad=row[n : 2 * n].astype(np.float64),
        tau_nm=row[2 * n : 3 * n].astype(np.float64),
        safety_state=int(state) if math.isfinite(state) else -1,
        faults_latched=int(faults) if math.isfinite(faults) else 0,
    )


class LiveSource:
    """The newest sample of a station, read-only; attaches (again) when the segment appears."""

    def __init__(self, station: str) -> None:
        self.station = station
        self._client: LinkClient | None = None
        self._cols: list[int] = []
        self._buf: npt.NDArray[np.float64] | None = None

    def _attach(self) -> LinkClient | None:
        if self._client is not None and self._client.replaced():
            self.close()
        if self._client is None:
            try:
                client = LinkClient.attach(self.station)
            except (FileNotFoundError, ValueError, OSError):
                return None
            self._cols = _columns(client.channel_names)
            self._buf = np.empty(len(client.channel_names))
            self._client = client
        return self._client

    def status(self) -> str | None:
        """None while the controller beats; otherwise why there is nothing live to show."""
        client = self._attach()
        if client is None:
            return f"no controller (station {self.station})"
        if not client.controller_alive(timeout_s=0.5):
            return "controller not responding"
        return None

    def newest(self) -> Frame | None:
        client = self._attach()
        if client is None or self._buf is None:
            return None
        got = client.newest(self._buf)
        if got is None:
            return None
        return _frame(got[0], self._buf[self._cols])

    def close(self) -> None:
        if self._client is not None:
            self._client.detach()
            self._client = None


@dataclass(frozen=True)
class Recording:
    """A recording's samples for the view: ticks and the rows of :data:`_GROUPS`/_SCALARS."""

    path: str
    ticks: npt.NDArray[np.int64]
    rows: npt.NDArray[np.float64]
    truncated: bool

    @property
    def duration_s(self) -> float:
        return max(len(self.ticks) - 1, 0) / RATE_HZ

    def frame_at(self, t_s: float) -> Frame | None:
        if len(self.ticks) == 0:
            return None
        i = min(max(round(t_s * RATE_HZ), 0), len(self.ticks) - 1)
        return _frame(int(self.ticks[i]), self.rows[i])


def read_recording(path: str | Path) -> Recording:
    """Read the columns the view needs from a trial's recording (an Arrow IPC stream)."""
    import pyarrow as pa
    import pyarrow.ipc as ipc

    batches: list[pa.RecordBatch] = []
    truncated = False
    with pa.OSFile(str(path), "rb") as f:
        reader = ipc.open_stream(f)
        names = tuple(reader.schema.names)
        if "tick" not in names:
            raise ValueError(f"{path} has no tick column: not a trial recording")
        wanted = [f"{g}_q{j + 1}" for g in _GROUPS for j in range(N_JOINTS)] + list(_SCALARS)
        missing = [n for n in wanted if n not in names]
        if missing:
            raise ValueError(f"{path} lacks the columns {', '.join(missing)}")
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):
                truncated = True  # a writer killed mid-batch: keep what is complete
                break
    if not batches:
        return Recording(str(path), np.zeros(0, np.int64), np.zeros((0, len(wanted))), truncated)
    table = pa.Table.from_batches(batches)
    ticks = table.column("tick").to_numpy().astype(np.int64)
    rows = np.column_stack([table.column(n).to_numpy().astype(np.float64) for n in wanted])
    return Recording(str(path), ticks, rows, truncated)
