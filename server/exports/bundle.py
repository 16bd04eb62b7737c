"""A session's export: gather its record and trials from the database, write the bundle
(:func:`server.exports.bids.export_session`), audit it.

Each trial's recording is read from this server's data directory if it is there and intact,
else from the database's chunks (:func:`server.trials.chunks.locate_recording`), so any station
of the installation exports every recording of the session; ``sourcedata/session.json`` lists
each with its SHA-256 (the recording station's), its size and where it was read from. An export
that could not include a recording is refused (409 naming the trial and its state): a trial
still running, a recording complete neither here nor in the database, or a stored chunk whose
checksum does not match (named). Trials refused at their start (no recording ever) or with an
empty or unreadable one (BIDS allows no empty data file) are listed there with the reason, not
exported. Event onsets are shifted to the recording's time: the recording
starts when the trial is armed, the program a few ticks later, at the first RUNNING sample.
``session.json`` also names the audit chain's head (seq, hash, time) as the export read it, an
anchor of the chain kept wherever the bundle goes. The dataset's Authors are the session's
operator and the exporting user (their account names).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import select

from controller.control.safety import SafetyState
from server.core.errors import ConflictError
from server.crud.sessions import get_session
from server.db.models import (
    UNFINISHED,
    AuditHead,
    Checklist,
    ChecklistStep,
    Fit,
    Patient,
    Protocol,
    SessionEvent,
    Trial,
    User,
    utcnow,
)
from server.domain import audit
from server.exports.bids import ExportTrial, bids_label, export_session
from server.trials.chunks import (
    RecordingCorruptError,
    RecordingUnavailableError,
    locate_recording,
)
from server.trials.recording import read_recording

if TYPE_CHECKING:  # the services are above the exports; only the type is needed here
    from server.services import AppServices

__all__ = ["export_session_bundle"]


def _program_offset_s(path: Path | bytes) -> float | None:
    """Time from the recording's first sample to the program's first (RUNNING) sample; None
    for a recording without samples."""
    rec = read_recording(path)
    if rec.n_samples == 0:
        return None
    state = rec.channels.get("safety_state")
    if state is None:
        return 0.0
    running = np.flatnonzero(state == int(SafetyState.RUNNING))
    return float(running[0]) / 1000.0 if running.size else 0.0


def _task_description(protocol: Protocol | None) -> str:
    """The protocol's description, else what its blocks play (``torque_prbs on q4, ...``)."""
    if protocol is None:
        return ""
    if protocol.description.strip():
        return protocol.description.strip()
    blocks = (protocol.body or {}).get("blocks") or []
    parts = [
        f"{b.get('kind', 'block')} on {', '.join(map(str, b.get('joints') or [])) or 'no joint'}"
        for b in blocks
        if isinstance(b, dict)
    ]
    if not parts:
        return ""
    return f"protocol {protocol.name!r} v{protocol.version}: " + "; ".join(parts)


def export_session_bundle(
    services: AppServices,
    *,
    session_id: str,
    out_dir: Path,
    actor: User,
    csv: bool = False,
    progress: Any = None,
) -> dict[str, Any]:
    """Write ``sub-<patient>_ses-<session>.zip`` into ``out_dir``; return the bundle summary."""
    data_dir = Path(services.settings.data_dir)
    with services.db.reader() as s:
        clinical = get_session(session=s, session_id=session_id)
        patient = s.get(Patient, clinical.patient_id)
        assert patient is not None
        trials = list(
            s.execute(
                select(Trial).where(Trial.session_id == session_id).order_by(Trial.run)
            ).scalars()
        )
        running = [t.run for t in trials if t.status in UNFINISHED]
        if running:
            raise ConflictError(
                f"trial run {running[0]} of session {session_id} is still running; export "
                "when it has ended"
            )
        fits = list(s.execute(select(Fit).where(Fit.session_id == session_id)).scalars())
        checklists = list(
            s.execute(select(Checklist).where(Checklist.session_id == session_id)).scalars()
        )
        steps = {
            c.id: list(
                s.execute(
                    select(ChecklistStep)
                    .where(ChecklistStep.checklist_id == c.id)
                    .order_by(ChecklistStep.position)
                ).scalars()
            )
            for c in checklists
        }
        events = list(
            s.execute(
                select(SessionEvent)
                .where(SessionEvent.session_id == session_id)
                .order_by(SessionEvent.ts, SessionEvent.id)
            ).scalars()
        )
        protocols = {t.protocol_id: s.get(Protocol, t.protocol_id) for t in trials if t.protocol_id}
        operator = s.get(User, clinical.operator_id)
        head = s.get(AuditHead, 1)
        export_trials: list[ExportTrial] = []
        trial_meta: list[dict[str, Any]] = []
        for t in trials:
            p = protocols.get(t.protocol_id)
            meta = {
                "trial_id": t.id,
                "run": t.run,
                "status": t.status,
                "reason": t.reason,
                "faults": t.faults,
                "trip": t.trip,
                "protocol": {
                    "id": t.protocol_id,
                    "name": p.name if p else None,
                    "version": p.version if p else None,
                    "body": p.body if p else None,
                },
                "started_at": t.started_at.isoformat(),
                "ended_at": t.ended_at.isoformat() if t.ended_at else None,
                "seed": t.seed,
                "mode": t.mode,
                "limits": t.limits,
                "n_samples": t.n_samples,
                "samples_played": t.samples_played,
                "samples_recorded": t.samples_recorded,
                "lost_samples": t.lost_samples,
                "recording_sha256": t.recording_sha256,
                "in_bundle": False,
            }
            # the local file if intact, else the database's chunks (any station can export);
            # a recording complete nowhere refuses the export: it would not be final
            try:
                located = locate_recording(s, data_dir, t)
            except RecordingCorruptError as exc:
                raise ConflictError(f"the session cannot be exported: {exc}") from None
            except RecordingUnavailableError as exc:
                if not t.recording_path:  # refused at its start: nothing was ever recorded
                    meta["export_error"] = str(exc)
                    trial_meta.append(meta)
                    continue
                raise ConflictError(
                    f"the session cannot be exported: {exc}; export it from the station that "
                    "recorded it, or once its recording is complete"
                ) from None
            source = located.path if located.path is not None else located.data
            assert source is not None
            meta["recording_source"] = located.source
            meta["recording_bytes"] = located.size
            meta["recording_sha256_verified"] = located.sha256 is not None
            try:
                offset = _program_offset_s(source)
            except Exception as exc:  # unreadable: listed, not exported
                offset = None
                meta["export_error"] = f"the recording cannot be read: {exc}"
            else:
                if offset is None:  # empty: listed, not exported (BIDS's EMPTY_FILE)
                    meta["export_error"] = "the recording has no samples"
            if offset is not None:
                meta["in_bundle"] = True
                export_trials.append(
                    ExportTrial(
                        run=t.run,
                        task=p.name if p else "trial",
                        recording_path=source,
                        events=[
                            (offset + e["onset_s"], e["duration_s"], e["label"])
                            for e in (t.events or [])
                        ],
                        metadata=meta,
                        task_description=_task_description(p),
                    )
                )
            trial_meta.append(meta)
        metadata = {
            "session": {
                "id": clinical.id,
                "station": clinical.station,
                "status": clinical.status,
                "created_at": clinical.created_at.isoformat(),
                "closed_at": clinical.closed_at.isoformat() if clinical.closed_at else None,
                "operator": operator.username if operator else None,
                "notes": clinical.notes,
            },
            "patient": {
                "code": patient.code,
                "birth_year": patient.birth_year,
                "sex": patient.sex,
                "body_mass_kg": patient.body_mass_kg,
                "height_m": patient.height_m,
                "affected_side": patient.affected_side,
                "passive_rom_rad": patient.passive_rom_rad,
            },
            "fits": [
                {
                    "id": f.id,
                    "created_at": f.created_at.isoformat(),
                    "inputs": f.inputs,
                    "result": f.result,
                }
                for f in fits
            ],
            "checklists": [
                {
                    "id": c.id,
                    "kind": c.kind,
                    "template_version": c.template_version,
                    "started_at": c.started_at.isoformat(),
                    "completed_at": c.completed_at.isoformat() if c.completed_at else None,
                    "steps": [
                        {
                            "key": st.key,
                            "title": st.title,
                            "status": st.status,
                            "done_at": st.done_at.isoformat() if st.done_at else None,
                            "note": st.note,
                            "skip_reason": st.skip_reason,
                        }
                        for st in steps[c.id]
                    ],
                }
                for c in checklists
            ],
            "events": [
                {"ts": e.ts.isoformat(), "kind": e.kind, "detail": e.detail} for e in events
            ],
            "trials": trial_meta,
            # The audit chain's head as this export read it: an anchor outside the database
            # (limpact audit verify --anchor-from <bundle> checks that the chain still has it).
            "audit": {
                "head_seq": head.last_seq if head else 0,
                "head_hash": head.last_hash if head else audit.GENESIS_HASH,
                "at": utcnow().isoformat(timespec="microseconds"),
            },
        }
        code, sid = patient.code, clinical.id
        participant = {"sex": patient.sex, "year_of_birth": patient.birth_year}
        # who recorded the session and who exported it: the console knows them by account
        authors = [operator.username if operator else "", actor.username]

    out = Path(out_dir) / f"sub-{bids_label(code)}_ses-{bids_label(sid)}.zip"
    summary = export_session(
        out,
        subject=code,
        session=sid,
        trials=export_trials,
        session_metadata=metadata,
        participant=participant,
        authors=authors,
        csv=csv,
        progress=progress,
    )
    with services.db.writer() as s:
        audit.append(
            session=s,
            key=services.audit_key,
            user=actor,
            action="session.export",
            target_type="session",
            target_id=sid,
            after={
                "bundle": out.name,
                "sha256": summary["sha256"],
                "bytes": summary["bytes"],
                "trials": [t.run for t in export_trials],
                "csv": csv,
            },
        )
        s.commit()
    return summary
