"""Trials: operators start and abort them; viewers follow progress and read outcomes;
clinicians download a session's export (BIDS-Motion bundle)."""

from __future__ import annotations

import tempfile
import uuid
from pathlib import Path
from typing import Annotated

from fastapi import BackgroundTasks, Query
from fastapi.responses import FileResponse

from server.api.deps import ClinicianUser, OperatorUser, ServicesDep, SessionDep, ViewerUser
from server.api.responses import (
    AUTH,
    CONFLICT,
    NOT_FOUND,
    UNAVAILABLE,
    invalid,
    responses,
    zip_file,
)
from server.api.routing import api_router
from server.core.cursor import MAX_LIMIT, decode_cursor, encode_cursor
from server.core.errors import ConflictError, InvalidError
from server.crud import sessions as sessions_crud
from server.crud import trials as crud
from server.db.models import Trial, utcnow
from server.exports.bundle import export_session_bundle
from server.schemas.trial import (
    DatabaseExportRequest,
    ExportRequest,
    TrialAbort,
    TrialCreate,
    TrialProgress,
    TrialPublic,
    TrialsPublic,
)
from server.services import AppServices
from server.trials.manager import (
    TrialManager,
    other_station_progress,
    recorded_progress,
    trial_public,
)

__all__ = ["router"]

router = api_router(tags=["trials"], responses=responses(AUTH, UNAVAILABLE))


def _manager(services: AppServices) -> TrialManager:
    if services.trials is None:
        raise ConflictError(
            "this server runs no trials: it was started without the station monitor, so no "
            "controller is connected"
        )
    return services.trials


def _public(session: SessionDep, t: Trial) -> TrialPublic:
    return trial_public(t, crud.trial_protocol(session=session, trial=t))


def _trial(session: SessionDep, trial_id: uuid.UUID) -> Trial:
    return crud.get_trial(session=session, trial_id=str(trial_id))


@router.post(
    "/sessions/{session_id}/trials",
    response_model=TrialPublic,
    status_code=201,
    responses=responses(
        NOT_FOUND,
        CONFLICT,
        invalid("The protocol breaks the patient's limits (every problem), or a bad request"),
    ),
    summary="Start a trial of a protocol version (interlocks: fit, don checklist, controller)",
)
def start_trial(
    session_id: uuid.UUID, body: TrialCreate, user: OperatorUser, services: ServicesDep
) -> TrialPublic:
    with services.db.reader() as s:  # 404 before anything else
        clinical = sessions_crud.get_session(session=s, session_id=str(session_id))
        at = clinical.station
    if services.trials is None and at != services.station:  # say the station first
        raise ConflictError(
            f"session {session_id} is open at station {at}; this is station "
            f"{services.station}: start its trials from station {at}'s console"
        )
    manager = _manager(services)
    t = manager.start(session_id=str(session_id), protocol_id=str(body.protocol_id), actor=user)
    with services.db.reader() as s:
        return _public(s, crud.get_trial(session=s, trial_id=t.id))


@router.get(
    "/sessions/{session_id}/trials",
    response_model=TrialsPublic,
    responses=NOT_FOUND,
    summary="A session's trials, oldest first",
)
def list_trials(
    session_id: uuid.UUID,
    session: SessionDep,
    _: ViewerUser,
    skip: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_LIMIT)] = 100,
    cursor: Annotated[
        str | None,
        Query(max_length=400, description="the next_cursor of the previous page (keyset)"),
    ] = None,
) -> TrialsPublic:
    if skip and cursor is not None:
        raise InvalidError(
            ("query", "skip"),
            f"skip {skip} cannot be combined with a cursor; allowed: skip (offset pages) or "
            "cursor (keyset pages)",
        )
    after = None if cursor is None else decode_cursor(cursor, "trials", (int,))[0]
    clinical = sessions_crud.get_session(session=session, session_id=str(session_id))
    rows, count = crud.list_trials(
        session=session, clinical=clinical, skip=skip, limit=limit + 1, after_run=after
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return TrialsPublic(
        data=[_public(session, t) for t in rows],
        count=count,
        next_cursor=encode_cursor("trials", rows[-1].run) if more else None,
    )


@router.get(
    "/trials/{trial_id}", response_model=TrialPublic, responses=NOT_FOUND, summary="One trial"
)
def get_trial(trial_id: uuid.UUID, session: SessionDep, _: ViewerUser) -> TrialPublic:
    return _public(session, _trial(session, trial_id))


@router.get(
    "/trials/{trial_id}/progress",
    response_model=TrialProgress,
    responses=NOT_FOUND,
    summary="Percent done, time left, the current block",
)
def trial_progress(
    trial_id: uuid.UUID, session: SessionDep, services: ServicesDep, _: ViewerUser
) -> TrialProgress:
    if services.trials is None:
        t = _trial(session, trial_id)
        if t.station is not None and t.station != services.station:
            return other_station_progress(session, t)
        return recorded_progress(t, None)
    return services.trials.progress(session=session, trial_id=str(trial_id))


@router.post(
    "/trials/{trial_id}/abort",
    response_model=TrialProgress,
    responses=responses(NOT_FOUND, CONFLICT),
    summary="Stop a running trial (the arm is held where it is; no fault is latched)",
)
def abort_trial(
    trial_id: uuid.UUID, body: TrialAbort, user: OperatorUser, services: ServicesDep
) -> TrialProgress:
    manager = _manager(services)
    with services.db.reader() as s:
        _trial(s, trial_id)
    manager.abort(trial_id=str(trial_id), actor=user, reason=body.reason)
    manager.wait_idle(5.0)
    with services.db.reader() as s:
        return manager.progress(session=s, trial_id=str(trial_id))


@router.post(
    "/sessions/{session_id}/export",
    response_class=FileResponse,
    responses=responses(
        NOT_FOUND,
        CONFLICT,
        zip_file("the bundle (zip)"),
    ),
    summary="Download the session as a BIDS-Motion bundle with Parquet and a SHA-256 manifest",
)
def export_session(
    session_id: uuid.UUID,
    body: ExportRequest,
    user: ClinicianUser,
    services: ServicesDep,
    background: BackgroundTasks,
) -> FileResponse:
    tmp = Path(tempfile.mkdtemp(prefix="limpact-export-", dir=services.settings.data_dir))
    try:
        summary = export_session_bundle(
            services, session_id=str(session_id), out_dir=tmp, actor=user, csv=body.csv
        )
    except BaseException:
        _remove(tmp)
        raise
    background.add_task(_remove, tmp)
    path = Path(summary["path"])
    return FileResponse(
        path,
        media_type="application/zip",
        filename=path.name,
        headers={"X-Bundle-SHA256": summary["sha256"]},
    )


@router.post(
    "/exports/database",
    response_class=FileResponse,
    responses=responses(
        zip_file("the archive (zip)"),
        invalid("An unknown patient code, or a bad request"),
    ),
    summary="Download a portable export of the database or of chosen patients (limpact import)",
)
def export_database(
    body: DatabaseExportRequest,
    user: ClinicianUser,
    services: ServicesDep,
    background: BackgroundTasks,
) -> FileResponse:
    from server.exports.portable import PortableError, export_archive

    tmp = Path(tempfile.mkdtemp(prefix="limpact-dbexport-", dir=services.settings.data_dir))
    out = tmp / f"limpact-export-{utcnow().strftime('%Y%m%dT%H%M%SZ')}.zip"
    try:
        result = export_archive(
            db=services.db,
            key=services.audit_key,
            data_dir=Path(services.settings.data_dir),
            out=out,
            patient_codes=body.patient_codes or None,
            actor=user,
        )
    except PortableError as exc:
        _remove(tmp)
        raise InvalidError(("body", "patient_codes"), str(exc)) from None
    except BaseException:
        _remove(tmp)
        raise
    background.add_task(_remove, tmp)
    return FileResponse(
        result.path,
        media_type="application/zip",
        filename=result.path.name,
        headers={"X-Archive-SHA256": result.sha256},
    )


def _remove(directory: Path) -> None:
    import shutil

    shutil.rmtree(directory, ignore_errors=True)
