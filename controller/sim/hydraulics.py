"""Simulated hydraulic series-elastic motors: servo valve, hoses, vane motor and torsion spring.

One :class:`HydraulicMotors` object simulates all four motors at once, vectorised over joints,
advanced one 1 kHz tick at a time. It is the nonlinear plant of the torque loop (Fig. 9 of the
paper): valve command (V) in, spring torque out, with the joint angle as an input from the
rigid-body simulation.

Signal path per joint
---------------------
0. The DAQ's analog output: the command is limited to +/-10 V, quantised to the 16-bit
   converter's step, and latched on the next sample clock (one tick later), as the hardware
   backend runs the cards.
1. Servo valve: the command (V) is limited to the amplifier's range, passes a small overlap
   dead band, and drives a second-order spool (about 300 Hz bandwidth) that saturates at full
   stroke.
2. Orifice flow: ``Q = Kv * s * sqrt(max(Ps - sign(s) * PL, 0))`` (square root of the pressure
   drop; ``s`` the spool position in [-1, 1], ``PL`` the load pressure).
3. Hoses (4 m between valve and motor): a short transport delay plus a second-order lag for the
   fluid inertia and the hose compliance. See docs/plant.md for how this reconciles the paper's
   "about 12 ms" delay with the -90 deg crossings of Table III.
4. Motor chambers: oil compressibility ``Ct * dPL/dt = Q - D * w_m - Cl * PL`` with leakage.
5. The supply: the four valves draw on one pump (``HydraulicMotors(shared_supply=True)``, the
   device). Its fixed flow feeds the supply line's compliance; the relief valve caps the
   pressure at the setting, and the pressure sags while the valves together draw more than
   the pump delivers. ``shared_supply=False`` gives every valve the full setting (the bench of
   Fig. 11, one motor at a time).
6. Vane motor and spring: the motor rotor is light compared with everything it drives, so it is
   treated as massless: it sticks while ``|D * PL - tau_s|`` is below the breakaway friction and
   slides otherwise with Coulomb plus viscous friction. The torsion spring gives
   ``tau_s = K_s * (theta_m - q)``.

Everything is SI: Pa, m^3/s, rad, N m. The per-tick update allocates no arrays: the per-joint
arithmetic runs in a loop compiled by numba (``_motor_kernel``, cached on disk after the first
run), which the offline runner's speed needs; ``HydraulicMotors._step_python`` is the same
arithmetic in Python, and the tests hold the two to identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from controller import device
from controller.device import DT_S, N_JOINTS

__all__ = ["HydraulicMotors", "HydraulicParams", "second_order_zoh"]

_ST_SPOOL, _ST_RATE, _ST_HF, _ST_HR, _ST_PL, _ST_TH, _ST_W, _ST_TAU, _ST_QV, _ST_AO, _ST_HY = range(
    11
)


@numba.njit(cache=True, nogil=True)
def _orifice(opening: float, p_port: float, ps: float, kv: float) -> tuple[float, float]:
    """The valve's metering flow ``kv * opening * sqrt(drop)`` against the load-side pressure
    ``p_port``, and its derivative with respect to the supply pressure (for the supply's
    update); the same arithmetic as :meth:`HydraulicMotors._step_python`'s step 2."""
    if opening > 0.0:
        drop = ps - p_port
    elif opening < 0.0:
        drop = ps + p_port
    else:
        drop = 0.0
    if drop <= 0.0:
        return 0.0, 0.0
    root = math.sqrt(drop)
    return kv * opening * root, 0.5 * kv * abs(opening) / root


@numba.njit(cache=True, nogil=True)
def _motor_step(
    pl: float,
    theta: float,
    w: float,
    q: float,
    qd: float,
    q_motor: float,
    ks: float,
    ct: float,
    dt: float,
    lim: float,
    coef: np.ndarray,
) -> tuple[float, float, float, float]:
    """The massless vane motor with stick-slip friction on its chambers, over ``dt``.

    ``pl`` the load pressure, ``theta`` and ``w`` the motor's angle and velocity, ``q``/``qd``
    the link side of the spring, ``q_motor`` the flow into the chambers, ``ct`` their
    compliance. Returns the new ``(pl, theta, w, tau_spring)``; the same arithmetic as
    :meth:`HydraulicMotors._step_python`'s step 4/5.
    """
    d, cl = coef[14], coef[16]
    f_break, f_coul, f_visc = coef[17], coef[18], coef[19]
    drive = d * pl - ks * (theta - q)
    c_ks = ct * ks / d
    w_slide = (q_motor - cl * pl + c_ks * qd) / (d + c_ks)
    if w != 0.0:
        slide = (w_slide > 0.0) == (w > 0.0) and w_slide != 0.0
    else:
        slide = abs(drive) > f_break and (w_slide > 0.0) == (drive > 0.0)
    if slide:
        w = w_slide
        theta += w * dt
        tau_s = ks * (theta - q)
        pl = (tau_s + math.copysign(f_coul, w) + f_visc * w) / d
    else:
        w = 0.0
        tau_s = ks * (theta - q)
        pl += dt / ct * (q_motor - cl * pl)
    pl = lim if pl > lim else (-lim if pl < -lim else pl)
    return pl, theta, w, tau_s


@numba.njit(cache=True, nogil=True)
def _line_and_motor(
    state: np.ndarray,
    line: np.ndarray,
    j: int,
    opening: float,
    ps: float,
    lim: float,
    q: float,
    qd: float,
    ks: float,
    coef: np.ndarray,
    lcoef: np.ndarray,
) -> tuple[float, float]:
    """The hose as a lumped-segment transmission line and the motor, for joint ``j``, over one
    tick in ``lcoef[1]`` substeps (the line's waves are far faster than the tick).

    ``line`` holds, per joint, the pressures of nodes 0 .. n-1 (node 0 at the valve; node n
    is the motor's chambers, ``state[_ST_PL]``) and then the flows of the n segments. Each
    segment is an inertance and a laminar resistance between two nodes, each node a compliance
    (symplectic Euler: flows from the pressures, then pressures from the new flows). The valve
    meters against node 0's pressure; the motor is the stick-slip motor of :func:`_motor_kernel`
    on node n. Returns the supply draw and its pressure derivative, averaged over the tick.
    """
    kv = coef[13]
    dt = coef[20]
    n = int(lcoef[0])
    nsub = int(lcoef[1])
    h_over_l, r_over_l, c_end, c_mid, c_last = lcoef[2], lcoef[3], lcoef[4], lcoef[5], lcoef[6]
    h = dt / nsub
    pl = state[_ST_PL, j]
    theta = state[_ST_TH, j]
    w = state[_ST_W, j]
    draw = 0.0
    conductance = 0.0
    q_valve = 0.0
    q_motor = 0.0
    tau_s = ks * (theta - q)
    for _ in range(nsub):
        p0 = line[0, j]
        q_valve, g = _orifice(opening, p0, ps, kv)
        draw += abs(q_valve)
        conductance += g
        for i in range(n):
            p_up = line[i, j]
            p_down = line[i + 1, j] if i + 1 < n else pl
            line[n + i, j] = (line[n + i, j] + h_over_l * (p_up - p_down)) / (1.0 + h * r_over_l)
        p_new = line[0, j] + h / c_end * (q_valve - line[n, j])
        line[0, j] = lim if p_new > lim else (-lim if p_new < -lim else p_new)
        for i in range(1, n):
            p_new = line[i, j] + h / c_mid * (line[n + i - 1, j] - line[n + i, j])
            line[i, j] = lim if p_new > lim else (-lim if p_new < -lim else p_new)
        q_motor = line[2 * n - 1, j]
        pl, theta, w, tau_s = _motor_step(pl, theta, w, q, qd, q_motor, ks, c_last, h, lim, coef)
    state[_ST_QV, j] = q_valve
    state[_ST_HF, j] = q_motor
    state[_ST_PL, j] = pl
    state[_ST_TH, j] = theta
    state[_ST_W, j] = w
    state[_ST_TAU, j] = tau_s
    return draw / nsub, conductance / nsub


@numba.njit(cache=True, nogil=True)
def _motor_kernel(
    state: np.ndarray,
    delay: np.ndarray,
    di: int,
    dly: int,
    cmds: np.ndarray,
    qs: np.ndarray,
    qds: np.ndarray,
    powered: bool,
    ps: float,
    lim: float,
    coef: np.ndarray,
    ks_arr: np.ndarray,
    line: np.ndarray,
    lcoef: np.ndarray,
) -> tuple[float, float]:
    """One tick of the four motors in place on ``state`` (rows as STATE_ROWS); the same
    arithmetic as :meth:`HydraulicMotors._step_python`, compiled. With ``lcoef[0] > 0`` the
    hose is a transmission line (:func:`_line_and_motor`; ``line`` its state), which only
    this compiled kernel implements.

    ``ps`` is the supply pressure at the valves this tick, ``lim`` the bound of the load
    pressure (the pump's setting). Returns the flow drawn from the supply (m^3/s) and its
    derivative with respect to ``ps`` (m^3/(s Pa)), for the supply's update."""
    av00, av01, av10, av11 = coef[0], coef[1], coef[2], coef[3]
    bv0, bv1 = coef[4], coef[5]
    ah00, ah01, ah10, ah11 = coef[6], coef[7], coef[8], coef[9]
    bh0, bh1 = coef[10], coef[11]
    ov, kv, ct = coef[12], coef[13], coef[15]
    dt, inv_fs = coef[20], coef[21]
    lsb, dac_max, latch = coef[22], coef[23], coef[24] > 0.0
    bias, half_hys, rate_max = coef[25], coef[26], coef[27]
    line_mode = lcoef[0] > 0.0
    draw = 0.0
    conductance = 0.0
    for j in range(cmds.shape[0]):
        v = cmds[j]
        v = dac_max if v > dac_max else (-dac_max if v < -dac_max else v)
        if lsb > 0.0:
            v = math.floor(v / lsb + 0.5) * lsb
        if latch:
            v, state[_ST_AO, j] = state[_ST_AO, j], v
        else:
            state[_ST_AO, j] = v
        if powered:
            cmd = v * inv_fs + bias
            cmd = 1.0 if cmd > 1.0 else (-1.0 if cmd < -1.0 else cmd)
            y = state[_ST_HY, j]
            if cmd > y + half_hys:
                y = cmd - half_hys
            elif cmd < y - half_hys:
                y = cmd + half_hys
            state[_ST_HY, j] = y
            cmd = y
        else:
            cmd = 0.0
            state[_ST_HY, j] = 0.0
        x = state[_ST_SPOOL, j]
        xr = state[_ST_RATE, j]
        x_new = av00 * x + av01 * xr + bv0 * cmd
        xr = av10 * x + av11 * xr + bv1 * cmd
        if rate_max > 0.0:
            step_max = rate_max * dt
            if x_new > x + step_max:
                x_new = x + step_max
            elif x_new < x - step_max:
                x_new = x - step_max
            xr = rate_max if xr > rate_max else (-rate_max if xr < -rate_max else xr)
        x = 1.0 if x_new > 1.0 else (-1.0 if x_new < -1.0 else x_new)
        state[_ST_SPOOL, j] = x
        state[_ST_RATE, j] = xr
        if ov > 0.0:
            ax = abs(x) - ov
            opening = math.copysign(ax / (1.0 - ov), x) if ax > 0.0 else 0.0
        else:
            opening = x
        if line_mode:
            dj, gj = _line_and_motor(
                state, line, j, opening, ps, lim, qs[j], qds[j], ks_arr[j], coef, lcoef
            )
            draw += dj
            conductance += gj
            continue
        pl = state[_ST_PL, j]
        q_valve, g = _orifice(opening, pl, ps, kv)
        draw += abs(q_valve)
        conductance += g
        state[_ST_QV, j] = q_valve
        if dly > 0:
            delayed = delay[di, j]
            delay[di, j] = q_valve
        else:
            delayed = q_valve
        hf = state[_ST_HF, j]
        hr = state[_ST_HR, j]
        q_motor = ah00 * hf + ah01 * hr + bh0 * delayed
        state[_ST_HR, j] = ah10 * hf + ah11 * hr + bh1 * delayed
        state[_ST_HF, j] = q_motor
        ks = ks_arr[j]
        pl, theta, w, tau_s = _motor_step(
            pl, state[_ST_TH, j], state[_ST_W, j], qs[j], qds[j], q_motor, ks, ct, dt, lim, coef
        )
        state[_ST_PL, j] = pl
        state[_ST_TH, j] = theta
        state[_ST_W, j] = w
        state[_ST_TAU, j] = tau_s
    return draw, conductance


@dataclass(frozen=True)
class HydraulicParams:
    """Physical parameters of the four hydraulic series-elastic motors (one set for all)."""

    supply_pressure_pa: float = device.SUPPLY_PRESSURE_HIGH_PA
    # Valve amplifier: +/- this many volts give full spool stroke (it saturates beyond).
    valve_full_scale_v: float = 1.45
    valve_bandwidth_hz: float = 300.0
    valve_damping: float = 0.7
    # Spool overlap as a fraction of full stroke: no flow inside it (small-signal nonlinearity).
    valve_overlap: float = 0.0
    # The spool's offset at zero command, as a fraction of full stroke, while the amplifier is
    # powered (without power the spool springs to centre).
    valve_null_bias: float = 0.0
    # Hysteresis: the width (fraction of full stroke) of the play between command and spool.
    valve_hysteresis: float = 0.0
    # The fastest the spool can move (full strokes per second; 0: no limit): the pilot
    # stage's flow limit, which lowers the bandwidth at large amplitudes. 800/s is about the
    # least that leaves the quoted 300 Hz intact at +/-40 % of stroke, the amplitude at which
    # valve makers commonly state the frequency response: 2 pi x 300 Hz x 0.4 = 754/s.
    valve_max_spool_rate_per_s: float = 800.0
    # Flow at full stroke with the whole supply pressure across the valve (m^3/s). This, the
    # chamber compliance and the motor friction below are not in the paper: they are fitted on
    # Table III (controller/design/calibrate.py, stored in calibration_table_iii.json beside
    # this module), from hand-chosen priors of 5.5e-4 m^3/s, 1.5e-13 m^3/Pa and 1.0 / 0.8 N m.
    valve_max_flow_m3_s: float = 6.010e-4
    hose_delay_s: float = 0.001
    hose_bandwidth_hz: float = 250.0
    hose_damping: float = 0.5
    # "lumped": the hose is the transport delay and line lag above, and its oil the chamber
    # compliance below. "line": the hose as a transmission line from its own dimensions
    # (hose_* and oil_* below; docs/plant.md, "The hose as a transmission line"); the delay,
    # the lag and the chamber compliance above are then not used.
    hose_model: str = "lumped"
    hose_length_m: float = 4.0
    hose_inner_diameter_m: float = 0.008
    # The effective bulk modulus of oil and hose wall (Pa); None: the value at which the two
    # hoses hold the lumped model's chamber compliance (less the motor's own).
    hose_bulk_modulus_pa: float | None = None
    hose_segments: int = 8
    hose_substeps: int = 10
    # A factor on the line's laminar (steady-flow) resistance: above 1 it stands for what the
    # line lacks, the unsteady friction and the hose wall's damping, which grow with frequency.
    hose_friction_factor: float = 1.0
    oil_density_kg_m3: float = 870.0
    # ISO VG 32 hydraulic oil at 40 deg C (32 mm^2/s x 870 kg/m^3).
    oil_viscosity_pa_s: float = 0.028
    # The motor's own chambers: about 10 ml a side of oil at 1.4 GPa, V / (4 beta).
    motor_chamber_compliance_m3_per_pa: float = 2.0e-5 / (4.0 * 1.4e9)
    # Oil volume on both sides (hose + chamber) over four times the effective bulk modulus.
    chamber_compliance_m3_per_pa: float = 1.463e-13
    leakage_m3_s_per_pa: float = 2.0e-13
    displacement_m3_per_rad: float = device.MOTOR_DISPLACEMENT_M3_PER_RAD
    breakaway_friction_nm: float = 1.081
    coulomb_friction_nm: float = 0.8644
    viscous_friction_nm_s_per_rad: float = 0.02
    spring_stiffness_nm_per_rad: tuple[float, ...] = field(
        default_factory=lambda: tuple(float(k) for k in device.SPRING_STIFFNESS_NM_PER_RAD)
    )
    # The pump unit that feeds all four valves (Section VI: a 7.5 kW electric motor drives
    # the pump): a fixed-displacement pump delivering what 85 % of 7.5 kW gives at the 8 MPa
    # setting, 8.0e-4 m^3/s (48 L/min), at either setting; a relief valve holds the setting.
    pump_flow_m3_s: float = 0.85 * 7.5e3 / device.SUPPLY_PRESSURE_HIGH_PA
    # Oil between the pump and the valves (pressure line and manifold, about 1 L at an
    # effective bulk modulus of 1 GPa); the paper names no accumulator, so there is none.
    supply_compliance_m3_per_pa: float = 1.0e-12
    # The DAQ's analog outputs that drive the valve amplifiers (PCI-6229: 16 bits over
    # +/-10 V): the command is limited to the range and quantised to one step.
    dac_range_v: float = 10.0
    dac_lsb_v: float = 20.0 / 65536.0
    # Hardware-timed single-point output (controller/hw/daq.py): what a tick writes is latched
    # on the next sample clock, one tick after the inputs it was computed from were sampled.
    # 0 applies the command at once (the simulator before 2026-12-22).
    daq_output_delay_ticks: int = 1


def second_order_zoh(
    bandwidth_hz: float, damping: float, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``w^2 / (s^2 + 2 z w s + w^2)``.

    Returns ``(A, B)`` of the discrete state ``[y, dy/dt]`` update ``x' = A x + B u`` with unit
    static gain.
    """
    from scipy.linalg import expm

    w = 2.0 * math.pi * bandwidth_hz
    Ac = np.array([[0.0, 1.0], [-w * w, -2.0 * damping * w]])
    Bc = np.array([[0.0], [w * w]])
    M = np.zeros((3, 3))
    M[:2, :2] = Ac * dt_s
    M[:2, 2:] = Bc * dt_s
    E = expm(M)
    return E[:2, :2].copy(), E[:2, 2].copy()


class HydraulicMotors:
    """Four hydraulic series-elastic motors advanced at the controller's tick.

    Parameters
    ----------
    params : HydraulicParams
        Physical parameters.
    dt_s : float
        Tick period (s).
    shared_supply : bool
        The four valves on one pump whose pressure sags under their joint draw (the device;
        default), or each valve on the full setting whatever the others draw (the bench).
    """

    def __init__(
        self,
        params: HydraulicParams | None = None,
        dt_s: float = DT_S,
        *,
        shared_supply: bool = True,
    ) -> None:
        self.p = params or HydraulicParams()
        self.shared_supply = shared_supply
        self.dt_s = dt_s
        p = self.p
        self.k_spring = np.asarray(p.spring_stiffness_nm_per_rad, dtype=float)
        if self.k_spring.shape != (N_JOINTS,):
            raise ValueError("spring_stiffness_nm_per_rad needs one value per joint (4)")
        self._lcoef, self._line = self._line_setup(p, dt_s)
        if p.daq_output_delay_ticks not in (0, 1):
            raise ValueError(
                f"daq_output_delay_ticks {p.daq_output_delay_ticks!r}: allowed are 0 (at once) "
                "and 1 (latched on the next sample clock)"
            )
        av, bv = second_order_zoh(p.valve_bandwidth_hz, p.valve_damping, dt_s)
        ah, bh = second_order_zoh(p.hose_bandwidth_hz, p.hose_damping, dt_s)
        self._av = tuple(float(v) for v in av.ravel())
        self._bv = tuple(float(v) for v in bv)
        self._ah = tuple(float(v) for v in ah.ravel())
        self._bh = tuple(float(v) for v in bh)
        self._ks_list = [float(k) for k in self.k_spring]
        self._ks_arr = np.array(self._ks_list)
        self._delay_n = max(0, round(p.hose_delay_s / dt_s))
        self._kv = p.valve_max_flow_m3_s / math.sqrt(p.supply_pressure_pa)
        #: The pump unit's setting (Pa): what the relief valve holds.
        self.supply_setting_pa = p.supply_pressure_pa
        #: The pressure at the valves (Pa): the setting, less the sag while the valves
        #: together draw more than the pump delivers (always the setting without a shared
        #: supply).
        self.supply_pressure_pa = p.supply_pressure_pa
        #: Flow drawn from the supply by the four valves in the last tick (m^3/s).
        self.supply_draw_m3_s = 0.0
        self.powered = True
        self._coef = np.array(
            [
                *self._av,
                *self._bv,
                *self._ah,
                *self._bh,
                p.valve_overlap,
                self._kv,
                p.displacement_m3_per_rad,
                p.chamber_compliance_m3_per_pa,
                p.leakage_m3_s_per_pa,
                p.breakaway_friction_nm,
                p.coulomb_friction_nm,
                p.viscous_friction_nm_s_per_rad,
                dt_s,
                1.0 / p.valve_full_scale_v,
                p.dac_lsb_v,
                p.dac_range_v,
                float(p.daq_output_delay_ticks),
                p.valve_null_bias,
                0.5 * p.valve_hysteresis,
                p.valve_max_spool_rate_per_s,
            ],
            dtype=float,
        )
        self.reset()

    # -- state -----------------------------------------------------------------------------
    #: Rows of the motors' state array; each is also an attribute (a (4,) view).
    STATE_ROWS = (
        "spool",
        "spool_rate",
        "hose_flow",
        "hose_flow_rate",
        "load_pressure_pa",
        "motor_angle_rad",
        "motor_velocity_rad_s",
        "spring_torque_nm",
        "valve_flow_m3_s",
        "dac_output_v",
        "valve_hysteresis_out",
    )
    spool: np.ndarray
    spool_rate: np.ndarray
    hose_flow: np.ndarray
    hose_flow_rate: np.ndarray
    load_pressure_pa: np.ndarray
    motor_angle_rad: np.ndarray
    motor_velocity_rad_s: np.ndarray
    spring_torque_nm: np.ndarray
    valve_flow_m3_s: np.ndarray
    dac_output_v: np.ndarray
    valve_hysteresis_out: np.ndarray

    def reset(self, joint_angle_rad: np.ndarray | None = None) -> None:
        """Put the motors at rest with relaxed springs at ``joint_angle_rad``."""
        q = np.zeros(N_JOINTS) if joint_angle_rad is None else np.asarray(joint_angle_rad, float)
        # One state array with a named (4,) view per row: the tick reads it as nested lists in
        # one call and writes it back in one assignment.
        self._state = np.zeros((len(self.STATE_ROWS), N_JOINTS))
        for i, name in enumerate(self.STATE_ROWS):
            setattr(self, name, self._state[i])
        self.motor_angle_rad[:] = q
        self._delay = [[0.0] * N_JOINTS for _ in range(max(self._delay_n, 1))]
        self._delay_arr = np.zeros((max(self._delay_n, 1), N_JOINTS))
        self._delay_i = 0
        # The same torques as a list of floats, for callers that work per joint.
        self.spring_torque_list = [0.0] * N_JOINTS
        self.supply_pressure_pa = self.supply_setting_pa
        self.supply_draw_m3_s = 0.0
        self._line[:] = 0.0

    @staticmethod
    def _line_setup(p: HydraulicParams, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The transmission line's coefficients and its state array (docs/plant.md)."""
        if p.hose_model == "lumped":
            return np.zeros(7), np.zeros((1, N_JOINTS))
        if p.hose_model != "line":
            raise ValueError(f"hose_model {p.hose_model!r}: allowed are 'lumped' and 'line'")
        n, nsub = p.hose_segments, p.hose_substeps
        if not (isinstance(n, int) and 2 <= n <= 64):
            raise ValueError(f"hose_segments {n!r}: allowed is a whole number from 2 to 64")
        if not (isinstance(nsub, int) and 1 <= nsub <= 200):
            raise ValueError(f"hose_substeps {nsub!r}: allowed is a whole number from 1 to 200")
        area = math.pi * p.hose_inner_diameter_m**2 / 4.0
        seg = p.hose_length_m / n
        beta = p.hose_bulk_modulus_pa or HydraulicMotors.equivalent_bulk_modulus_pa(p)
        # The load flow goes out through one hose and back through the other, driven by the
        # load pressure: per segment twice one hose's inertance and resistance, half its
        # compliance.
        inertance = 2.0 * p.oil_density_kg_m3 * seg / area
        laminar = 2.0 * 128.0 * p.oil_viscosity_pa_s * seg / (math.pi * p.hose_inner_diameter_m**4)
        resistance = laminar * p.hose_friction_factor
        c_seg = area * seg / (2.0 * beta)
        h = dt_s / nsub
        lcoef = np.array(
            [
                float(n),
                float(nsub),
                h / inertance,
                resistance / inertance,
                0.5 * c_seg,
                c_seg,
                0.5 * c_seg + p.motor_chamber_compliance_m3_per_pa,
            ]
        )
        return lcoef, np.zeros((2 * n, N_JOINTS))

    @staticmethod
    def equivalent_bulk_modulus_pa(p: HydraulicParams) -> float:
        """The effective bulk modulus at which the two hoses of ``p`` hold the lumped model's
        chamber compliance less the motor's own: ``beta = A L / (2 (Ct - C_motor))``."""
        area = math.pi * p.hose_inner_diameter_m**2 / 4.0
        held = p.chamber_compliance_m3_per_pa - p.motor_chamber_compliance_m3_per_pa
        return area * p.hose_length_m / (2.0 * held)

    @property
    def line_pressures_pa(self) -> np.ndarray:
        """The transmission line's node pressures, valve end first ((n, 4) view; (0, 4) for
        the lumped hose); the motor's node is :attr:`load_pressure_pa`."""
        n = int(self._lcoef[0])
        return self._line[:n]

    def set_load_pressure(self, load_pressure_pa: np.ndarray) -> None:
        """Hold the oil at rest at ``load_pressure_pa`` (the line's every node too)."""
        self.load_pressure_pa[:] = load_pressure_pa
        n = int(self._lcoef[0])
        if n:
            self._line[:n] = self.load_pressure_pa
            self._line[n:] = 0.0

    def set_supply_pressure(self, pressure_pa: float) -> None:
        """Change the pump unit's setting (Section II-F: high or low, Pa).

        Lowering it opens the relief valve: the pressure at the valves drops to the new
        setting at once. Raising it lets the pump build the pressure up (its flow into the
        supply line's compliance), within milliseconds.
        """
        self.supply_setting_pa = float(pressure_pa)
        if not self.shared_supply or self.supply_pressure_pa > self.supply_setting_pa:
            self.supply_pressure_pa = self.supply_setting_pa

    def _update_supply(self, draw: float, conductance: float) -> None:
        """The supply line after this tick's draw: ``C dPs/dt = Q_pump - Q_valves(Ps)``.

        Backward Euler, with the valves' draw linearised about this tick's pressure
        (``conductance`` = dQ/dPs), so the update is stable for any compliance; the relief
        valve caps the pressure at the setting.
        """
        self.supply_draw_m3_s = draw
        if not self.shared_supply:
            return
        p = self.p
        k = self.dt_s / p.supply_compliance_m3_per_pa
        ps = self.supply_pressure_pa + k * (p.pump_flow_m3_s - draw) / (1.0 + k * conductance)
        setting = self.supply_setting_pa
        self.supply_pressure_pa = setting if ps > setting else (0.0 if ps < 0.0 else ps)

    @property
    def chamber_pressures_pa(self) -> tuple[np.ndarray, np.ndarray]:
        """Pressures in chambers A and B of a symmetric valve/motor: ``(Ps +/- PL) / 2``."""
        ps = self.supply_pressure_pa
        return 0.5 * (ps + self.load_pressure_pa), 0.5 * (ps - self.load_pressure_pa)

    # -- dynamics --------------------------------------------------------------------------
    def step(
        self, valve_command_v: np.ndarray, joint_angle_rad: np.ndarray, joint_velocity: np.ndarray
    ) -> np.ndarray:
        """Advance one tick; return the spring torque acting on the joints (N m, (4,)).

        ``joint_angle_rad`` and ``joint_velocity`` (rad/s) are the link side of the springs at
        the start of the tick. The per-joint update runs in :func:`_motor_kernel`, compiled by
        numba (the offline runner's speed depends on it); :meth:`_step_python` is the same
        arithmetic in Python, which the tests hold it to.
        """
        dly = self._delay_n
        draw, conductance = _motor_kernel(
            self._state,
            self._delay_arr,
            self._delay_i,
            dly,
            valve_command_v,
            joint_angle_rad,
            joint_velocity,
            self.powered,
            self.supply_pressure_pa,
            max(self.supply_setting_pa, 1.0),
            self._coef,
            self._ks_arr,
            self._line,
            self._lcoef,
        )
        self._update_supply(draw, conductance)
        self.spring_torque_list[:] = self.spring_torque_nm.tolist()
        if dly > 0:
            self._delay_i = (self._delay_i + 1) % dly
        return self.spring_torque_nm

    def _step_python(
        self, valve_command_v: np.ndarray, joint_angle_rad: np.ndarray, joint_velocity: np.ndarray
    ) -> np.ndarray:
        """The reference implementation of :meth:`step` in plain Python floats (tests compare).

        ``joint_angle_rad`` and ``joint_velocity`` (rad/s) are the link side of the springs at the
        start of the tick. The update is written per joint in plain floats: for four joints
        that is several times faster than numpy's per-call overhead on (4,) arrays. The
        transmission-line hose is only compiled (its substeps would make this far too slow).
        """
        if self._lcoef[0] > 0:
            raise NotImplementedError("the Python reference covers the lumped hose only")
        p = self.p
        dt = self.dt_s
        inv_fs = 1.0 / p.valve_full_scale_v
        powered = self.powered
        ps = self.supply_pressure_pa
        # The load pressure stays within the pump's setting (the relief valves'): |PL| <= Ps.
        lim = max(self.supply_setting_pa, 1.0)
        lsb = p.dac_lsb_v
        dac_max = p.dac_range_v
        latch = p.daq_output_delay_ticks > 0
        bias = p.valve_null_bias
        half_hys = 0.5 * p.valve_hysteresis
        rate_max = p.valve_max_spool_rate_per_s
        draw = 0.0
        conductance = 0.0
        av00, av01, av10, av11 = self._av
        bv0, bv1 = self._bv
        ah00, ah01, ah10, ah11 = self._ah
        bh0, bh1 = self._bh
        ov = p.valve_overlap
        kv = self._kv
        d = p.displacement_m3_per_rad
        ct = p.chamber_compliance_m3_per_pa
        cl = p.leakage_m3_s_per_pa
        f_break = p.breakaway_friction_nm
        f_coul = p.coulomb_friction_nm
        f_visc = p.viscous_friction_nm_s_per_rad
        dly = self._delay_n
        di = self._delay_i
        row = self._delay[di] if dly > 0 else None
        state = self._state.tolist()
        spool, rate, hf_a, hr_a, pl_a, th_a, w_a, tau_a, qv_a, ao_a, hy_a = state
        ks_l = self._ks_list
        tau_l = self.spring_torque_list
        cmds = valve_command_v.tolist()
        qs = joint_angle_rad.tolist()
        qds = joint_velocity.tolist()
        for j in range(N_JOINTS):
            # 0. the DAQ's analog output: range, quantisation, the latch at the next clock
            v = cmds[j]
            v = dac_max if v > dac_max else (-dac_max if v < -dac_max else v)
            if lsb > 0.0:
                v = math.floor(v / lsb + 0.5) * lsb
            if latch:
                v, ao_a[j] = ao_a[j], v
            else:
                ao_a[j] = v
            # 1. valve amplifier (off without power enable: the spool springs to centre), null
            # bias, hysteresis (a play on the command), spool dynamics with a rate limit,
            # saturation at full stroke, overlap
            if powered:
                cmd = v * inv_fs + bias
                cmd = 1.0 if cmd > 1.0 else (-1.0 if cmd < -1.0 else cmd)
                y = hy_a[j]
                if cmd > y + half_hys:
                    y = cmd - half_hys
                elif cmd < y - half_hys:
                    y = cmd + half_hys
                hy_a[j] = y
                cmd = y
            else:
                cmd = 0.0
                hy_a[j] = 0.0
            x = spool[j]
            xr = rate[j]
            x_new = av00 * x + av01 * xr + bv0 * cmd
            xr = av10 * x + av11 * xr + bv1 * cmd
            if rate_max > 0.0:
                step_max = rate_max * dt
                if x_new > x + step_max:
                    x_new = x + step_max
                elif x_new < x - step_max:
                    x_new = x - step_max
                xr = rate_max if xr > rate_max else (-rate_max if xr < -rate_max else xr)
            x = 1.0 if x_new > 1.0 else (-1.0 if x_new < -1.0 else x_new)
            spool[j] = x
            rate[j] = xr
            if ov > 0.0:
                ax = abs(x) - ov
                opening = math.copysign(ax / (1.0 - ov), x) if ax > 0.0 else 0.0
            else:
                opening = x
            # 2. orifice flow
            pl = pl_a[j]
            if opening > 0.0:
                drop = ps - pl
            elif opening < 0.0:
                drop = ps + pl
            else:
                drop = 0.0
            if drop > 0.0:
                root = math.sqrt(drop)
                q_valve = kv * opening * root
                draw += abs(q_valve)
                conductance += 0.5 * kv * abs(opening) / root
            else:
                q_valve = 0.0
            qv_a[j] = q_valve
            # 3. hose: transport delay, then the line lag
            if row is not None:
                delayed = row[j]
                row[j] = q_valve
            else:
                delayed = q_valve
            hf = hf_a[j]
            hr = hr_a[j]
            q_motor = ah00 * hf + ah01 * hr + bh0 * delayed
            hr_a[j] = ah10 * hf + ah11 * hr + bh1 * delayed
            hf_a[j] = q_motor
            # 4./5. chambers, massless motor with stick-slip friction, spring
            ks = ks_l[j]
            q = qs[j]
            theta = th_a[j]
            w_old = w_a[j]
            drive = d * pl - ks * (theta - q)
            c_ks = ct * ks / d
            w_slide = (q_motor - cl * pl + c_ks * qds[j]) / (d + c_ks)
            if w_old != 0.0:
                slide = (w_slide > 0.0) == (w_old > 0.0) and w_slide != 0.0
            else:
                slide = abs(drive) > f_break and (w_slide > 0.0) == (drive > 0.0)
            if slide:
                w = w_slide
                theta += w * dt
                tau_s = ks * (theta - q)
                pl = (tau_s + math.copysign(f_coul, w) + f_visc * w) / d
            else:
                w = 0.0
                tau_s = ks * (theta - q)
                pl += dt / ct * (q_motor - cl * pl)
            pl = lim if pl > lim else (-lim if pl < -lim else pl)
            pl_a[j] = pl
            th_a[j] = theta
            w_a[j] = w
            tau_a[j] = tau_s
            tau_l[j] = tau_s
        self._state[:] = state
        self._update_supply(draw, conductance)
        if dly > 0:
            self._delay_i = (di + 1) % dly
        return self.spring_torque_nm
