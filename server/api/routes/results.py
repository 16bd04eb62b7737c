"""Results of finished trials: the list of them, their recorded signals (decimated for a plot,
full resolution for a zoomed window) and their analysis (frequency response or tracking).
Viewers and up read them."""

from __future__ import annotations

import uuid
from typing import TYPE_CHECKING, Annotated, Literal

from fastapi import Query
from sqlalchemy import func, select

from server.api.deps import ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, CONFLICT, NOT_FOUND, UNAVAILABLE, invalid, responses
from server.api.routing import api_router
from server.core.errors import ConflictError, InvalidError
from server.crud import trials as crud
from server.db.models import UNFINISHED, Trial, TrialStatus
from server.domain.protocols import to_protocol
from server.schemas.protocol import ProtocolBody
from server.schemas.results import TrialAnalysisPublic, TrialSignals
from server.schemas.trial import TrialsPublic
from server.trials import analysis
from server.trials.chunks import LocatedRecording, RecordingUnavailableError, locate_recording
from server.trials.manager import trial_public

__all__ = ["router"]

router = api_router(tags=["results"], responses=responses(AUTH, UNAVAILABLE))

if TYPE_CHECKING:
    _Status = TrialStatus
else:
    _Status = Literal[tuple(TrialStatus)]


def _recording(services: ServicesDep, session: SessionDep, t: Trial) -> LocatedRecording:
    """A finished trial's recording: this server's file if intact, else the database's chunks
    (any station reads any trial); 409 saying why there is none."""
    if t.status in UNFINISHED:
        raise ConflictError(f"trial {t.id} is {t.status}: its results are there once it has ended")
    try:
        located = locate_recording(session, services.settings.data_dir, t)
    except RecordingUnavailableError as exc:
        raise ConflictError(str(exc)) from None
    try:
        rec = analysis.cached_recording(located)
    except ValueError as exc:  # not a readable recording
        raise ConflictError(f"the recording of trial {t.id} cannot be read: {exc}") from None
    if rec.n_samples == 0:
        raise ConflictError(f"trial {t.id} ({t.status}: {t.reason}) recorded no samples")
    return located


@router.get(
    "/trials",
    response_model=TrialsPublic,
    summary="Trials of every session, newest first (finished ones unless a status is given)",
)
def list_all_trials(
    session: SessionDep,
    _: ViewerUser,
    status: Annotated[list[_Status] | None, Query(description="only these statuses")] = None,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> TrialsPublic:
    wanted = list(status) if status else [s for s in TrialStatus if s not in UNFINISHED]
    cond = Trial.status.in_([str(s) for s in wanted])
    count = session.execute(select(func.count()).select_from(Trial).where(cond)).scalar_one()
    rows = session.execute(
        select(Trial).where(cond).order_by(Trial.started_at.desc()).offset(skip).limit(limit)
    ).scalars()
    data = [trial_public(t, crud.trial_protocol(session=session, trial=t)) for t in rows]
    return TrialsPublic(data=data, count=int(count))


@router.get(
    "/trials/{trial_id}/signals",
    response_model=TrialSignals,
    responses=responses(
        NOT_FOUND,
        CONFLICT,
        invalid("An unknown channel, or a window outside the recording (the allowed ones)"),
    ),
    summary="Recorded signals of a finished trial, min/max-decimated to max_points per channel",
)
def trial_signals(
    trial_id: uuid.UUID,
    session: SessionDep,
    services: ServicesDep,
    _: ViewerUser,
    channels: Annotated[
        str | None,
        Query(
            max_length=2000,
            description="comma-separated channels (tau_meas_q4) or groups (q = q_q1..q_q4); "
            "default: by the protocol kind",
        ),
    ] = None,
    t0_s: Annotated[float | None, Query(description="window start, s (default 0)")] = None,
    t1_s: Annotated[float | None, Query(description="window end, s (default: the end)")] = None,
    max_points: Annotated[int, Query(ge=10, le=20_000)] = 2000,
) -> TrialSignals:
    t = crud.get_trial(session=session, trial_id=str(trial_id))
    path = _recording(services, session, t)
    names = [c.strip() for c in (channels or "").split(",") if c.strip()]
    try:
        got = analysis.signals(
            analysis.cached_recording(path),
            channels=names,
            mode=t.mode,
            n_program=t.n_samples,
            t0_s=t0_s,
            t1_s=t1_s,
            max_points=max_points,
        )
    except analysis.AnalysisError as exc:
        raise InvalidError(("query", exc.field), str(exc)) from None
    return TrialSignals.model_validate(got)


@router.get(
    "/trials/{trial_id}/analysis",
    response_model=TrialAnalysisPublic,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Frequency response (PRBS, multisine) or tracking errors of a finished trial",
)
def trial_analysis(
    trial_id: uuid.UUID, session: SessionDep, services: ServicesDep, _: ViewerUser
) -> TrialAnalysisPublic:
    t = crud.get_trial(session=session, trial_id=str(trial_id))
    path = _recording(services, session, t)
    row = crud.trial_protocol(session=session, trial=t)
    protocol, _problems = to_protocol(ProtocolBody.model_validate(row.body))
    got = analysis.analyse(
        path,
        trial_id=t.id,
        protocol=protocol,
        mode=t.mode,
        n_program=t.n_samples,
        events=list(t.events or []),
    )
    return TrialAnalysisPublic.model_validate(got)
