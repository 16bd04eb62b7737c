"""Trials as stored: one trial, a session's trials, the protocol version a trial ran.

Starting, aborting and following a trial is the trial manager's (server/trials/manager.py).
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.core.errors import NotFoundError
from server.db.models import ClinicalSession, Protocol, Trial

__all__ = ["get_trial", "list_trials", "trial_protocol"]


def get_trial(*, session: Session, trial_id: str) -> Trial:
    """The trial; :class:`NotFoundError` if there is none."""
    t = session.get(Trial, trial_id)
    if t is None:
        raise NotFoundError(f"trial {trial_id} not found")
    return t


def list_trials(
    *,
    session: Session,
    clinical: ClinicalSession,
    skip: int = 0,
    limit: int = 100,
    after_run: int | None = None,
) -> tuple[list[Trial], int]:
    """A session's trials, oldest (lowest run) first, and how many it has; ``after_run``
    (keyset pagination) keeps the runs after it."""
    cond = Trial.session_id == clinical.id
    count = session.execute(select(func.count()).select_from(Trial).where(cond)).scalar_one()
    conds = [cond] if after_run is None else [cond, Trial.run > after_run]
    rows = session.execute(
        select(Trial).where(*conds).order_by(Trial.run).offset(skip).limit(limit)
    ).scalars()
    return list(rows), int(count)


def trial_protocol(*, session: Session, trial: Trial) -> Protocol:
    """The protocol version ``trial`` ran (a trial's protocol is never deleted)."""
    p = session.get(Protocol, trial.protocol_id)
    assert p is not None
    return p
