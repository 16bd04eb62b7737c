"""The scene file: what the server tells the viewer about the session (``scene.json``).

The server writes it atomically (a temporary file, then ``os.replace``) into its data directory
(``<data_dir>/viewer/scene.json``) and the viewer reads it again whenever its modification time
or size changes. Its fields, all optional (SI units)::

    {"version": 1,
     "mode": "live" | "replay",
     "upper_arm_m": 0.30, "forearm_m": 0.22,          # the fitted segment lengths
     "patient_rom_rad": [[min, max], ... x4] | null,   # the patient's limits, q1..q4
     "recording": "/abs/path/trial.arrows" | null,    # mode "replay" only
     "title": "trial 3 of session ..."}                # shown in the view

Without a file (or with a field absent) the defaults hold: live, ``ExoModel``'s default lengths,
the device ROM (``controller.device``) as the patient's. A bad file is refused as a whole with a
message naming the field and what is allowed; the viewer then keeps its previous scene.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.device import (
    FOREARM_RANGE_M,
    N_JOINTS,
    ROM_MAX_RAD,
    ROM_MIN_RAD,
    UPPER_ARM_RANGE_M,
)

__all__ = [
    "DEFAULT_FOREARM_M",
    "DEFAULT_UPPER_ARM_M",
    "MODES",
    "SceneConfig",
    "SceneFileError",
    "parse_scene",
    "read_scene",
    "write_scene",
]

#: The lengths of ``ExoModel()`` without a fit (m).
DEFAULT_UPPER_ARM_M = 0.30
DEFAULT_FOREARM_M = 0.22
MODES = ("live", "replay")


class SceneFileError(ValueError):
    """The scene file cannot be used; the message names the field and what is allowed."""


@dataclass(frozen=True)
class SceneConfig:
    """What the scene shows besides the poses."""

    mode: str = "live"
    upper_arm_m: float = DEFAULT_UPPER_ARM_M
    forearm_m: float = DEFAULT_FOREARM_M
    patient_rom_rad: tuple[tuple[float, float], ...] = tuple(
        (float(a), float(b)) for a, b in zip(ROM_MIN_RAD, ROM_MAX_RAD, strict=True)
    )
    recording: str | None = None
    title: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {
            "version": 1,
            "mode": self.mode,
            "upper_arm_m": self.upper_arm_m,
            "forearm_m": self.forearm_m,
            "patient_rom_rad": [list(r) for r in self.patient_rom_rad],
            "recording": self.recording,
            "title": self.title,
        }


def _length(doc: dict[str, Any], key: str, allowed: tuple[float, float], default: float) -> float:
    v = doc.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SceneFileError(f"{key} {v!r} is not a number; allowed: {allowed[0]}-{allowed[1]} m")
    if not allowed[0] - 1e-9 <= float(v) <= allowed[1] + 1e-9:
        raise SceneFileError(f"{key} {v} m is out of range; allowed: {allowed[0]}-{allowed[1]} m")
    return float(v)


def parse_scene(doc: object) -> SceneConfig:
    """The scene of a decoded JSON document; :class:`SceneFileError` if a field is bad."""
    if not isinstance(doc, dict):
        raise SceneFileError(f"the scene file holds {type(doc).__name__}; allowed: an object")
    mode = doc.get("mode", "live")
    if mode not in MODES:
        raise SceneFileError(f"mode {mode!r} is unknown; allowed: {', '.join(MODES)}")
    lu = _length(doc, "upper_arm_m", UPPER_ARM_RANGE_M, DEFAULT_UPPER_ARM_M)
    lf = _length(doc, "forearm_m", FOREARM_RANGE_M, DEFAULT_FOREARM_M)
    rom_doc = doc.get("patient_rom_rad")
    rom = SceneConfig().patient_rom_rad
    if rom_doc is not None:
        ok = isinstance(rom_doc, list) and len(rom_doc) == N_JOINTS
        pairs: list[tuple[float, float]] = []
        for pair in rom_doc if ok else []:
            if not (
                isinstance(pair, list)
                and len(pair) == 2
                and all(isinstance(x, int | float) and math.isfinite(x) for x in pair)
                and pair[0] < pair[1]
            ):
                ok = False
                break
            pairs.append((float(pair[0]), float(pair[1])))
        if not ok:
            raise SceneFileError(
                f"patient_rom_rad {rom_doc!r} is not allowed; allowed: 4 pairs [min, max] of "
                "finite angles (rad), min < max, q1..q4"
            )
        rom = tuple(pairs)
    recording = doc.get("recording")
    if recording is not None and not isinstance(recording, str):
        raise SceneFileError(f"recording {recording!r} is not allowed; allowed: a path or null")
    if mode == "replay" and not recording:
        raise SceneFileError("mode 'replay' needs a recording (the path of a trial's .arrows file)")
    title = doc.get("title", "")
    if not isinstance(title, str):
        raise SceneFileError(f"title {title!r} is not allowed; allowed: a string")
    return SceneConfig(mode, lu, lf, rom, recording, title[:200])


def read_scene(path: Path) -> SceneConfig:
    """The scene in ``path`` (the defaults if there is no file)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return SceneConfig()
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneFileError(f"the scene file {path} is not JSON: {exc}") from None
    return parse_scene(doc)


def write_scene(path: Path, scene: SceneConfig) -> None:
    """Write ``scene`` to ``path`` atomically (a reader sees the old file or the new one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(scene.as_dict(), indent=1), encoding="utf-8")
    os.replace(tmp, path)
