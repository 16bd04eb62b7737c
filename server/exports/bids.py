"""Session export as a zip bundle in the BIDS-Motion layout, with Parquet and a SHA-256 manifest.

Layout of a bundle (``sub-<patient>_ses-<session>.zip``)::

    dataset_description.json, participants.tsv, participants.json, README, LICENSE
    sub-<p>/ses-<s>/motion/sub-<p>_ses-<s>_task-<task>_tracksys-LIMPACT_run-<n>_motion.tsv
                                                                      ..._channels.tsv
                                                                      ..._motion.json
                                                                      ..._events.tsv
                                                                      ..._events.json
    sourcedata/session.json                                     the session's metadata
    sourcedata/sub-<p>/ses-<s>/..._run-<n>_recording.parquet   full-rate data, every channel
    [sourcedata/.../..._run-<n>_recording.csv]                 on request
    .bidsignore                                                 names MANIFEST.sha256
    MANIFEST.sha256                                             "<sha256>  <path>" per file

The bundle is a valid BIDS dataset (``bids-validator-deno`` finds no error; the warnings it
still gives are for facts the console does not hold, tests/server/test_bids_validator.py):
``sourcedata/`` is BIDS's place for data in any format, so the session's record lives there;
``MANIFEST.sha256`` stays at the root, where ``sha256sum -c MANIFEST.sha256`` checks every
other file of the unzipped bundle, and ``.bidsignore`` tells BIDS tools that it is not part of
the dataset.

BIDS-Motion rules followed (BIDS 1.9): the ``_motion.tsv`` has no header, one column per row of
``_channels.tsv`` (required columns name, component, type, tracked_point, units; here also
description); the tracked points are the four joints; joint angles are type JNTANG in degrees;
there is no torque type, so torques and velocities are MISC with their units; ``_motion.json``
carries TaskName, SamplingFrequency, TrackingSystemName, the equipment and the channel counts;
``_events.tsv`` has onset, duration and trial_type, one row per block repetition of the trial,
described by ``_events.json``. The Parquet keeps each column's unit in its field metadata and
the units (JSON) and the sampling rate in the schema's metadata. Text is written by Arrow's CSV
writer (C++), which keeps a 30-minute session well inside a minute.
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

from server import __version__
from server.trials.recording import Recording, read_recording, sha256_file

__all__ = [
    "BIDS_VERSION",
    "MANIFEST_NAME",
    "SESSION_JSON",
    "ExportTrial",
    "bids_label",
    "export_session",
]

BIDS_VERSION = "1.9.0"
TRACKING_SYSTEM = "LIMPACT"
SAMPLING_FREQUENCY_HZ = 1000.0
#: Where a bundle keeps its checksums (at the root, named in ``.bidsignore``).
MANIFEST_NAME = "MANIFEST.sha256"
#: Where a bundle keeps the session's record (bundles before issue 14: ``session.json``).
SESSION_JSON = "sourcedata/session.json"
MANUFACTURER = "University of Twente"
MODEL_NAME = "LIMPACT hydraulic upper-limb exoskeleton"
SOFTWARE = "limpact-console"
LICENSE = "Proprietary"
_LICENSE_TEXT = (
    "This dataset holds pseudonymised clinical data recorded with the LIMPACT console.\n"
    "The export grants no license to copy, share or publish it: its use is bound by the\n"
    "participant's consent and the agreements of the institution that recorded it.\n"
)

# (recorded channel group, BIDS type, component, description, unit, scale from SI)
_MOTION_COLUMNS = (
    ("q", "JNTANG", "n/a", "measured joint angle", "deg", 180.0 / np.pi),
    ("ref_q", "JNTANG", "n/a", "reference joint angle (the protocol's)", "deg", 180.0 / np.pi),
    ("qd", "MISC", "n/a", "measured joint velocity", "deg/s", 180.0 / np.pi),
    ("tau_meas", "MISC", "n/a", "measured joint torque", "N.m", 1.0),
    ("ref_tau", "MISC", "n/a", "reference joint torque (the protocol's)", "N.m", 1.0),
    ("tau_ref", "MISC", "n/a", "joint torque commanded by the controller", "N.m", 1.0),
)
_JOINT_POINTS = ("shoulder_abduction", "shoulder_flexion", "shoulder_rotation", "elbow_flexion")
# BIDS-Motion's channel types; the recommended <TYPE>ChannelCount of each (0 where none)
_MOTION_TYPES: tuple[str, ...] = (
    "ACCEL",
    "ANGACCEL",
    "GYRO",
    "JNTANG",
    "LATENCY",
    "MAGN",
    "MISC",
    "ORNT",
    "POS",
    "VEL",
)
# BIDS's levels of participants.tsv's sex; the console's "unknown" is BIDS's n/a
_SEX = {"female": "female", "male": "male", "other": "other"}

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
    recording_path: Path | bytes  # the file, or its bytes (from the database's chunks)
    events: Sequence[tuple[float, float, str]] = ()  # (onset_s, duration_s, trial_type)
    metadata: dict[str, Any] = field(default_factory=dict)
    task_description: str = ""


def _channels_tsv() -> tuple[str, list[tuple[str, str, float]]]:
    rows = ["name\tcomponent\ttype\ttracked_point\tunits\tdescription"]
    columns: list[tuple[str, str, float]] = []
    for group, typ, comp, what, unit, scale in _MOTION_COLUMNS:
        for j in range(4):
            name = f"{group}_q{j + 1}"
            point = _JOINT_POINTS[j]
            rows.append(f"{name}\t{comp}\t{typ}\t{point}\t{unit}\t{what}, {point}")
            columns.append((name, unit, scale))
    return "\n".join(rows) + "\n", columns


def _channel_counts(columns: list[tuple[str, str, float]]) -> dict[str, int]:
    kinds = {f"{group}_q{j + 1}": typ for group, typ, *_ in _MOTION_COLUMNS for j in range(4)}
    types = [kinds[name] for name, _, _ in columns]
    return {f"{t}ChannelCount": types.count(t) for t in _MOTION_TYPES}


def _motion_table(rec: Recording, columns: list[tuple[str, str, float]]) -> pa.Table:
    arrays = [
        pa.array((rec.channels[name].astype(np.float64) * scale).astype(np.float32))
        for name, _, scale in columns
    ]
    return pa.table(arrays, names=[c[0] for c in columns])


def _sampling_frequency(rec: Recording) -> float:
    try:
        return float(rec.metadata.get("sampling_frequency_hz", SAMPLING_FREQUENCY_HZ))
    except ValueError:
        return SAMPLING_FREQUENCY_HZ


def _effective_frequency(rec: Recording) -> float | None:
    """Samples per second of UTC time over the recording (None below two samples)."""
    if rec.n_samples < 2:
        return None
    span = float(rec.utc_s[-1] - rec.utc_s[0])
    if not np.isfinite(span) or span <= 0:
        return None
    return round((rec.n_samples - 1) / span, 3)


def _source_table(rec: Recording) -> pa.Table:
    """Every recorded channel at full rate, in SI units, with the units and the sampling rate
    in the schema's metadata (and each unit in its field's metadata too)."""
    units = {"tick": "tick", "utc_s": "s", **rec.units}
    data: dict[str, np.ndarray] = {"tick": rec.ticks, "utc_s": rec.utc_s, **rec.channels}
    fields = [
        pa.field(name, pa.from_numpy_dtype(values.dtype), metadata={"unit": units.get(name, "")})
        for name, values in data.items()
    ]
    meta = {
        **rec.metadata,
        "sampling_frequency_hz": f"{_sampling_frequency(rec):g}",
        "units": json.dumps({name: units.get(name, "") for name in data}),
        "time_base": "tick: the controller's sample index, one per 1/sampling_frequency_hz s",
    }
    schema = pa.schema(fields, metadata=meta)
    return pa.table([pa.array(v) for v in data.values()], schema=schema)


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


def _events_json() -> dict[str, Any]:
    return {
        "onset": {
            "Description": "Start of a block repetition, from the recording's first sample",
            "Units": "s",
        },
        "duration": {"Description": "Duration of the block repetition", "Units": "s"},
        "trial_type": {
            "Description": "The block repetition played: the block's label in the protocol, "
            "else '<kind> <block>.<repetition>' (for example 'torque_prbs 1.1')",
        },
        "StimulusPresentation": {
            "SoftwareName": "LIMPACT controller",
            "SoftwareVersion": __version__,
        },
    }


def _participants(sub: str, p: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    sex = _SEX.get(str(p.get("sex")), "n/a")
    year = p.get("year_of_birth")
    tsv = f"participant_id\tsex\tyear_of_birth\n{sub}\t{sex}\t{year if year else 'n/a'}\n"
    sidecar = {
        "participant_id": {"Description": "The patient's pseudonymised code (letters, digits)"},
        "sex": {
            "Description": "Sex as recorded by the console; n/a: unknown",
            "Levels": {"female": "female", "male": "male", "other": "other"},
        },
        "year_of_birth": {
            "Description": "Year of birth (the console records no birth date)",
            "Format": "integer",
        },
    }
    return tsv, sidecar


def export_session(
    out_path: str | Path,
    *,
    subject: str,
    session: str,
    trials: Sequence[ExportTrial],
    session_metadata: dict[str, Any],
    participant: dict[str, Any] | None = None,
    authors: Sequence[str] = (),
    csv: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Write the session bundle to ``out_path`` (a .zip); return a summary with the manifest.

    ``authors``: dataset_description.json's Authors (the people who recorded and exported the
    session). ``progress(fraction, message)`` is called as the work goes on.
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

    def put_json(zf: zipfile.ZipFile, name: str, value: Any) -> None:
        put(zf, name, json.dumps(value, indent=2, default=str) + "\n")

    description: dict[str, Any] = {
        "Name": f"LIMPACT session {session}",
        "BIDSVersion": BIDS_VERSION,
        "DatasetType": "raw",
        "License": LICENSE,
    }
    names = list(dict.fromkeys(a for a in authors if a))
    if names:
        description["Authors"] = names
    description["GeneratedBy"] = [
        {
            "Name": SOFTWARE,
            "Version": __version__,
            "Description": "Session export of the LIMPACT operator console",
        }
    ]
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        put(zf, ".bidsignore", f"{MANIFEST_NAME}\n")
        put_json(zf, "dataset_description.json", description)
        participants_tsv, participants_json = _participants(sub, participant or {})
        put(zf, "participants.tsv", participants_tsv)
        put_json(zf, "participants.json", participants_json)
        put(
            zf,
            "README",
            "Exported by the LIMPACT console. Joint angles in degrees (JNTANG);"
            " torques, velocities in MISC channels with their units. Full-rate data of every"
            " recorded channel (SI units) in sourcedata/ as Parquet, the session's record"
            f" (patient, fit, checklists, events, every trial) in {SESSION_JSON}."
            f" {MANIFEST_NAME} has the SHA-256 of every other file"
            f" (sha256sum -c {MANIFEST_NAME}).\n",
        )
        put(zf, "LICENSE", _LICENSE_TEXT)
        put_json(zf, SESSION_JSON, session_metadata)
        for k, trial in enumerate(trials):
            say(k / total, f"trial {trial.run}: reading the recording")
            rec = read_recording(trial.recording_path, name=f"the recording of run {trial.run}")
            task = bids_label(trial.task)
            stem = f"{sub}_{ses}_task-{task}_tracksys-{TRACKING_SYSTEM}_run-{trial.run}"
            base = f"{sub}/{ses}/motion/{stem}"
            rate = _sampling_frequency(rec)
            say((k + 0.2) / total, f"trial {trial.run}: motion.tsv ({rec.n_samples} samples)")
            put(zf, f"{base}_motion.tsv", _tsv_bytes(_motion_table(rec, columns), header=False))
            put(zf, f"{base}_channels.tsv", channels_tsv)
            sidecar: dict[str, Any] = {
                "TaskName": task,
                "SamplingFrequency": rate,
                "TrackingSystemName": TRACKING_SYSTEM,
                "Manufacturer": MANUFACTURER,
                "ManufacturersModelName": MODEL_NAME,
                "SoftwareVersions": f"{SOFTWARE} {__version__}",
                "RecordingDuration": rec.n_samples / rate,
                "MotionChannelCount": len(columns),
                **_channel_counts(columns),
                "TrackedPointsCount": len(_JOINT_POINTS),
                "MissingValues": "nan",
                "SamplesLost": rec.gaps(),
                "RecordingTruncated": rec.truncated,
            }
            if trial.task_description:
                sidecar["TaskDescription"] = trial.task_description
            effective = _effective_frequency(rec)
            if effective is not None:
                sidecar["SamplingFrequencyEffective"] = effective
            sidecar["LIMPACT"] = trial.metadata
            put_json(zf, f"{base}_motion.json", sidecar)
            put(zf, f"{base}_events.tsv", _events_tsv(trial))
            put_json(zf, f"{base}_events.json", _events_json())
            say((k + 0.6) / total, f"trial {trial.run}: Parquet")
            table = _source_table(rec)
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
        zf.writestr(MANIFEST_NAME, lines)
    tmp.replace(out)
    say(1.0, "done")
    return {
        "path": str(out),
        "files": files,
        "manifest": manifest,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
    }
