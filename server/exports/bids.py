"""Session export as a zip bundle in the BIDS-Motion layout, with Parquet and a SHA-256 manifest.

Layout of a bundle (``sub-<patient>_ses-<session>.zip``)::

    dataset_description.json, participants.tsv, README
    sub-<p>/ses-<s>/motion/sub-<p>_ses-<s>_task-<task>_tracksys-LIMPACT_run-<n>_motion.tsv
                                                                      ..._channels.tsv
                                                                      ..._motion.json
                                                                      ..._events.tsv
    sourcedata/sub-<p>/ses-<s>/..._run-<n>_recording.parquet   full-rate data, every channel
    [sourcedata/.../..._run-<n>_recording.csv]                 on request
    session.json                                                the session's metadata
    MANIFEST.sha256                                             "<sha256>  <path>" per file

BIDS-Motion rules followed (BIDS 1.9): the ``_motion.tsv`` has no header, one column per row of
``_channels.tsv`` (required columns name, component, type, tracked_point, units); joint angles
are type JNTANG in degrees; there is no torque type, so torques, velocities, pressures and
valve commands are MISC with their units; ``_motion.json`` carries TaskName, SamplingFrequency
and TrackingSystemName; ``_events.tsv`` has onset, duration and trial_type, one row per block
repetition of the trial. Text is written by Arrow's CSV writer (C++), which keeps a 30-minute
session well inside a minute.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import tempfile
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from server.trials.recording import Recording, read_recording, sha256_file

__all__ = ["BIDS_VERSION", "ExportTrial", "bids_label", "export_session"]

BIDS_VERSION = "1.9.0"
TRACKING_SYSTEM = "LIMPACT"
SAMPLING_FREQUENCY_HZ = 1000.0

# (recorded channel group, BIDS type, component, tracked point, unit, scale from SI)
_MOTION_COLUMNS = (
    ("q", "JNTANG", "n/a", "joint", "deg", 180.0 / np.pi),
    ("ref_q", "JNTANG", "n/a", "joint_reference", "deg", 180.0 / np.pi),
    ("qd", "MISC", "n/a", "joint_velocity", "deg/s", 180.0 / np.pi),
    ("tau_meas", "MISC", "n/a", "joint_torque", "N.m", 1.0),
    ("ref_tau", "MISC", "n/a", "joint_reference_torque", "N.m", 1.0),
    ("tau_ref", "MISC", "n/a", "joint_commanded_torque", "N.m", 1.0),
)
_JOINT_POINTS = ("shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion")

Progress = Callable[[float, str], None]


def bids_label(text: str) -> str:
    """A BIDS label: letters and digits only (anything else dropped); never empty."""
    label = re.sub(r"[^A-Za-z0-9]", "", str(text))
    return label or "unnamed"


@dataclass
class ExportTrial:
    """One trial of the session to export."""

    run: int
    task: str
    recording_path: Path
    events: Sequence[tuple[float, float, str]] = ()  # (onset_s, duration_s, trial_type)
    metadata: dict[str, Any] = field(default_factory=dict)


def _channels_tsv() -> tuple[str, list[tuple[str, str, float]]]:
    rows = ["name\tcomponent\ttype\ttracked_point\tunits"]
    columns: list[tuple[str, str, float]] = []
    for group, typ, comp, point, unit, scale in _MOTION_COLUMNS:
        for j in range(4):
            name = f"{group}_q{j + 1}"
            rows.append(f"{name}\t{comp}\t{typ}\t{_JOINT_POINTS[j]}_{point}\t{unit}")
            columns.append((name, unit, scale))
    return "\n".join(rows) + "\n", columns


def _motion_table(rec: Recording, columns: list[tuple[str, str, float]]) -> pa.Table:
    arrays = [
        pa.array((rec.channels[name].astype(np.float64) * scale).astype(np.float32))
        for name, _, scale in columns
    ]
    return pa.table(arrays, names=[c[0] for c in columns])


def _tsv_bytes(table: pa.Table, *, header: bool, delimiter: str = "\t") -> bytes:
    sink = io.BytesIO()
    pacsv.write_csv(
        table,
        sink,
        write_options=pacsv.WriteOptions(
            include_header=header, delimiter=delimiter, quoting_style="none"
        ),
    )
    return sink.getvalue()


def _events_tsv(trial: ExportTrial) -> str:
    lines = ["onset\tduration\ttrial_type"]
    for onset, duration, kind in trial.events:
        lines.append(f"{onset:.3f}\t{duration:.3f}\t{kind}")
    return "\n".join(lines) + "\n"


def export_session(
    out_path: str | Path,
    *,
    subject: str,
    session: str,
    trials: Sequence[ExportTrial],
    session_metadata: dict[str, Any],
    participant: dict[str, Any] | None = None,
    csv: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write the session bundle to ``out_path`` (a .zip); return a summary with the manifest.

    ``progress(fraction, message)`` is called as the work goes on.
    """
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    sub, ses = f"sub-{bids_label(subject)}", f"ses-{bids_label(session)}"
    say = progress or (lambda f, m: None)
    channels_tsv, columns = _channels_tsv()
    manifest: dict[str, str] = {}
    files: list[str] = []
    tmp = out.with_suffix(out.suffix + ".part")
    total = max(1, len(trials))

    def put(zf: zipfile.ZipFile, name: str, data: bytes | str) -> None:
        raw = data.encode() if isinstance(data, str) else data
        zf.writestr(name, raw)
        manifest[name] = hashlib.sha256(raw).hexdigest()
        files.append(name)

    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        put(
            zf,
            "dataset_description.json",
            json.dumps(
                {
                    "Name": f"LIMPACT session {session}",
                    "BIDSVersion": BIDS_VERSION,
                    "DatasetType": "raw",
                    "GeneratedBy": [{"Name": "limpact-console"}],
                },
                indent=2,
            ),
        )
        p = participant or {}
        put(
            zf,
            "participants.tsv",
            "participant_id\tsex\tyear_of_birth\n"
            f"{sub}\t{p.get('sex', 'n/a')}\t{p.get('year_of_birth', 'n/a')}\n",
        )
        put(
            zf,
            "README",
            "Exported by the LIMPACT console. Joint angles in degrees (JNTANG);"
            " torques, velocities in MISC channels with their units. Full-rate data of every"
            " recorded channel (SI units) in sourcedata/ as Parquet.\n",
        )
        put(zf, "session.json", json.dumps(session_metadata, indent=2, default=str))
        for k, trial in enumerate(trials):
            say(k / total, f"trial {trial.run}: reading the recording")
            rec = read_recording(trial.recording_path)
            task = bids_label(trial.task)
            stem = f"{sub}_{ses}_task-{task}_tracksys-{TRACKING_SYSTEM}_run-{trial.run}"
            base = f"{sub}/{ses}/motion/{stem}"
            say((k + 0.2) / total, f"trial {trial.run}: motion.tsv ({rec.n_samples} samples)")
            put(zf, f"{base}_motion.tsv", _tsv_bytes(_motion_table(rec, columns), header=False))
            put(zf, f"{base}_channels.tsv", channels_tsv)
            put(
                zf,
                f"{base}_motion.json",
                json.dumps(
                    {
                        "TaskName": task,
                        "SamplingFrequency": SAMPLING_FREQUENCY_HZ,
                        "TrackingSystemName": TRACKING_SYSTEM,
                        "Manufacturer": "University of Twente (LIMPACT exoskeleton)",
                        "RecordingDuration": rec.n_samples / SAMPLING_FREQUENCY_HZ,
                        "MotionChannelCount": len(columns),
                        "JNTANGChannelCount": 8,
                        "MISCChannelCount": len(columns) - 8,
                        "SamplesLost": rec.gaps(),
                        "RecordingTruncated": rec.truncated,
                        "LIMPACT": trial.metadata,
                    },
                    indent=2,
                    default=str,
                ),
            )
            put(zf, f"{base}_events.tsv", _events_tsv(trial))
            say((k + 0.6) / total, f"trial {trial.run}: Parquet")
            table = pa.table({"tick": rec.ticks, "utc_s": rec.utc_s, **rec.channels})
            with tempfile.TemporaryDirectory() as td:
                pq_path = Path(td) / "r.parquet"
                pq.write_table(table, pq_path, compression="zstd")
                src = f"sourcedata/{sub}/{ses}/{stem}_recording.parquet"
                zf.write(pq_path, src)
                manifest[src] = sha256_file(pq_path)
                files.append(src)
            if csv:
                put(
                    zf,
                    f"sourcedata/{sub}/{ses}/{stem}_recording.csv",
                    _tsv_bytes(table, header=True, delimiter=","),
                )
        lines = "".join(f"{h}  {n}\n" for n, h in sorted(manifest.items()))
        zf.writestr("MANIFEST.sha256", lines)
    tmp.replace(out)
    say(1.0, "done")
    return {
        "path": str(out),
        "files": files,
        "manifest": manifest,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
    }
