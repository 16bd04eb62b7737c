"""Offline runner: the station's tick and a backend, stepped as fast as the computer allows.

It runs exactly the code the real-time process runs (:meth:`Station.step` between
``backend.read`` and ``backend.write``, safety layer included), only without pacing, so
experiments, protocol dry-runs and tests see the real controller. A run is deterministic for a
given seed.

:func:`build_simulation` assembles the usual pair: a :class:`~controller.sim.simulator.SimBackend`
with the
true model (exoskeleton plus optional arm) and a :class:`~controller.control.station.Station` whose
controller's gravity model is its own (optionally with deliberately wrong masses).
:meth:`Simulation.run_program` plays a program the way an operator would: power on, arm, start,
and run until the program has finished (or the safety layer has tripped).
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.backend import ActuatorCommand
from controller.commands import CommandKind
from controller.control.model import ArmLoad, ExoModel
from controller.control.safety import SafetyLimits, SafetyState
from controller.control.station import (
    CHANNELS,
    LocalProgram,
    ProgramSource,
    Station,
    channel_slice,
    device_limits,
)
from controller.control.tick import TABLE_IV_GAINS, Controller, ImpedanceGains, Mode
from controller.control.torque_loop import SmithPredictorDesign
from controller.device import DT_S, N_JOINTS
from controller.sim.design import sim_design
from controller.sim.hydraulics import HydraulicParams
from controller.sim.simulator import SimBackend
from controller.sim.support import SupportLinkage

__all__ = ["CommandRefusedError", "PlantVariant", "RunLog", "Simulation", "build_simulation"]


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Keep the garbage collector out of a run (the tick makes small short-lived lists; a
    collection now and then costs more than the ticks around it)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


class CommandRefusedError(RuntimeError):
    """A command the offline runner sent was refused (carries the safety layer's reason)."""


@dataclass
class RunLog:
    """Every telemetry sample of one run (rows = ticks, columns = :data:`CHANNELS`)."""

    ticks: np.ndarray
    samples: np.ndarray
    wall_time_s: float

    def channel(self, name: str) -> np.ndarray:
        """Columns of a channel group (``"q"`` -> (n, 4)) or one scalar channel (-> (n,))."""
        sl = channel_slice(name)
        block = self.samples[:, sl]
        return block if block.shape[1] > 1 else block[:, 0]

    @property
    def ref_q_rad(self) -> np.ndarray:
        return self.channel("ref_q")

    @property
    def q_rad(self) -> np.ndarray:
        return self.channel("q")

    @property
    def qd_rad_s(self) -> np.ndarray:
        return self.channel("qd")

    @property
    def tau_meas_nm(self) -> np.ndarray:
        return self.channel("tau_meas")

    @property
    def tau_ref_nm(self) -> np.ndarray:
        return self.channel("tau_ref")

    @property
    def valve_v(self) -> np.ndarray:
        return self.channel("valve")

    @property
    def safety_state(self) -> np.ndarray:
        return self.channel("safety_state")

    @property
    def realtime_factor(self) -> float:
        """Simulated time over wall-clock time."""
        return float(self.ticks.size * DT_S / max(self.wall_time_s, 1e-9))


class Simulation:
    """A station and a simulated plant, stepped together."""

    def __init__(self, station: Station, backend: SimBackend) -> None:
        self.station = station
        self.controller = station.controller
        self.backend = backend
        self.frame = station.frame
        self.command = ActuatorCommand()
        self.tick_index = 0
        self._programs: dict[int, LocalProgram] = {}
        station.programs = self._program

    def _program(self, program_id: int) -> ProgramSource:
        try:
            return self._programs[program_id]
        except KeyError:
            raise LookupError(f"program {program_id} is not loaded") from None

    def step(self) -> None:
        """One tick: read sensors, compute, write (which advances the plant)."""
        self.backend.read(self.frame)
        self.station.step(self.frame, self.command, self.tick_index)
        self.backend.write(self.command)
        self.tick_index += 1

    def command_or_raise(self, kind: CommandKind, *payload: float) -> str:
        """Send a command to the station; raise :class:`CommandRefusedError` if it is refused."""
        ok, reason = self.station.handle(kind, np.array(payload, dtype=float), self.tick_index)
        if not ok:
            raise CommandRefusedError(reason)
        return reason

    def run(self, n_ticks: int) -> RunLog:
        """Run ``n_ticks`` ticks and return every sample."""
        n = int(n_ticks)
        if n < 0:
            raise ValueError(f"n_ticks {n} is out of range; allowed >= 0")
        samples = np.empty((n, len(CHANNELS)))
        ticks = np.empty(n, dtype=np.int64)
        src = self.station.sample
        t0 = time.perf_counter()
        with _gc_paused():
            for i in range(n):
                ticks[i] = self.tick_index
                self.step()
                samples[i] = src
        return RunLog(ticks, samples, time.perf_counter() - t0)

    def run_program(
        self,
        ref_q_rad: np.ndarray,
        ref_qd_rad_s: np.ndarray | None = None,
        ref_tau_nm: np.ndarray | None = None,
        *,
        mode: Mode = Mode.POSITION,
        program_id: int | None = None,
        tail_ticks: int = 0,
    ) -> RunLog:
        """Play a program through the station as an operator would, and log every sample.

        Powers on if needed, arms, starts, runs until the program has played (one sample per
        tick) plus ``tail_ticks``, or stops early when the safety layer trips (the log then ends
        at the trip; check ``station.safety``).
        """
        ref_q = np.asarray(ref_q_rad, dtype=float)
        n = ref_q.shape[0]
        zeros = np.zeros((n, N_JOINTS))
        prog = LocalProgram(
            ref_q,
            zeros if ref_qd_rad_s is None else np.asarray(ref_qd_rad_s, dtype=float),
            zeros if ref_tau_nm is None else np.asarray(ref_tau_nm, dtype=float),
        )
        pid = program_id if program_id is not None else max(self._programs, default=0) + 1
        self._programs[pid] = prog
        saf = self.station.safety
        if saf.state == SafetyState.OFF:
            self.command_or_raise(CommandKind.POWER_ON)
        self.command_or_raise(CommandKind.ARM, pid, int(mode))
        self.command_or_raise(CommandKind.START)
        total = n + 1 + int(tail_ticks)
        samples = np.empty((total, len(CHANNELS)))
        ticks = np.empty(total, dtype=np.int64)
        src = self.station.sample
        t0 = time.perf_counter()
        done = total
        step = self.step
        with _gc_paused():
            for i in range(total):
                ticks[i] = self.tick_index
                step()
                samples[i] = src
                if saf.latched_bits:
                    done = i + 1
                    break
        return RunLog(ticks[:done], samples[:done], time.perf_counter() - t0)


@dataclass(frozen=True)
class PlantVariant:
    """A simulated plant other than the nominal one, driven by the NOMINAL controller.

    What a sensitivity analysis asks ("how much does the prediction depend on this plant
    parameter") needs the plant changed and the controller not: the torque-loop design stays
    the shipped one (:func:`~controller.sim.design.sim_design`, identified on the nominal
    plant) and the controller keeps its nominal spring stiffness and masses.

    ``params``: the hydraulics (None: :class:`HydraulicParams` defaults); ``design``: the
    torque-loop design the controller runs (None: the shipped one; the Table III calibration
    gives each candidate plant the design identified on it, as the lab would);
    ``joint_coulomb_nm`` / ``joint_damping_nm_s_per_rad``: the link-side friction per joint
    (None: the simulator's constants); ``pressure_max_pa``: the safety layer's pressure trip
    limit, for a supply raised above the device's limit (None: the device's limit).
    """

    params: HydraulicParams | None = None
    design: SmithPredictorDesign | None = None
    joint_coulomb_nm: tuple[float, ...] | None = None
    joint_damping_nm_s_per_rad: tuple[float, ...] | None = None
    pressure_max_pa: float | None = None

    def simulation_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`build_simulation` that make this plant."""
        design = sim_design() if self.design is None else self.design
        kwargs: dict[str, Any] = {"params": self.params, "design": design}
        if self.joint_coulomb_nm is not None:
            kwargs["joint_coulomb_nm"] = np.asarray(self.joint_coulomb_nm, dtype=float)
        if self.joint_damping_nm_s_per_rad is not None:
            kwargs["joint_damping_nm_s_per_rad"] = np.asarray(
                self.joint_damping_nm_s_per_rad, dtype=float
            )
        if self.pressure_max_pa is not None:
            kwargs["limits"] = replace(device_limits(), pressure_max_pa=self.pressure_max_pa)
        return kwargs


def build_simulation(
    *,
    upper_arm_m: float = 0.30,
    forearm_m: float = 0.22,
    load: ArmLoad | None = None,
    q0_rad: np.ndarray | None = None,
    controller_mass_scale: dict[str, float] | None = None,
    gains: ImpedanceGains = TABLE_IV_GAINS,
    params: HydraulicParams | None = None,
    design: SmithPredictorDesign | None = None,
    limits: SafetyLimits | None = None,
    power_on: bool = True,
    seed: int = 0,
    support_r1_m: float | None = None,
    joint_coulomb_nm: np.ndarray | None = None,
    joint_damping_nm_s_per_rad: np.ndarray | None = None,
) -> Simulation:
    """A ready simulation: plant with ``load`` attached at ``q0_rad``, station powered on.

    ``limits`` default to the device's own (:func:`~controller.control.station.device_limits`),
    which
    is what the paper's experiments ran at; a protocol dry-run passes the patient's.

    ``support_r1_m``: the weight-support linkage's spring position (Section II-B, 0.075-0.158 m,
    :mod:`controller.sim.support`), None for no linkage (the paper's table experiments). The
    controller is not told it and need not be: the lab enters r1 with the fit, but the linkage
    carries the base and puts no torque on the joints, so the gravity model (``load``, the arm
    the lab entered) has nothing to take off for it.

    ``joint_coulomb_nm``, ``joint_damping_nm_s_per_rad``: the plant's link-side friction per
    joint (None: the simulator's constants); the controller does not know it either way.
    """
    plant_model = ExoModel(upper_arm_m, forearm_m, load=load)
    ctl_model = ExoModel(upper_arm_m, forearm_m, load=load, mass_scale=controller_mass_scale)
    support = None if support_r1_m is None else SupportLinkage(support_r1_m)
    backend = SimBackend(
        plant_model,
        params,
        q0_rad=q0_rad,
        seed=seed,
        support=support,
        joint_coulomb_nm=joint_coulomb_nm,
        joint_damping_nm_s_per_rad=joint_damping_nm_s_per_rad,
    )
    if design is None:
        if params is not None:
            raise ValueError(
                "a plant with its own HydraulicParams needs its own torque-loop design; pass "
                "design=controller.design.bench.default_design(params)"
            )
        design = sim_design()
    controller = Controller(ctl_model, design, gains)
    station = Station(controller, limits or device_limits())
    sim = Simulation(station, backend)
    sim.step()  # one tick in OFF: the safety layer sees real sensor values before power on
    if power_on:
        sim.command_or_raise(CommandKind.POWER_ON)
    return sim
