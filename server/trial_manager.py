"""Trials of the server's station: interlocks, start, progress, abort, outcome, crash recovery.

One trial at a time per station. :meth:`TrialManager.start` checks the interlocks (the
session is open, a fit is recorded, the don checklist is complete, the controller is alive and
has no latched fault, no other trial is under way), checks the protocol against the session's
patient limits, compiles it from the arm's current pose, stores the trial (``starting``),
then hands it to a :class:`server.trials.TrialRunner` (limits, program buffer, arm, start,
recording). A refusal at any step is audited and explained, and leaves nothing stored: the
trial row is deleted again, the half-written recording too.

Before anything is sent to the station, the protocol is dry-run on the patient's arm
(:mod:`server.dryruns`; an operator's earlier dry-run of the same version and fit is reused):
a predicted safety trip refuses the start, naming the fault, the time and the block.

The outcome (completed, aborted, tripped with its faults, failed) is written when the runner
finishes, with the recording's sample count, lost samples, size and SHA-256; every change of
state is audited and noted in the session's events.

:func:`recover` runs when the server starts: trials still ``starting``/``running`` belong to a
server that died. Their recordings are read (a truncated stream is readable up to its last
complete batch), counted and checksummed, and the trials are closed as ``interrupted`` with
what was lost; the session's events say so.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.device import DT_S, N_JOINTS
from controller.link import Ack, CommandKind, LinkClient, LinkError
from controller.protocol import CompiledProgram, ProtocolError, compile_protocol
from controller.safety import SafetyLimits, SafetyState
from server.core.errors import ConflictError, NotFoundError, UnavailableError
from server.crud.protocols import ProtocolInvalidError, get_protocol, lock
from server.crud.sessions import add_event, get_session, readiness
from server.db.models import ClinicalSession, Fit, Patient, Protocol, Trial, User, utcnow
from server.domain import audit
from server.domain.protocols import check, session_limits, translate
from server.dryruns import dry_run_for, trip_text
from server.recording import read_recording, sha256_file
from server.schemas.protocol import ProtocolBody
from server.schemas.trial import TrialProgress, TrialPublic
from server.trials import TrialResult, TrialRunner, TrialStartError

__all__ = ["TrialManager", "recorded_progress", "recover", "trial_public"]

logger = logging.getLogger(__name__)

UNFINISHED = ("starting", "running")
RECORDINGS_DIR = "recordings"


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
    )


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

    def __init__(self, services: Any) -> None:
        self.services = services
        self._lock = threading.Lock()
        self._active: _Active | None = None
        self._finished = threading.Condition()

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

    def _refuse(self, *, actor: User, session_id: str, protocol_id: str, reason: str) -> NoReturn:
        """Record a refused start and raise the matching error (409)."""
        self._record_refusal(
            actor=actor, session_id=session_id, protocol_id=protocol_id, reason=reason
        )
        raise ConflictError(reason)

    def _controller_view(self) -> Any:
        from server.api.routes.sessions import controller_view

        return controller_view(self.services)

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
        # 1. what the request names exists (404s are not audited as refusals)
        with svc.db.reader() as s:
            clinical = get_session(session=s, session_id=session_id)
            protocol = get_protocol(session=s, protocol_id=protocol_id)
            body = ProtocolBody.model_validate(protocol.body)
            status = clinical.status
            ready = readiness(session=s, clinical=clinical, controller=self._controller_view())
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

        # 2. interlocks
        if self._active is not None and self._active.runner.result is None:
            refuse(f"trial {self._active.trial_id} is under way on this station")
        if status != "open":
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
        # 5. the station's link, and the arm's pose for the program's start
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
        return self._mark_running(trial.id, runner, actor)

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
                status="starting",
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
            if t.status == "starting":  # the runner may have finished already (a short trial)
                t.status = "running"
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
                if t is None or t.status != "starting":
                    break
            time.sleep(0.02)
        rec = result.recording
        try:
            with svc.db.writer() as s:
                t = s.get(Trial, trial_id)
                if t is None:
                    return
                before = _snapshot(t)
                t.status = result.status
                t.reason = result.reason
                t.faults = list(result.faults)
                t.samples_played = result.samples_played
                t.ended_tick = result.ended_tick
                t.ended_at = utcnow()
                if result.status == "tripped":
                    ev = (
                        self._active.program.event_at(max(result.samples_played - 1, 0))
                        if (self._active is not None and self._active.trial_id == trial_id)
                        else None
                    )
                    t.trip = {
                        "faults": list(result.faults),
                        "tick": result.ended_tick,
                        "time_s": result.samples_played * DT_S,
                        "block": ev.label if ev else None,
                        "description": result.reason,
                    }
                file = self.data_dir / t.recording_path
                if rec is not None:
                    t.samples_recorded = rec.samples
                    t.lost_samples = rec.lost
                    t.recording_complete = bool(rec.complete)
                if file.exists():
                    t.recording_sha256 = sha256_file(file)
                    t.recording_bytes = file.stat().st_size
                _record_end(s, svc.audit_key, t, before, faults=list(result.faults))
                s.commit()
        except Exception:
            logger.exception("could not store the outcome of trial %s", trial_id)
        finally:
            active = self._active
            if active is not None and active.trial_id == trial_id:
                active.stored = True
                with contextlib.suppress(Exception):
                    active.client.detach()
            with self._finished:
                self._finished.notify_all()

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
            return TrialProgress(
                trial_id=trial_id,
                status="running",
                percent=round(p["percent"], 2),
                samples_played=p["samples_played"],
                n_samples=p["n_samples"],
                time_left_s=round(p["time_left_s"], 3),
                current_block=p["current_block"],
                safety_state=p["state"],
                reason="running",
            )
        assert t is not None
        snap = self.services.monitor.snapshot() if self.services.monitor is not None else None
        return recorded_progress(t, snap.safety_state if snap is not None else None)

    def abort(self, *, trial_id: str, actor: User, reason: str) -> None:
        """Stop a running trial (the station holds the arm where it is)."""
        a = self._active
        if a is None or a.trial_id != trial_id or a.runner.result is not None:
            raise ConflictError(f"trial {trial_id} is not running; nothing to abort")
        with self.services.db.writer() as s:
            audit.append(
                session=s,
                key=self.services.audit_key,
                user=actor,
                action="trial.abort",
                target_type="trial",
                target_id=trial_id,
                reason=reason,
            )
            s.commit()
        try:
            ack = a.runner.stop(f"aborted by {actor.username}: {reason}")
        except (LinkError, TimeoutError, OSError) as exc:
            raise UnavailableError(
                f"the stop was not acknowledged ({exc}); use the e-stop if the arm still moves"
            ) from exc
        if not ack.accepted:
            raise ConflictError(f"the controller refused the stop: {ack.reason}")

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
        """Stop a running trial at server shutdown, and let the recorder finish."""
        a = self._active
        if a is None or a.runner.result is not None:
            return
        with contextlib.suppress(Exception):
            a.runner.stop("the server is shutting down")
        a.runner.wait(timeout_s)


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


def recorded_progress(t: Trial, safety_state: str | None) -> TrialProgress:
    """A trial's progress from its record (it is not running in this process)."""
    played = t.samples_played or 0
    unfinished = t.status in UNFINISHED
    return TrialProgress(
        trial_id=t.id,
        status="running" if unfinished else t.status,  # type: ignore[arg-type]
        percent=round(100.0 * min(played, t.n_samples) / max(t.n_samples, 1), 2),
        samples_played=played,
        n_samples=t.n_samples,
        time_left_s=t.n_samples * DT_S if unfinished else 0.0,
        current_block=None,
        safety_state=safety_state or "UNKNOWN",
        reason=t.reason,
    )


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


def recover(services: Any, *, client: LinkClient | None = None) -> list[str]:
    """Close the trials a dead server left unfinished; return their ids (see module doc)."""
    data_dir = Path(services.settings.data_dir)
    closed: list[str] = []
    with services.db.writer() as s:
        rows = list(
            s.execute(
                select(Trial)
                .join(ClinicalSession, ClinicalSession.id == Trial.session_id)
                .where(
                    Trial.status.in_(UNFINISHED),
                    ClinicalSession.station == services.settings.station,
                )
            ).scalars()
        )
        for t in rows:
            before = _snapshot(t)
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
            t.status = "interrupted"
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
