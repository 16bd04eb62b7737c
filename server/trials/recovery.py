"""Recovery at start-up: close the trials a dead server of this station left unfinished.

Only this station's trials are touched (``trials.station``; a row written before trials
recorded their station falls back to its session's station): the server holds the station's
lock, so no other server of this station runs, and a trial another station runs now (on its
controller, recorded in its data directory) is never closed from here (docs/stations.md).

Trials still ``starting``/``running`` belong to a server that died, or whose outcome could not
be stored (a pending-outcome file: the trial is closed with that outcome). Their recordings are
read (a truncated stream is readable up to its last complete batch), counted and checksummed,
and the trials are closed as ``interrupted`` with what was lost; the session's events say so.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import and_, or_, select
from sqlalchemy.exc import OperationalError

from controller.control.safety import SafetyState
from controller.device import DT_S
from controller.rt.link import LinkClient
from server.db.models import (
    UNFINISHED,
    ClinicalSession,
    Trial,
    TrialStatus,
    utcnow,
)
from server.trials.disk import (
    OutcomeReserve,
    is_disk_full,
)
from server.trials.recording import read_recording, sha256_file

if TYPE_CHECKING:  # the services hold the trial manager: a real import would climb a layer
    from server.services import AppServices
from server.trials.outcome import (
    PENDING_DIR,
    _apply_outcome,
    _pending_path,
    _record_end,
    _snapshot,
)

__all__ = ["recover"]


def _lost_from_ring(client: LinkClient | None, trial: Trial, after_tick: int) -> int | None:
    """Samples of the trial's program the controller still holds in its ring after
    ``after_tick`` while RUNNING: played, but not in the recording (None: cannot tell).

    The ring must be the one of the controller that played the trial (same pid): a
    controller started since counts its ticks and programs anew."""
    if client is None or trial.program_id is None or trial.controller_pid is None:
        return None
    if client.info.controller_pid != trial.controller_pid:
        return None
    names = client.channel_names
    ticks, rows, _ = client.read_since(after_tick)
    if ticks.size == 0:
        return 0
    if int(ticks[0]) > after_tick + 1:  # the ring no longer reaches back to the recording's end
        return None
    i_pid, i_state = names.index("program_id"), names.index("safety_state")
    played = (rows[:, i_pid] == trial.program_id) & (rows[:, i_state] == int(SafetyState.RUNNING))
    return int(np.count_nonzero(played))


def recover(services: AppServices, *, client: LinkClient | None = None) -> list[str]:
    """Close the trials a dead server left unfinished; return their ids (see module doc).

    A trial with a pending-outcome file (its server could not store the outcome for want of
    space) is closed with that outcome. On a full data disk the outcome reserve is given up
    for the commit."""
    data_dir = Path(services.settings.data_dir)
    try:
        closed = _recover(services, client, data_dir)
    except OperationalError as exc:
        if not (is_disk_full(exc) and OutcomeReserve(data_dir).release()):
            raise
        closed = _recover(services, client, data_dir)
    for f in (data_dir / PENDING_DIR).glob("*.json"):
        with services.db.reader() as s:
            t = s.get(Trial, f.stem)
            if t is None or t.status not in UNFINISHED:
                f.unlink(missing_ok=True)
    return closed


def _read_pending(data_dir: Path, trial_id: str) -> dict[str, Any] | None:
    try:
        got = json.loads(_pending_path(data_dir, trial_id).read_text())
    except (OSError, ValueError):
        return None
    return got if isinstance(got, dict) and got.get("trial_id") == trial_id else None


def _recover(services: AppServices, client: LinkClient | None, data_dir: Path) -> list[str]:
    closed: list[str] = []
    with services.db.writer() as s:
        rows = list(
            s.execute(
                select(Trial)
                .join(ClinicalSession, ClinicalSession.id == Trial.session_id)
                .where(
                    Trial.status.in_(UNFINISHED),
                    or_(
                        Trial.station == services.settings.station,
                        and_(
                            Trial.station.is_(None),
                            ClinicalSession.station == services.settings.station,
                        ),
                    ),
                )
            ).scalars()
        )
        for t in rows:
            before = _snapshot(t)
            outcome = _read_pending(data_dir, t.id)
            if outcome is not None:  # decided by its server, not stored for want of space
                _apply_outcome(t, outcome, data_dir)
                t.reason += " (stored when the server started again)"
                _record_end(s, services.audit_key, t, before, faults=list(outcome["faults"]))
                closed.append(t.id)
                continue
            file = data_dir / t.recording_path if t.recording_path else None
            recorded = 0
            gaps = 0
            last_tick = t.started_tick or 0
            detail = "no recording was written"
            if file is not None and file.exists():
                try:
                    rec = read_recording(file)
                    recorded = rec.n_samples
                    gaps = rec.gaps()
                    if rec.n_samples:
                        last_tick = int(rec.ticks[-1])
                    detail = f"the recording holds {recorded} samples" + (
                        " (its last batch was cut off)" if rec.truncated else ""
                    )
                except Exception as exc:  # unreadable: say so, keep the file
                    detail = f"the recording cannot be read: {exc}"
                t.recording_sha256 = sha256_file(file)
                t.recording_bytes = file.stat().st_size
            tail = _lost_from_ring(client, t, last_tick)
            t.samples_recorded = recorded
            t.lost_samples = None if tail is None else gaps + tail
            t.samples_played = None if tail is None else min(recorded + gaps + tail, t.n_samples)
            t.recording_complete = False
            t.status = TrialStatus.INTERRUPTED
            lost = (
                f"{t.lost_samples} samples ({t.lost_samples * DT_S:.3f} s) were lost"
                if t.lost_samples is not None
                else "how many samples were lost after it is unknown (the controller's ring "
                "no longer holds them)"
            )
            t.reason = f"the server stopped during the trial; {detail}; {lost}"
            t.ended_at = utcnow()
            _record_end(s, services.audit_key, t, before, faults=[])
            closed.append(t.id)
        s.commit()
    return closed
