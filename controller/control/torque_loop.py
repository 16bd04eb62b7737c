"""Joint torque loop: lead-lag controller with a Smith predictor (Fig. 9, Eq. 12 of the paper).

This is the run-time half. The design (the lead-lag of Eq. 12 and the 100 Hz Butterworth
discretised at 1 kHz, the identified motor plant, the delay) is made offline with
python-control (:mod:`controller.design.torque_design`) and reaches the controller as data: a
:class:`SmithPredictorDesign` of plain discrete state-space matrices, read from a JSON file
(:meth:`SmithPredictorDesign.load`; the simulated motors' design ships with
:mod:`controller.sim`). Nothing here imports python-control or scipy.

At run time :class:`TorqueLoop` evaluates, for all four joints at once::

    tau0_hat = P_hat u            (estimated response without delay)
    tau_hat  = z^-d tau0_hat      (estimated delayed response)
    tau_d    = F (tau - tau_hat)  (estimated disturbance, filtered)
    e        = r - tau0_hat - tau_d
    u        = C e                (valve command, V; limited to the amplifier range)

Every joint uses the same controller, as on the device.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.checks import check_int_range, check_positive
from controller.device import DT_S, N_JOINTS

__all__ = ["DESIGN_FORMAT", "DiscreteStateSpace", "SmithPredictorDesign", "TorqueLoop"]

#: The ``format`` of a design file; a file of another format is refused.
DESIGN_FORMAT = "limpact-torque-loop-design/1"


@dataclass(frozen=True, eq=False)
class DiscreteStateSpace:
    """A single-input single-output discrete system ``x' = A x + B u, y = C x + D u``.

    ``A`` is (n, n), ``B`` (n, 1), ``C`` (1, n), ``D`` (1, 1); ``dt`` is the sample time, s.
    The attribute names are python-control's, so that the design code can hand its systems over
    as they are.
    """

    A: npt.NDArray[np.float64]
    B: npt.NDArray[np.float64]
    C: npt.NDArray[np.float64]
    D: npt.NDArray[np.float64]
    dt: float = DT_S

    @classmethod
    def of(cls, sys: Any, name: str = "system") -> DiscreteStateSpace:
        """Copy ``A, B, C, D, dt`` of any state-space object (or mapping), checking the shapes."""

        def get(key: str) -> Any:
            return sys[key] if isinstance(sys, dict) else getattr(sys, key)

        try:
            mats = [np.array(get(k), dtype=np.float64, ndmin=2) for k in ("A", "B", "C", "D")]
            dt = float(get("dt"))
        except (TypeError, ValueError, KeyError, AttributeError) as exc:
            raise ValueError(f"{name} is not a state-space system: {exc}") from None
        a, b, c, d = mats
        n = a.shape[0]
        if a.shape != (n, n) or b.shape != (n, 1) or c.shape != (1, n) or d.shape != (1, 1):
            raise ValueError(
                f"{name} has shapes A {a.shape}, B {b.shape}, C {c.shape}, D {d.shape}; "
                "allowed A (n, n), B (n, 1), C (1, n), D (1, 1)"
            )
        if not all(np.all(np.isfinite(m)) for m in (a, b, c, d)):
            raise ValueError(f"{name} has values that are not finite")
        if not math.isclose(dt, DT_S):
            raise ValueError(f"{name} has dt {dt!r} s; allowed: {DT_S} s (the controller's tick)")
        return cls(a, b, c, d, dt)

    @property
    def order(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready matrices (lists of rows) and ``dt``."""
        return {k: getattr(self, k).tolist() for k in ("A", "B", "C", "D")} | {"dt": self.dt}


@dataclass(frozen=True, eq=False)
class SmithPredictorDesign:
    """A complete torque-loop design: controller, estimated plant, delay and filter.

    ``controller`` is V per N m, ``plant_estimate`` N m per V (strictly proper, no delay),
    ``filter`` the disturbance filter; all discrete at the controller's tick.
    """

    controller: DiscreteStateSpace
    plant_estimate: DiscreteStateSpace
    delay_ticks: int
    filter: DiscreteStateSpace
    valve_limit_v: float = 10.0
    #: Where the design came from (free text kept in the file: the plant it was identified on).
    source: str = ""

    def __post_init__(self) -> None:
        check_int_range("delay_ticks", self.delay_ticks, 0, 100)
        check_positive("valve_limit_v", self.valve_limit_v, "V")
        if np.any(np.abs(self.plant_estimate.D) > 0):
            raise ValueError("plant_estimate must be strictly proper (no direct feedthrough)")

    # -------------------------------------------------------------- as data
    def as_dict(self) -> dict[str, Any]:
        """The design file's content (see :meth:`from_dict`)."""
        return {
            "format": DESIGN_FORMAT,
            "source": self.source,
            "dt_s": DT_S,
            "delay_ticks": self.delay_ticks,
            "valve_limit_v": self.valve_limit_v,
            "controller": self.controller.as_dict(),
            "plant_estimate": self.plant_estimate.as_dict(),
            "filter": self.filter.as_dict(),
        }

    @classmethod
    def from_dict(cls, data: Any, name: str = "design") -> SmithPredictorDesign:
        """Read a design written by :meth:`as_dict`; every problem is a ``ValueError``."""
        if not isinstance(data, dict):
            raise ValueError(f"{name} must be a JSON object; got {type(data).__name__}")
        if data.get("format") != DESIGN_FORMAT:
            raise ValueError(
                f"{name} has format {data.get('format')!r}; allowed: {DESIGN_FORMAT!r}"
            )
        parts = {}
        for key in ("controller", "plant_estimate", "filter"):
            if not isinstance(data.get(key), dict):
                raise ValueError(f"{name} has no {key!r} system")
            parts[key] = DiscreteStateSpace.of(data[key], f"{name}: {key}")
        delay = data.get("delay_ticks")
        limit = data.get("valve_limit_v", 10.0)
        if not isinstance(delay, int) or isinstance(delay, bool):
            raise ValueError(f"{name} has delay_ticks {delay!r}; allowed: an integer 0..100")
        if not isinstance(limit, int | float) or isinstance(limit, bool):
            raise ValueError(f"{name} has valve_limit_v {limit!r}; allowed: a number of volts")
        return cls(
            parts["controller"],
            parts["plant_estimate"],
            delay,
            parts["filter"],
            float(limit),
            str(data.get("source", "")),
        )

    def save(self, path: str | Path) -> Path:
        """Write the design as JSON (full float precision)."""
        out = Path(path)
        out.write_text(json.dumps(self.as_dict(), indent=1) + "\n")
        return out

    @classmethod
    def load(cls, path: str | Path) -> SmithPredictorDesign:
        """Read a design file; a missing or malformed file is a ``ValueError`` naming it."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except OSError as exc:
            raise ValueError(
                f"torque-loop design {str(p)!r} cannot be read: {exc.strerror}"
            ) from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"torque-loop design {str(p)!r} is not JSON: {exc}") from None
        return cls.from_dict(data, f"torque-loop design {str(p)!r}")


class TorqueLoop:
    """Run-time torque loop for all joints (vectorised), fed every tick.

    The controller, the plant estimate, the delay line and the filter are stacked into one
    discrete state ``x`` (one column per joint), so a tick costs two small matrix products::

        [x'; u] = M x + N [r; tau; u_sat]      (the u row uses the inputs r, tau only)

    with the valve limit applied to ``u`` before the estimated plant sees it.

    Parameters
    ----------
    design : SmithPredictorDesign
        The discretised design; all joints share it.
    n_joints : int
        Number of joints (4 on the LIMPACT).
    """

    def __init__(self, design: SmithPredictorDesign, n_joints: int = N_JOINTS) -> None:
        self.design = design
        c, p, f = design.controller, design.plant_estimate, design.filter
        Ac, Bc = np.asarray(c.A), np.asarray(c.B)[:, 0]
        Cc, Dc = np.asarray(c.C)[0], float(np.asarray(c.D)[0, 0])
        Ap, Bp, Cp = np.asarray(p.A), np.asarray(p.B)[:, 0], np.asarray(p.C)[0]
        Af, Bf = np.asarray(f.A), np.asarray(f.B)[:, 0]
        Cf, Df = np.asarray(f.C)[0], float(np.asarray(f.D)[0, 0])
        nc, npl, nf = Ac.shape[0], Ap.shape[0], Af.shape[0]
        d = design.delay_ticks
        n = nc + npl + nf + d
        ic, ip, i_f, idl = 0, nc, nc + npl, nc + npl + nf
        # Row vectors over x: tau0_hat, tau_hat (delayed), e, u.
        y0 = np.zeros(n)
        y0[ip:i_f] = Cp
        y_hat = np.zeros(n)
        if d > 0:
            y_hat[idl + d - 1] = 1.0
        else:
            y_hat[:] = y0
        # ed = tau - y_hat ; yd = Cf xf + Df ed ; e = r - y0 - yd
        e_x = -y0 + Df * y_hat
        e_x[i_f:idl] -= Cf
        e_r, e_t = 1.0, -Df
        u_x = Dc * e_x
        u_x[ic:ip] += Cc
        u_r, u_t = Dc * e_r, Dc * e_t
        A = np.zeros((n, n))
        B = np.zeros((n, 3))  # columns: r, tau, u_sat
        A[ic:ip, ic:ip] = Ac
        A[ic:ip] += np.outer(Bc, e_x)
        B[ic:ip, 0] = Bc * e_r
        B[ic:ip, 1] = Bc * e_t
        A[ip:i_f, ip:i_f] = Ap
        B[ip:i_f, 2] = Bp
        A[i_f:idl, i_f:idl] = Af
        A[i_f:idl] -= np.outer(Bf, y_hat)
        B[i_f:idl, 1] = Bf
        if d > 0:
            A[idl] = y0
            for k in range(1, d):
                A[idl + k, idl + k - 1] = 1.0
        # Augmented state [x; r; tau] so that one product gives x' (before the u_sat term),
        # u, tau0_hat and e:  z = M [x; r; tau].
        M = np.zeros((n + 3, n + 2))
        M[:n, :n] = A
        M[:n, n] = B[:, 0]
        M[:n, n + 1] = B[:, 1]
        M[n, :n] = u_x
        M[n, n], M[n, n + 1] = u_r, u_t
        M[n + 1, :n] = y0
        M[n + 2, :n] = e_x
        M[n + 2, n], M[n + 2, n + 1] = e_r, e_t
        self._M = M
        self._Bu = B[:, 2:3].copy()  # column: how u_sat enters x'
        self._n = n
        self._nc = nc
        self._nj = n_joints
        self._limit = design.valve_limit_v
        self._filter_rows = slice(i_f, idl)
        # The filter's state at rest under a constant input of 1 N m, (I - Af)^-1 Bf: with it a
        # start finds the disturbance estimate already at the torque the spring holds.
        try:
            self._filter_rest = np.linalg.solve(np.eye(nf) - Af, Bf) if nf else np.zeros(0)
        except np.linalg.LinAlgError:  # a filter with an integrator has no rest state
            self._filter_rest = np.zeros(nf)
        self.reset()

    def reset(self, tau_meas_nm: np.ndarray | None = None) -> None:
        """Clear every state (controller, estimate, delay line, filter).

        ``tau_meas_nm``: the torque the springs hold now (N m per joint). A loop that starts at
        rest from zero sees that torque as a disturbance its filter takes about 10 ms to learn,
        and meanwhile drives the valves to "correct" it: a jolt of half the held torque on a
        patient's arm at every power-on. Given the torque, the filter starts at rest on it
        (the estimated disturbance equals it, the plant estimate and the delay line are zero),
        so a reference equal to the held torque leaves the output still.
        """
        self._xa = np.zeros((self._n + 2, self._nj))
        self._z = np.zeros((self._n + 3, self._nj))
        self._bu_u = np.zeros((self._n, self._nj))
        self.u = np.zeros(self._nj)
        self.tau0_hat = np.zeros(self._nj)
        if tau_meas_nm is not None:
            tau = np.asarray(tau_meas_nm, dtype=float)
            if tau.shape != (self._nj,) or not np.all(np.isfinite(tau)):
                raise ValueError(
                    f"tau_meas_nm {tau_meas_nm!r} is not allowed; allowed: {self._nj} finite "
                    "torques in N m"
                )
            self._xa[self._filter_rows] = np.outer(self._filter_rest, tau)

    @property
    def x(self) -> np.ndarray:
        """The stacked state (controller, plant estimate, filter, delay line) per joint."""
        return self._xa[: self._n]

    def update(self, tau_ref_nm: np.ndarray, tau_meas_nm: np.ndarray) -> np.ndarray:
        """One tick: reference and measured torque (N m) in, valve command (V) out."""
        n = self._n
        xa = self._xa
        xa[n] = tau_ref_nm
        xa[n + 1] = tau_meas_nm
        z = np.matmul(self._M, xa, out=self._z)
        u = z[n]
        lim = self._limit
        u_sat = self.u
        np.minimum(np.maximum(u, -lim, out=u_sat), lim, out=u_sat)
        x_new = z[:n]
        bu = np.multiply(self._Bu, u_sat, out=self._bu_u)
        x_new += bu
        ul = u_sat.tolist()
        if max(ul) >= lim or min(ul) <= -lim:
            # Anti-windup: while saturated and the error pushes further out, the controller
            # states keep their value (conditional integration).
            e = z[n + 2]
            windup = (u != u_sat) & (np.sign(e) == np.sign(u))
            if windup.any():
                x_new[: self._nc, windup] = xa[: self._nc, windup]
        xa[:n] = x_new
        self.tau0_hat[:] = z[n + 1]
        return u_sat
