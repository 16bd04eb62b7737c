"""Trials of the server's station: interlocks, start, progress, abort, outcome, crash recovery.

One trial at a time per station. :meth:`TrialManager.start` checks the interlocks (the
session is one of this server's station (docs/stations.md: another station's is refused,
naming both), the session is open, a fit is recorded, the don checklist is complete, the
controller is alive and has no latched fault, no other trial is under way), checks the
protocol against the session's patient limits, compiles it from the arm's current pose,
stores the trial (``starting``, with this station and server id), then hands it to a
:class:`server.trials.runner.TrialRunner` (limits, program buffer, arm, start, recording).
A refusal at any step is audited and explained, and leaves nothing stored: the trial row is
deleted again, the half-written recording too.

Before anything is sent to the station, the protocol is dry-run on the patient's arm
(:mod:`server.trials.dryruns`; an operator's earlier dry-run of the same version and fit is reused):
a predicted safety trip refuses the start, naming the fault, the time and the block.

The outcome (completed, aborted, tripped with its faults, failed) is written when the runner
finishes, with the recording's sample count, lost samples, size and SHA-256; every change of
state is audited and noted in the session's events.

 Full disks (:mod:`server.trials.disk`): a start is refused (507) when the recordings disk has not
 the
room the program's recording needs (:func:`server.trials.disk.recording_bytes_needed`) plus
:data:`server.trials.disk.LOW_WATER_BYTES`, or the data disk not that low-water mark; a running
trial
is stopped as soon as either falls below it (the runner's ``watch``, every 20 ms) or its
recorder fails. Its outcome is stored at once: if the commit fails for want of space, the
outcome reserve (a 1 MiB file kept in the data directory) is deleted and the commit retried. An
outcome that still cannot be stored is written to ``<data dir>/pending-outcomes/<trial>.json``,
retried every :data:`OUTCOME_RETRY_PERIOD_S` for :data:`OUTCOME_RETRY_S`, again before the
next start (which is refused, 507, while it fails) and at shutdown; meanwhile progress and
abort answer with the outcome the runner decided. Abort stops whatever the station still
plays, also after the trial's runner has ended.

:mod:`server.trials.recovery` closes, when the server starts, the trials a dead server left
unfinished; :mod:`server.trials.outcome` is what both store when a trial ends.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from controller.commands import CommandKind
from controller.control.safety import SafetyLimits, SafetyState
from controller.device import DT_S, N_JOINTS
from controller.protocols.protocol import CompiledProgram, ProtocolError, compile_protocol
from controller.rt.link import Ack, LinkClient, LinkError
from server.core.errors import (
    ConflictError,
    InsufficientStorageError,
    NotFoundError,
    UnavailableError,
)
from server.crud.protocols import ProtocolInvalidError, get_protocol, lock
from server.crud.sessions import add_event, get_session, readiness
from server.db.models import (
    UNFINISHED,
    ClinicalSession,
    Fit,
    Patient,
    Protocol,
    SessionStatus,
    Trial,
    TrialStatus,
    User,
    utcnow,
)
from server.domain import audit
from server.domain.protocols import check, session_limits, translate
from server.schemas.protocol import ProtocolBody
from server.schemas.trial import TrialProgress, TrialPublic
from server.trials.chunks import ChunkUploader
from server.trials.disk import (
    LOW_WATER_BYTES,
    OutcomeReserve,
    disk_full_text,
    free_bytes,
    is_disk_full,
    recording_bytes_needed,
)
from server.trials.dryruns import dry_run_for, fit_body_mass_kg, trip_text
from server.trials.outcome import (
    PENDING_DIR,
    _outcome,
    _pending_path,
    _snapshot,
    _store_outcome,
)
from server.trials.runner import NO_ARM, TrialResult, TrialRunner, TrialStartError, arm_payload

if TYPE_CHECKING:  # the services hold the trial manager: a real import would climb a layer
    from server.services import AppServices

__all__ = [
    "PENDING_DIR",
    "TrialManager",
    "other_station_progress",
    "recorded_progress",
    "trial_public",
]

logger = logging.getLogger(__name__)

RECORDINGS_DIR = "recordings"
#: How often, and for how long, an outcome that could not be stored is tried again (s).
OUTCOME_RETRY_PERIOD_S = 0.5
OUTCOME_RETRY_S = 3600.0
#: How long an abort after a trial's end waits for a view of the station newer than the end (s).
_NEWER_VIEW_WAIT_S = 0.3


def trial_public(t: Trial, protocol: Protocol) -> TrialPublic:
    """The API view of a trial."""
    return TrialPublic(
        id=t.id,
        session_id=t.session_id,
        protocol_id=t.protocol_id,
        protocol_name=protocol.name,
        protocol_version=protocol.version,
        run=t.run,
        status=t.status,  # type: ignore[arg-type]
        reason=t.reason,
        faults=list(t.faults or []),
        trip=t.trip,
        started_by=t.started_by,
        started_at=t.started_at,
        ended_at=t.ended_at,
        mode=t.mode,
        seed=t.seed,
        n_samples=t.n_samples,
        duration_s=t.n_samples * DT_S,
        samples_played=t.samples_played,
        samples_recorded=t.samples_recorded,
        lost_samples=t.lost_samples,
        recording_complete=t.recording_complete,
        recording_sha256=t.recording_sha256,
        recording_bytes=t.recording_bytes,
        events=list(t.events or []),
        station=t.station,
        server_id=t.server_id,
    )


@dataclass
class _Active:
    trial_id: str
    session_id: str
    runner: TrialRunner
    client: LinkClient
    program: CompiledProgram
    stored: bool = False  # the outcome is in the database


class TrialManager:
    """The trials of one server process (see the module docstring)."""

    def __init__(self, services: AppServices) -> None:
        self.services = services
        self._lock = threading.Lock()
        self._active: _Active | None = None
        self._finished = threading.Condition()
        self.reserve = OutcomeReserve(self.data_dir)
        self.reserve.fill()
        # outcomes decided but not stored yet (trial id -> outcome, and why it is not stored)
        self._pending: dict[str, dict[str, Any]] = {}
        self._pending_cause: dict[str, str] = {}
        self._pending_lock = threading.Lock()
        self._retrying: threading.Thread | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def data_dir(self) -> Path:
        return Path(self.services.settings.data_dir)

    def _record_refusal(
        self,
        *,
        actor: User,
        session_id: str,
        protocol_id: str,
        reason: str,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Audit a refused start as ``trial.refused`` and note it in the session (in a
        transaction of its own)."""
        with self.services.db.writer() as s:
            audit.append(
                session=s,
                key=self.services.audit_key,
                user=actor,
                action="trial.refused",
                target_type="session",
                target_id=session_id,
                after={"protocol_id": protocol_id},
                reason=reason,
            )
            clinical = s.get(ClinicalSession, session_id)
            if clinical is not None:
                add_event(
                    session=s,
                    clinical=clinical,
                    kind="trial_refused",
                    user=actor,
                    detail={"protocol_id": protocol_id, "reason": reason, **(detail or {})},
                )
            s.commit()

    def _refuse(
        self,
        *,
        actor: User,
        session_id: str,
        protocol_id: str,
        reason: str,
        error: type[ConflictError | InsufficientStorageError] = ConflictError,
    ) -> NoReturn:
        """Record a refused start and raise the matching error (409, or 507 for space).

        On a full data disk the refusal cannot be audited: it is logged, and still answered."""
        try:
            self._record_refusal(
                actor=actor, session_id=session_id, protocol_id=protocol_id, reason=reason
            )
        except OperationalError as exc:
            if not is_disk_full(exc):
                raise
            logger.warning("refused start not audited (the data disk is full): %s", reason)
        raise error(reason)

    # ------------------------------------------------------------------ start
    def start(self, *, session_id: str, protocol_id: str, actor: User) -> Trial:
        """Start a trial (see the module docstring); raises on refusal, nothing started."""
        if not self._lock.acquire(blocking=False):
            self._refuse(
                actor=actor,
                session_id=session_id,
                protocol_id=protocol_id,
                reason="another trial is being started on this station; try again",
            )
        try:
            return self._start(session_id=session_id, protocol_id=protocol_id, actor=actor)
        finally:
            self._lock.release()

    def _start(self, *, session_id: str, protocol_id: str, actor: User) -> Trial:
        svc = self.services
        self._flush_pending()  # an earlier trial's outcome first (507 while it cannot be)
        # 1. what the request names exists (404s are not audited as refusals)
        with svc.db.reader() as s:
            clinical = get_session(session=s, session_id=session_id)
            protocol = get_protocol(session=s, protocol_id=protocol_id)
            body = ProtocolBody.model_validate(protocol.body)
            status = clinical.status
            ready = readiness(session=s, clinical=clinical, controller=svc.controller_views(s))
            session_station = clinical.station
            fit = s.execute(
                select(Fit)
                .where(Fit.session_id == session_id)
                .order_by(Fit.created_at.desc(), Fit.id)
                .limit(1)
            ).scalar_one_or_none()
            fit_result = dict(fit.result) if fit is not None else None
            fit_row = fit
            patient = s.get(Patient, clinical.patient_id)
            if fit is not None:
                s.expunge(fit)
            if patient is not None:
                s.expunge(patient)
            s.expunge(protocol)

        def refuse(reason: str) -> NoReturn:
            self._refuse(
                actor=actor,
                session_id=session_id,
                protocol_id=protocol_id,
                reason=reason,
            )

        # 2. interlocks; first: a session is run only by the server of its own station
        if session_station != svc.station:
            refuse(
                f"session {session_id} is open at station {session_station}; this is station "
                f"{svc.station}: start its trials from station {session_station}'s console"
            )
        if self._active is not None and self._active.runner.result is None:
            refuse(f"trial {self._active.trial_id} is under way on this station")
        if status != SessionStatus.OPEN:
            refuse(f"session {session_id} is closed")
        if not ready.ready:
            refuse("the trial cannot start: " + "; ".join(ready.blocking))
        # 3. the protocol against this patient's limits
        limits = session_limits(fit_result)
        checked = check(body, limits)
        if not checked.valid or checked.protocol is None:
            self._record_refusal(
                actor=actor,
                session_id=session_id,
                protocol_id=protocol_id,
                reason="the protocol breaks the patient's limits: "
                + "; ".join(f"{p.field}: {p.message}" for p in checked.problems[:5]),
                detail={"problems": [p.as_dict() for p in checked.problems[:20]]},
            )
            raise ProtocolInvalidError(checked.problems, prefix=("protocol", "body"))
        # 4. the dry-run on the patient's arm must not predict a trip (the operator's own
        #    dry-run of this version with this fit is reused)
        if fit_row is not None:
            key = (protocol_id, fit_row.id, 0)
            report = svc.dry_runs.get(key)
            if report is None:
                report = dry_run_for(protocol, fit_row, patient, seed=0, runner=svc.dry_runner)
                svc.dry_runs.put(key, report)
            if report.trip is not None:
                refuse(
                    "the dry-run on the patient's arm predicts a safety trip: "
                    f"{trip_text(report)}; change the protocol (amplitude, joints, start pose)"
                )
        # 5. the arm the controller's gravity model carries (the dry-run's), the station's
        #    link, and the arm's pose for the program's start
        arm = (
            NO_ARM
            if fit_row is None
            else arm_payload(fit_body_mass_kg(fit_row, patient), fit_result)
        )
        try:
            client = LinkClient.attach(svc.settings.station)
        except (LinkError, OSError) as exc:
            refuse(f"the controller's link is not there: {exc}")
            raise  # unreachable: _refuse raises
        try:
            pose = self._current_pose(client)
            try:
                program = compile_protocol(checked.protocol, limits, current_pose_rad=pose)
            except ProtocolError as exc:  # the move from the current pose makes it too long
                problems = translate(exc.problems, body)
                self._record_refusal(
                    actor=actor,
                    session_id=session_id,
                    protocol_id=protocol_id,
                    reason=problems[0].message,
                )
                raise ProtocolInvalidError(problems, prefix=("protocol", "body")) from None
            no_room = self._no_room(program.n_samples)
            if no_room:
                self._refuse(
                    actor=actor,
                    session_id=session_id,
                    protocol_id=protocol_id,
                    reason=no_room,
                    error=InsufficientStorageError,
                )
            trial = self._insert(
                session_id, protocol_id, actor, program, limits, client.info.controller_pid
            )
            runner = TrialRunner(
                client,
                self._send,
                program,
                limits,
                self.data_dir / trial.recording_path,
                trial.id,
                on_finish=functools.partial(self._finish, trial.id),
                watch=self._disks_low,
                # every batch into the database too, off the recorder's thread
                recording_sink=ChunkUploader(
                    self.services.db, trial.id, self.data_dir / trial.recording_path
                ),
                arm=arm,
            )
            try:
                runner.start()
            except TrialStartError as exc:
                self._delete(trial.id)
                refuse(str(exc))
        except BaseException:
            with contextlib.suppress(Exception):
                client.detach()
            raise
        self._active = _Active(trial.id, session_id, runner, client, program)
        try:
            return self._mark_running(trial.id, runner, actor)
        except Exception as exc:  # the program plays, and cannot be kept: stop it
            cause = disk_full_text("data", self.data_dir) if is_disk_full(exc) else str(exc)
            runner.halt(f"the trial could not be stored as running ({cause})")
            raise

    # ------------------------------------------------------------------ disk space
    def _no_room(self, n_samples: int) -> str | None:
        """Why the disks cannot take a trial of ``n_samples`` samples (None: they can)."""
        rec_dir = self.data_dir / RECORDINGS_DIR
        need = recording_bytes_needed(n_samples) + LOW_WATER_BYTES
        free = free_bytes(rec_dir)
        if free < need:
            return (
                f"not enough disk space for the recording: {free} bytes free on {rec_dir}, "
                f"{need} bytes needed ({n_samples} samples, and {LOW_WATER_BYTES} bytes kept "
                "free); free space on that disk first"
            )
        free = free_bytes(self.data_dir)
        if free < LOW_WATER_BYTES:
            return (
                f"not enough disk space for the clinical record: {free} bytes free on "
                f"{self.data_dir}, {LOW_WATER_BYTES} bytes needed; free space on that disk first"
            )
        if not self.reserve.fill():
            return (
                f"the data disk cannot hold the outcome reserve: {free} bytes free on "
                f"{self.data_dir}, {2 * self.reserve.size} bytes needed; free space there first"
            )
        return None

    def _disks_low(self) -> str | None:
        """The runner's watch: a disk of the trial's is (almost) full (every 20 ms)."""
        rec_dir = self.data_dir / RECORDINGS_DIR
        disks = [("data", self.data_dir)]
        with contextlib.suppress(OSError):
            if os.stat(rec_dir).st_dev != os.stat(self.data_dir).st_dev:
                disks.insert(0, ("recordings", rec_dir))  # a disk of its own
        for where, path in disks:
            try:
                low = free_bytes(path) < LOW_WATER_BYTES
            except OSError:
                continue
            if low:
                text = disk_full_text(where, path)
                return f"{text[:-1]}; a running trial keeps {LOW_WATER_BYTES} bytes free)"
        return None

    def _send(self, kind: CommandKind, payload: list[float], timeout_s: float) -> Ack:
        monitor = self.services.monitor
        if monitor is None:
            raise LinkError("no station monitor")
        return monitor.send(kind, tuple(payload), timeout_s)

    def _current_pose(self, client: LinkClient) -> np.ndarray | None:
        names = client.channel_names
        row = np.zeros(len(names))
        if client.newest(row) is None:
            return None
        idx = [names.index(f"q_q{j + 1}") for j in range(N_JOINTS)]
        return row[idx].copy()

    def _insert(
        self,
        session_id: str,
        protocol_id: str,
        actor: User,
        program: CompiledProgram,
        limits: SafetyLimits,
        controller_pid: int,
    ) -> Trial:
        svc = self.services
        with svc.db.writer() as s:
            run = (
                int(
                    s.execute(
                        select(func.coalesce(func.max(Trial.run), 0)).where(
                            Trial.session_id == session_id
                        )
                    ).scalar_one()
                )
                + 1
            )
            trial = Trial(
                session_id=session_id,
                protocol_id=protocol_id,
                run=run,
                status=TrialStatus.STARTING,
                reason="starting",
                faults=[],
                started_by=actor.id,
                started_at=utcnow(),
                seed=program.seed,
                mode=program.mode.name.lower(),
                limits={
                    "torque_limit_nm": list(limits.torque_limit_nm),
                    "power_limit_w": limits.power_limit_w,
                    "rom_min_rad": list(limits.rom_min_rad),
                    "rom_max_rad": list(limits.rom_max_rad),
                },
                events=[
                    {
                        "onset_s": e.onset_s,
                        "duration_s": e.duration_s,
                        "block_index": e.block_index,
                        "repetition": e.repetition,
                        "kind": e.kind,
                        "label": e.label,
                    }
                    for e in program.events
                ],
                n_samples=program.n_samples,
                controller_pid=controller_pid,
                station=svc.station,
                server_id=svc.server_id,
                recording_path="",
                recording_complete=False,
            )
            s.add(trial)
            s.flush()
            trial.recording_path = f"{RECORDINGS_DIR}/{session_id}/{trial.id}.arrows"
            s.commit()
            s.expunge(trial)
        return trial

    def _delete(self, trial_id: str) -> None:
        with self.services.db.writer() as s:
            t = s.get(Trial, trial_id)
            if t is not None:
                s.delete(t)
            s.commit()

    def _mark_running(self, trial_id: str, runner: TrialRunner, actor: User) -> Trial:
        svc = self.services
        with svc.db.writer() as s:
            t = s.get(Trial, trial_id)
            assert t is not None
            protocol = s.get(Protocol, t.protocol_id)
            assert protocol is not None
            lock(protocol)
            if t.status == TrialStatus.STARTING:  # the runner may have finished already
                t.status = TrialStatus.RUNNING
                t.reason = "running"
            t.program_id = runner.program_id
            t.started_tick = runner.started_tick
            audit.append(
                session=s,
                key=svc.audit_key,
                user=actor,
                action="trial.start",
                target_type="trial",
                target_id=t.id,
                after=_snapshot(t) | {"protocol": f"{protocol.name} v{protocol.version}"},
            )
            clinical = s.get(ClinicalSession, t.session_id)
            assert clinical is not None
            add_event(
                session=s,
                clinical=clinical,
                kind="trial_started",
                user=actor,
                detail={"trial_id": t.id, "run": t.run, "protocol": protocol.name},
            )
            s.commit()
            s.expunge(t)
        return t

    # ------------------------------------------------------------------ the end
    def _finish(self, trial_id: str, result: TrialResult) -> None:
        """The runner's end: store the outcome and the recording's figures (runner thread)."""
        svc = self.services
        # the start path may still hold the row in 'starting'; wait for it (bounded)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with svc.db.reader() as s:
                t = s.get(Trial, trial_id)
                if t is None or t.status != TrialStatus.STARTING:
                    break
            time.sleep(0.02)
        stored = False
        try:
            active = self._active
            program = active.program if active is not None and active.trial_id == trial_id else None
            outcome = _outcome(trial_id, result, program)
            stored = self._try_store(outcome)
            if not stored:
                with self._pending_lock:
                    self._pending[trial_id] = outcome
                self._retry_later()
        except Exception:
            logger.exception("could not store the outcome of trial %s", trial_id)
        finally:
            active = self._active
            if active is not None and active.trial_id == trial_id:
                active.stored = stored
                with contextlib.suppress(Exception):
                    active.client.detach()
            with self._finished:
                self._finished.notify_all()

    def _try_store(self, outcome: dict[str, Any]) -> bool:
        """Store ``outcome``; on a full disk give up the reserve and try once more. True when
        it is stored; else it is kept in a pending-outcome file (if that can be written)."""
        trial_id = outcome["trial_id"]
        pending = _pending_path(self.data_dir, trial_id)
        try:
            try:
                _store_outcome(self.services, self.data_dir, outcome)
            except OperationalError as exc:
                if not (is_disk_full(exc) and self.reserve.release()):
                    raise
                _store_outcome(self.services, self.data_dir, outcome)
        except Exception as exc:
            full = is_disk_full(exc)
            cause = disk_full_text("data", self.data_dir) if full else f"{type(exc).__name__}"
            self._pending_cause[trial_id] = cause
            logger.error(
                "the outcome of trial %s (%s) is not stored yet (%s): %s",
                trial_id, outcome["status"], cause, exc,
            )  # fmt: skip
            try:
                pending.parent.mkdir(exist_ok=True)
                pending.write_text(json.dumps(outcome))
            except OSError as err:
                logger.error("nor could it be kept in %s: %s", pending, err)
            return False
        self._pending_cause.pop(trial_id, None)
        pending.unlink(missing_ok=True)
        return True

    def _flush_pending(self) -> None:
        """Store the outcomes waiting for space; raise (507/503) if one still cannot be."""
        with self._pending_lock:
            for trial_id, outcome in list(self._pending.items()):
                if self._try_store(outcome):
                    del self._pending[trial_id]
                    a = self._active
                    if a is not None and a.trial_id == trial_id:
                        a.stored = True
            left = dict(self._pending)
        if not left:
            self.reserve.fill()
            return
        trial_id = next(iter(left))
        cause = self._pending_cause.get(trial_id, "the database cannot be written")
        text = f"the outcome of trial {trial_id} is not stored yet ({cause}); free space first"
        if "disk is full" in cause:
            raise InsufficientStorageError(text)
        raise UnavailableError(text)

    def _retry_later(self) -> None:
        """Try the pending outcomes again every OUTCOME_RETRY_PERIOD_S, for OUTCOME_RETRY_S."""
        if self._retrying is not None and self._retrying.is_alive():
            return

        def retry() -> None:
            end = time.monotonic() + OUTCOME_RETRY_S
            while self._pending and time.monotonic() < end:
                time.sleep(OUTCOME_RETRY_PERIOD_S)
                with contextlib.suppress(Exception):  # the next start says why
                    self._flush_pending()
            with self._finished:
                self._finished.notify_all()

        self._retrying = threading.Thread(target=retry, name="outcome-retry", daemon=True)
        self._retrying.start()

    # ------------------------------------------------------------------ operator
    def active_trial_id(self) -> str | None:
        a = self._active
        return a.trial_id if a is not None and a.runner.result is None else None

    def progress(self, *, session: Session, trial_id: str) -> TrialProgress:
        """Progress of a trial (live while it runs, else from the record)."""
        a = self._active
        if a is not None and a.trial_id != trial_id:
            a = None
        t = None if a is not None and not a.stored else session.get(Trial, trial_id)
        if t is None and a is None:
            raise NotFoundError(f"trial {trial_id} not found")
        # Running, or ended and its outcome not stored yet: the runner knows best. So too when
        # this request's read of the row began before the outcome was committed (the row still
        # says it runs): the record would say 0 % for a trial that had played to its end.
        if a is not None and (t is None or t.status in UNFINISHED):
            p = a.runner.progress()
            result = a.runner.result
            status, reason = TrialStatus.RUNNING, "running"
            cause = self._pending_cause.get(trial_id)
            if result is not None and not a.stored and cause:  # its outcome waits for space
                status = result.status
                reason = f"{result.reason} (not stored yet: {cause})"
            return TrialProgress(
                trial_id=trial_id,
                status=status,
                percent=round(p["percent"], 2),
                samples_played=p["samples_played"],
                n_samples=p["n_samples"],
                time_left_s=round(p["time_left_s"], 3) if result is None else 0.0,
                current_block=p["current_block"],
                safety_state=p["state"],
                reason=reason,
            )
        assert t is not None
        if t.station is not None and t.station != self.services.station:
            return other_station_progress(session, t)
        snap = self.services.monitor.snapshot() if self.services.monitor is not None else None
        return recorded_progress(t, snap.safety_state if snap is not None else None)

    def abort(self, *, trial_id: str, actor: User, reason: str) -> None:
        """Stop a running trial (the station holds the arm where it is), or whatever the
        station still plays after the trial's runner ended. The STOP goes out first; the
        audit row after it (on a full data disk it is logged instead)."""
        a = self._active
        mine = a is not None and a.trial_id == trial_id
        running = mine and a is not None and a.runner.result is None
        other = a is not None and not mine and a.runner.result is None
        monitor = self.services.monitor
        snap = monitor.snapshot() if monitor is not None else None
        playing = not running and not other and self._station_plays(a)
        if other:
            assert a is not None
            raise ConflictError(
                f"trial {trial_id} is not running; the station plays trial {a.trial_id} "
                "(abort that one)"
            )
        if not running and not playing:
            text = f"trial {trial_id} is not running; nothing to abort"
            if a is not None and a.trial_id == trial_id and a.runner.result is not None:
                text += f" (it ended {a.runner.result.status}: {a.runner.result.reason})"
            raise ConflictError(text)
        why = f"aborted by {actor.username}: {reason}"
        try:
            if running:
                assert a is not None
                ack = a.runner.stop(why)
            else:  # the runner ended, the station plays on: stop it all the same
                ack = self._send(CommandKind.STOP, [], 1.0)
        except (LinkError, TimeoutError, OSError) as exc:
            raise UnavailableError(
                f"the stop was not acknowledged ({exc}); use the e-stop if the arm still moves"
            ) from exc
        try:
            with self.services.db.writer() as s:
                audit.append(
                    session=s,
                    key=self.services.audit_key,
                    user=actor,
                    action="trial.abort",
                    target_type="trial",
                    target_id=trial_id,
                    after={"accepted": ack.accepted, "station_state": snap.safety_state}
                    if snap is not None
                    else {"accepted": ack.accepted},
                    reason=reason,
                )
                s.commit()
        except OperationalError as exc:
            if not is_disk_full(exc):
                raise
            logger.error("abort of trial %s not audited (the data disk is full)", trial_id)
        if not ack.accepted:
            raise ConflictError(f"the controller refused the stop: {ack.reason}")

    def _station_plays(self, a: _Active | None) -> bool:
        """Whether the station still plays (ARMED or RUNNING) after the runner of ``a`` (the
        last trial, or None) ended. Its newest sample, read now; with the trial's link gone,
        the monitor's view once it is newer than the end the runner saw (it is refreshed every
        0.1 s: an older one would still show the program the runner saw stop)."""
        live = a.runner.station_state() if a is not None else None
        if live is not None:
            return live in (SafetyState.ARMED, SafetyState.RUNNING)
        monitor = self.services.monitor
        if monitor is None:
            return False
        result = a.runner.result if a is not None else None
        ended = result.ended_tick if result is not None else None
        deadline = time.monotonic() + _NEWER_VIEW_WAIT_S
        while True:
            snap = monitor.snapshot()
            if ended is None or (snap.tick is not None and snap.tick > ended):
                return snap.armed_or_running
            if time.monotonic() >= deadline:
                return False  # no view newer than the end: the runner saw the program stop
            time.sleep(0.01)

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until no trial runs (tests, shutdown)."""
        end = time.monotonic() + timeout_s
        with self._finished:
            while self.active_trial_id() is not None:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._finished.wait(left)
        return True

    def shutdown(self, timeout_s: float = 2.0) -> None:
        """Stop a running trial at server shutdown, let the recorder finish, and try the
        pending outcomes once more (what is left stays in its file for the next start)."""
        a = self._active
        if a is not None and a.runner.result is None:
            with contextlib.suppress(Exception):
                a.runner.stop("the server is shutting down")
            a.runner.wait(timeout_s)
        with contextlib.suppress(Exception):
            self._flush_pending()


def other_station_progress(session: Session, t: Trial) -> TrialProgress:
    """The progress of a trial another station ran or runs, from the record: its safety state
    as that station's server last reported it; a trial still under way says where it runs
    (its live progress is that station's server's to tell)."""
    from server.crud.stations import controller_view_of

    view = controller_view_of(session=session, station=t.station or "")
    p = recorded_progress(t, view.safety_state if view.cannot_know_why is None else None)
    if t.status in UNFINISHED:
        known = view.cannot_know_why or "ask its server for the live progress"
        p.reason = f"running at station {t.station}; not final ({known})"
    return p


def recorded_progress(t: Trial, safety_state: str | None) -> TrialProgress:
    """A trial's progress from its record (it is not running in this process)."""
    played = t.samples_played or 0
    unfinished = t.status in UNFINISHED
    return TrialProgress(
        trial_id=t.id,
        status=TrialStatus.RUNNING if unfinished else TrialStatus(t.status),
        percent=round(100.0 * min(played, t.n_samples) / max(t.n_samples, 1), 2),
        samples_played=played,
        n_samples=t.n_samples,
        time_left_s=t.n_samples * DT_S if unfinished else 0.0,
        current_block=None,
        safety_state=safety_state or "UNKNOWN",
        reason=t.reason,
    )
