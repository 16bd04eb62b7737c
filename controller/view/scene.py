"""The viser scene of one station: exoskeleton, patient's arm, reference ghost, ROM arcs,
joint torques and the safety state, and its per-frame update.

World frame as in controller/control/model.py: origin at the shoulder centre, x forward, y left,
z up, right arm. Each body of the pinocchio model (``abduction_link`` ... ``forearm``) is a
scene node posed at its frame's world placement; its shapes are children of it, in the body's
own frame. Joint *i*'s motor, its ROM arcs and its angle marker hang on the body the joint is
fixed in (``base`` for q1, ..., ``upper_arm`` for q4), so the arcs stay put while the joint turns.

The motors are coloured by |tau| / MAX_TORQUE_NM (green at 0, yellow at half, red at the
limit); every joint also has a label with its angle (deg) and torque (N m), so colour is never
the only signal. The safety state is a label above the shoulder and the colour of the marker
beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.control.model import JOINT_AXES, ExoModel
from controller.device import JOINT_LABELS, MAX_TORQUE_NM, N_JOINTS, ROM_MAX_RAD, ROM_MIN_RAD
from controller.view.config import SceneConfig
from controller.view.sources import Frame

__all__ = ["StationScene", "torque_colour"]

_SKIN = (224, 172, 138)
_EXO = (70, 80, 95)
_GHOST = (90, 160, 255)
_DEVICE_ARC = (150, 150, 150)
_PATIENT_ARC = (40, 110, 230)
_STATE_COLOURS = {
    "OK": (40, 170, 70),
    "ARMED": (230, 160, 20),
    "RUNNING": (30, 110, 230),
    "FAULT": (215, 40, 40),
    "ESTOP": (215, 40, 40),
    "STALE": (120, 120, 120),
}
# The body each joint is fixed in (its motor and arcs hang there), and the joints' axis points.
_PARENT = ("base", "abduction_link", "flexion_link", "upper_arm")
_MOVING = ("abduction_link", "flexion_link", "upper_arm", "forearm")
# Where joint i's arcs are centred, along its axis, and their radius (m), in the parent frame;
# q4's centre is moved to the elbow (z = -upper_arm) when the scene is built.
_ARC_CENTRE = ((-0.11, 0.0, 0.0), (0.0, -0.13, 0.0), (0.0, 0.0, -0.07), (0.0, -0.10, 0.0))
_ARC_RADIUS = (0.20, 0.20, 0.11, 0.17)
# The direction the arc's angle 0 points to (the link's rest direction), in the parent frame.
_ARC_ZERO = ((0.0, 0.0, -1.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
_Z_TO_X = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
_Z_TO_Y = (math.cos(math.pi / 4), -math.sin(math.pi / 4), 0.0, 0.0)
_MOTOR_AXIS_WXYZ = (_Z_TO_X, _Z_TO_Y, (1.0, 0.0, 0.0, 0.0), _Z_TO_Y)


def torque_colour(tau_nm: float) -> tuple[int, int, int]:
    """Green (0) -> yellow (half of MAX_TORQUE_NM) -> red (at or above the limit)."""
    x = min(abs(tau_nm) / MAX_TORQUE_NM, 1.0) if math.isfinite(tau_nm) else 1.0
    if x < 0.5:
        return (int(40 + 430 * x), 180, 60)
    return (235, int(180 - 300 * (x - 0.5)), 40)


def _rotation(axis: npt.NDArray[np.float64], angle: float) -> npt.NDArray[np.float64]:
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: npt.NDArray[np.float64] = np.eye(3) + math.sin(angle) * kx
    out += (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def _arc(j: int, centre: npt.NDArray[np.float64], radius: float, lo: float, hi: float) -> Any:
    n = max(int(abs(hi - lo) / math.radians(4.0)), 2) + 1
    zero = np.array(_ARC_ZERO[j])
    return np.array(
        [centre + radius * (_rotation(JOINT_AXES[j], a) @ zero) for a in np.linspace(lo, hi, n)]
    )


@dataclass
class _JointNodes:
    motor: Any
    marker: Any
    label: Any
    centre: npt.NDArray[np.float64]
    colour: tuple[int, int, int] = (0, 0, 0)


class StationScene:
    """Builds the scene on a ``viser.ViserServer`` and poses it from :class:`Frame` s."""

    def __init__(self, server: Any) -> None:
        self.server = server
        self.config: SceneConfig | None = None
        self.model: ExoModel | None = None
        self._bodies: dict[str, Any] = {}
        self._ghost: dict[str, Any] = {}
        self._joints: list[_JointNodes] = []
        self._state_text = ""
        self._last_q: npt.NDArray[np.float64] | None = None
        self._last_ref: npt.NDArray[np.float64] | None = None
        self._label_count = 0
        scene = server.scene
        scene.set_up_direction("+z")
        # Cheap to draw (a console PC may render in software): no environment map, no shadows.
        scene.configure_environment_map(hdri=None)
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        scene.add_grid(
            "/floor", width=1.6, height=1.6, position=(0.0, 0.0, -0.75), shadow_opacity=0.0
        )
        server.initial_camera.position = (0.80, -0.95, 0.05)
        server.initial_camera.look_at = (0.0, -0.12, -0.22)
        self._status = scene.add_label(
            "/status/text",
            "starting",
            position=(0.0, 0.0, 0.30),
            font_screen_scale=1.4,
            anchor="bottom-center",
        )
        self._status_marker = scene.add_icosphere(
            "/status/marker", radius=0.03, color=_STATE_COLOURS["STALE"], position=(0.0, 0, 0.25)
        )
        self._title = scene.add_label(
            "/status/title", "", position=(0.0, 0.0, 0.42), anchor="bottom-center"
        )

    # --- building -----------------------------------------------------------------------------

    def build(self, config: SceneConfig) -> None:
        """(Re)build every shape for ``config`` (lengths, patient limits, title)."""
        self.config = config
        self.model = ExoModel(config.upper_arm_m, config.forearm_m)
        lu, lf = config.upper_arm_m, config.forearm_m
        scene = self.server.scene
        for handle in (*self._bodies.values(), *self._ghost.values()):
            handle.remove()
        for nodes in self._joints:
            nodes.label.remove()
        self._bodies.clear()
        self._ghost.clear()
        self._joints.clear()
        self._title.text = config.title or ("replay" if config.mode == "replay" else "live")
        for body in ("base", *_MOVING):
            self._bodies[body] = scene.add_frame(f"/exo/{body}", show_axes=False)
        base = "/exo/base"
        scene.add_box(
            f"{base}/trunk",
            color=(200, 200, 205),
            dimensions=(0.20, 0.30, 0.55),
            position=(0.0, 0.23, -0.22),
            opacity=0.35,
        )
        scene.add_icosphere(f"{base}/shoulder", radius=0.05, color=_SKIN)
        scene.add_box(
            f"{base}/support", color=_EXO, dimensions=(0.03, 0.03, 0.55), position=(-0.16, 0, 0.2)
        )
        self._arm_shapes("/exo", lu, lf, opacity=None, exo_colour=_EXO, arm_colour=_SKIN)
        for g in ("upper_arm", "forearm"):
            self._ghost[g] = scene.add_frame(f"/ghost/{g}", show_axes=False)
        self._arm_shapes("/ghost", lu, lf, opacity=0.25, exo_colour=_GHOST, arm_colour=_GHOST)
        dev = list(zip(ROM_MIN_RAD, ROM_MAX_RAD, strict=True))
        for j in range(N_JOINTS):
            parent = f"/exo/{_PARENT[j]}"
            centre = np.array(_ARC_CENTRE[j])
            if j == 3:
                centre = centre + np.array([0.0, 0.0, -lu])
            r = _ARC_RADIUS[j]
            motor = scene.add_cylinder(
                f"{parent}/motor_q{j + 1}",
                radius=0.04,
                height=0.07,
                color=torque_colour(0.0),
                position=tuple(centre),
                wxyz=_MOTOR_AXIS_WXYZ[j],
            )
            scene.add_spline_catmull_rom(
                f"{parent}/rom_device_q{j + 1}",
                points=_arc(j, centre, r, float(dev[j][0]), float(dev[j][1])),
                thickness=3.0,
                thickness_units="screen",
                color=_DEVICE_ARC,
            )
            lo, hi = config.patient_rom_rad[j]
            scene.add_spline_catmull_rom(
                f"{parent}/rom_patient_q{j + 1}",
                points=_arc(j, centre, r * 0.93, lo, hi),
                thickness=6.0,
                thickness_units="screen",
                color=_PATIENT_ARC,
            )
            marker = scene.add_icosphere(
                f"{parent}/angle_q{j + 1}", radius=0.013, color=(255, 255, 255), position=centre
            )
            label = scene.add_label(  # a column beside the arm: the joints' labels never overlap
                f"/labels/q{j + 1}",
                f"q{j + 1}",
                position=(0.0, -0.42, 0.12 - 0.075 * j),
                font_screen_scale=1.0,
                anchor="center-right",
            )
            self._joints.append(_JointNodes(motor, marker, label, centre))
        self._last_q = None

    def _arm_shapes(
        self,
        root: str,
        lu: float,
        lf: float,
        *,
        opacity: float | None,
        exo_colour: tuple[int, int, int],
        arm_colour: tuple[int, int, int],
    ) -> None:
        scene = self.server.scene
        ua, fa = f"{root}/upper_arm", f"{root}/forearm"
        scene.add_cylinder(
            f"{ua}/arm", radius=0.042, height=lu - 0.04, color=arm_colour,
            position=(0.0, 0.0, -lu / 2), opacity=opacity,
        )  # fmt: skip
        scene.add_box(
            f"{ua}/bar", color=exo_colour, dimensions=(0.035, 0.02, lu - 0.10),
            position=(0.0, -0.075, -(lu + 0.10) / 2), opacity=opacity,
        )  # fmt: skip
        scene.add_icosphere(f"{fa}/elbow", radius=0.038, color=arm_colour, opacity=opacity)
        scene.add_cylinder(
            f"{fa}/arm", radius=0.033, height=lf, color=arm_colour,
            position=(0.0, 0.0, -lf / 2), opacity=opacity,
        )  # fmt: skip
        scene.add_box(
            f"{fa}/bar", color=exo_colour, dimensions=(0.03, 0.02, lf * 0.8),
            position=(0.0, -0.075, -lf * 0.4), opacity=opacity,
        )  # fmt: skip
        scene.add_box(
            f"{fa}/hand", color=arm_colour, dimensions=(0.05, 0.025, 0.09),
            position=(0.0, 0.0, -lf - 0.05), opacity=opacity,
        )  # fmt: skip

    # --- updating -----------------------------------------------------------------------------

    def set_status(self, text: str, kind: str) -> None:
        """The safety label and its marker's colour (kind: a key of the colour table)."""
        if text != self._state_text:
            self._state_text = text
            self._status.text = text
            self._status_marker.color = _STATE_COLOURS.get(kind, _STATE_COLOURS["STALE"])

    def show(self, frame: Frame) -> bool:
        """Pose the scene from ``frame``; False if nothing moved enough to send."""
        assert self.model is not None and self.config is not None
        q, ref = frame.q_rad, frame.ref_q_rad
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(ref))):
            return False
        moved = (
            self._last_q is None
            or self._last_ref is None
            or float(np.max(np.abs(q - self._last_q))) > 2e-4
            or float(np.max(np.abs(ref - self._last_ref))) > 2e-4
        )
        self._label_count += 1
        labels_due = self._label_count % 12 == 0  # 5 Hz at 60 Hz
        if not moved and not labels_due:
            return False
        with self.server.atomic():
            if moved:
                self._last_q, self._last_ref = q.copy(), ref.copy()
                for name, (pos, wxyz) in self.model.frame_placements(q).items():
                    handle = self._bodies.get(name)
                    if handle is not None:
                        handle.position = pos
                        handle.wxyz = wxyz
                for name, (pos, wxyz) in self.model.frame_placements(ref).items():
                    handle = self._ghost.get(name)
                    if handle is not None:
                        handle.position = pos
                        handle.wxyz = wxyz
                for j, nodes in enumerate(self._joints):
                    r = _ARC_RADIUS[j] * 1.0
                    zero = np.array(_ARC_ZERO[j])
                    nodes.marker.position = nodes.centre + r * (
                        _rotation(JOINT_AXES[j], float(q[j])) @ zero
                    )
            for j, nodes in enumerate(self._joints):
                colour = torque_colour(float(frame.tau_nm[j]))
                if max(abs(a - b) for a, b in zip(colour, nodes.colour, strict=True)) > 12:
                    nodes.colour = colour
                    nodes.motor.color = colour
                if labels_due:
                    lo, hi = self.config.patient_rom_rad[j]
                    outside = "  OUTSIDE patient range" if not lo <= q[j] <= hi else ""
                    nodes.label.text = (
                        f"q{j + 1} {JOINT_LABELS[j]}: {math.degrees(q[j]):.0f}°, "
                        f"{frame.tau_nm[j]:.1f} N m{outside}"
                    )
        return True
