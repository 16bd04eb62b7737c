"""The end of a trial as data: what is stored, audited and noted when a trial ends.

Shared by the trial manager (a trial that ends while its server runs) and the recovery (a trial
a dead server left unfinished): the outcome record (JSON-able, so that it can wait in a
pending-outcome file while the data disk is full), how it is applied to the trial's row, and
the audit row and session event that go with it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy.orm import Session

from controller.device import DT_S
from controller.protocols.protocol import CompiledProgram
from server.crud.sessions import add_event
from server.db.models import (
    UNFINISHED,
    ClinicalSession,
    Trial,
    TrialStatus,
    utcnow,
)
from server.domain import audit
from server.trials.recording import sha256_file
from server.trials.runner import TrialResult

if TYPE_CHECKING:  # the services hold the trial manager: a real import would climb a layer
    from server.services import AppServices

__all__ = ["PENDING_DIR"]

#: Outcomes that could not be stored wait here, one JSON file per trial.
PENDING_DIR = "pending-outcomes"


def _snapshot(t: Trial) -> dict[str, Any]:
    return {
        "id": t.id,
        "session_id": t.session_id,
        "protocol_id": t.protocol_id,
        "run": t.run,
        "status": t.status,
        "reason": t.reason,
        "faults": t.faults,
        "samples_played": t.samples_played,
        "samples_recorded": t.samples_recorded,
        "lost_samples": t.lost_samples,
        "recording_sha256": t.recording_sha256,
    }


def _pending_path(data_dir: Path, trial_id: str) -> Path:
    return data_dir / PENDING_DIR / f"{trial_id}.json"


def _outcome(trial_id: str, result: TrialResult, program: CompiledProgram | None) -> dict[str, Any]:
    """What the end of a trial stores (JSON-able: it may wait in a pending-outcome file)."""
    rec = result.recording
    trip = None
    if result.status == TrialStatus.TRIPPED:
        ev = program.event_at(max(result.samples_played - 1, 0)) if program is not None else None
        trip = {
            "faults": list(result.faults),
            "tick": result.ended_tick,
            "time_s": result.samples_played * DT_S,
            "block": ev.label if ev else None,
            "description": result.reason,
        }
    return {
        "trial_id": trial_id,
        "status": result.status,
        "reason": result.reason,
        "faults": list(result.faults),
        "samples_played": result.samples_played,
        "ended_tick": result.ended_tick,
        "ended_at": utcnow().isoformat(),
        "trip": trip,
        "recording": None
        if rec is None
        else {"samples": rec.samples, "lost": rec.lost, "complete": bool(rec.complete)},
    }


def _apply_outcome(t: Trial, outcome: dict[str, Any], data_dir: Path) -> None:
    import datetime as dt

    t.status = outcome["status"]
    t.reason = outcome["reason"]
    t.faults = list(outcome["faults"])
    t.samples_played = outcome["samples_played"]
    t.ended_tick = outcome["ended_tick"]
    t.ended_at = dt.datetime.fromisoformat(outcome["ended_at"])
    if outcome["trip"] is not None:
        t.trip = outcome["trip"]
    rec = outcome["recording"]
    if rec is not None:
        t.samples_recorded = rec["samples"]
        t.lost_samples = rec["lost"]
        t.recording_complete = rec["complete"]
    file = data_dir / t.recording_path
    if t.recording_path and file.exists():
        t.recording_sha256 = sha256_file(file)
        t.recording_bytes = file.stat().st_size


def _store_outcome(services: AppServices, data_dir: Path, outcome: dict[str, Any]) -> None:
    """Write a trial's outcome, its audit row and session event (one transaction)."""
    with services.db.writer() as s:
        t = s.get(Trial, outcome["trial_id"])
        if t is None or t.status not in UNFINISHED:
            return  # deleted, or closed already
        before = _snapshot(t)
        _apply_outcome(t, outcome, data_dir)
        _record_end(s, services.audit_key, t, before, faults=list(outcome["faults"]))
        s.commit()


def _record_end(
    s: Session, key: bytes, t: Trial, before: dict[str, Any], *, faults: list[str]
) -> None:
    """Audit the end of a trial (``trial.<status>``) and note it in its session."""
    audit.append(
        session=s,
        key=key,
        user=None,
        action=f"trial.{t.status}",
        target_type="trial",
        target_id=t.id,
        before=before,
        after=_snapshot(t),
        reason=t.reason,
    )
    clinical = s.get(ClinicalSession, t.session_id)
    if clinical is not None:
        add_event(
            session=s,
            clinical=clinical,
            kind=f"trial_{t.status}",
            user=None,
            detail={
                "trial_id": t.id,
                "run": t.run,
                "reason": t.reason,
                "faults": faults,
                "lost_samples": t.lost_samples,
            },
        )
