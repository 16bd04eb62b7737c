"""Don/doff checklists of a session: start, confirm the next step, skip it (clinician)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.core.errors import ConflictError, NotFoundError
from server.core.roles import Role
from server.crud.sessions import add_event, require_open
from server.db.models import Checklist, ChecklistStep, ClinicalSession, StepStatus, User, utcnow
from server.domain import audit
from server.domain.checklists import PAPER_DON_TIME_S, TEMPLATES
from server.schemas.checklist import ChecklistPublic, StepPublic

__all__ = [
    "checklist_public",
    "confirm_step",
    "get_checklist",
    "list_checklists",
    "skip_step",
    "start_checklist",
]


def _steps(session: Session, checklist: Checklist) -> list[ChecklistStep]:
    return list(
        session.execute(
            select(ChecklistStep)
            .where(ChecklistStep.checklist_id == checklist.id)
            .order_by(ChecklistStep.position)
        ).scalars()
    )


def checklist_public(*, session: Session, checklist: Checklist) -> ChecklistPublic:
    """The API view of a checklist with per-step times."""
    steps = _steps(session, checklist)
    template = TEMPLATES[checklist.kind]
    safety = {s.key: s.safety for s in template.steps}
    out = []
    prev = checklist.started_at
    for st in steps:
        elapsed = None
        if st.done_at is not None:
            elapsed = (st.done_at - prev).total_seconds()
            prev = st.done_at
        out.append(
            StepPublic(
                position=st.position,
                key=st.key,
                title=st.title,
                safety=safety.get(st.key, False),
                status=st.status,  # type: ignore[arg-type]
                done_at=st.done_at,
                done_by=st.done_by,
                note=st.note,
                skip_reason=st.skip_reason,
                elapsed_s=elapsed,
            )
        )
    pending = [s for s in steps if s.status == StepStatus.PENDING]
    done = checklist.completed_at
    return ChecklistPublic(
        id=checklist.id,
        session_id=checklist.session_id,
        kind=checklist.kind,  # type: ignore[arg-type]
        template_version=checklist.template_version,
        started_at=checklist.started_at,
        started_by=checklist.started_by,
        completed_at=done,
        complete=done is not None,
        next_step=pending[0].key if pending else None,
        duration_s=None if done is None else (done - checklist.started_at).total_seconds(),
        paper_don_time_s=PAPER_DON_TIME_S,
        steps=out,
    )


def get_checklist(*, session: Session, clinical: ClinicalSession, checklist_id: str) -> Checklist:
    """The checklist ``checklist_id`` of this session (404 if it belongs to another one)."""
    cl = session.get(Checklist, checklist_id)
    if cl is None or cl.session_id != clinical.id:
        raise NotFoundError(f"checklist {checklist_id} not found in session {clinical.id}")
    return cl


def list_checklists(*, session: Session, clinical: ClinicalSession) -> list[Checklist]:
    """The checklists of a session, oldest first."""
    return list(
        session.execute(
            select(Checklist)
            .where(Checklist.session_id == clinical.id)
            .order_by(Checklist.started_at, Checklist.id)
        ).scalars()
    )


def start_checklist(
    *, session: Session, key: bytes, actor: User, clinical: ClinicalSession, kind: str
) -> Checklist:
    """Start a checklist from its template; one unfinished checklist of a kind at a time."""
    require_open(clinical)
    open_one = session.execute(
        select(Checklist.id).where(
            Checklist.session_id == clinical.id,
            Checklist.kind == kind,
            Checklist.completed_at.is_(None),
        )
    ).first()
    if open_one is not None:
        raise ConflictError(
            f"a {kind} checklist ({open_one[0]}) is already in progress in this session"
        )
    template = TEMPLATES[kind]
    cl = Checklist(
        session_id=clinical.id,
        kind=kind,
        template_version=template.version,
        started_by=actor.id,
        started_at=utcnow(),
    )
    session.add(cl)
    session.flush()
    for i, step in enumerate(template.steps, start=1):
        session.add(ChecklistStep(checklist_id=cl.id, position=i, key=step.key, title=step.title))
    session.flush()
    add_event(
        session=session,
        clinical=clinical,
        kind=f"{kind}_started",
        user=actor,
        detail={"checklist_id": cl.id},
    )
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="checklist.start",
        target_type="checklist",
        target_id=cl.id,
        after={"session_id": clinical.id, "kind": kind, "template": template.version},
    )
    return cl


def _next_step(session: Session, checklist: Checklist, key_: str) -> ChecklistStep:
    steps = _steps(session, checklist)
    if not any(s.key == key_ for s in steps):
        raise NotFoundError(f"step {key_!r} is not in this {checklist.kind} checklist")
    pending = [s for s in steps if s.status == StepStatus.PENDING]
    if not pending:
        raise ConflictError(f"the {checklist.kind} checklist is already complete")
    if pending[0].key != key_:
        raise ConflictError(
            f"step {key_!r} is not next; the next step is {pending[0].key!r} ({pending[0].title})"
        )
    return pending[0]


def _finish_if_done(
    session: Session, key: bytes, actor: User, clinical: ClinicalSession, cl: Checklist
) -> None:
    steps = _steps(session, cl)
    if any(s.status == StepStatus.PENDING for s in steps):
        return
    cl.completed_at = max((s.done_at for s in steps if s.done_at is not None), default=utcnow())
    session.flush()
    duration = (cl.completed_at - cl.started_at).total_seconds()
    add_event(
        session=session,
        clinical=clinical,
        kind=f"{cl.kind}_complete",
        user=actor,
        detail={"checklist_id": cl.id, "duration_s": duration},
    )
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="checklist.complete",
        target_type="checklist",
        target_id=cl.id,
        after={"duration_s": duration},
    )


def confirm_step(
    *,
    session: Session,
    key: bytes,
    actor: User,
    clinical: ClinicalSession,
    checklist: Checklist,
    step_key: str,
    note: str | None,
) -> ChecklistStep:
    """Confirm the next step (by ``actor``, now)."""
    require_open(clinical)
    step = _next_step(session, checklist, step_key)
    step.status, step.done_at = StepStatus.CONFIRMED, utcnow()
    step.done_by, step.note = actor.id, note
    session.flush()
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="checklist.step",
        target_type="checklist",
        target_id=checklist.id,
        before={"step": step.key, "status": StepStatus.PENDING},
        after={"step": step.key, "status": StepStatus.CONFIRMED, "note": note},
    )
    _finish_if_done(session, key, actor, clinical, checklist)
    return step


def skip_step(
    *,
    session: Session,
    key: bytes,
    actor: User,
    clinical: ClinicalSession,
    checklist: Checklist,
    step_key: str,
    reason: str,
) -> ChecklistStep:
    """Skip the next step: clinician or admin, with a reason (audited ``checklist.override``)."""
    if Role.parse(actor.role) < Role.CLINICIAN:
        raise PermissionError("skipping a checklist step needs the clinician role")
    require_open(clinical)
    step = _next_step(session, checklist, step_key)
    step.status, step.done_at, step.done_by, step.skip_reason = (
        StepStatus.SKIPPED,
        utcnow(),
        actor.id,
        reason,
    )
    session.flush()
    add_event(
        session=session,
        clinical=clinical,
        kind="checklist_override",
        user=actor,
        detail={"checklist_id": checklist.id, "step": step.key, "reason": reason},
    )
    audit.append(
        session=session,
        key=key,
        user=actor,
        action="checklist.override",
        target_type="checklist",
        target_id=checklist.id,
        before={"step": step.key, "status": StepStatus.PENDING},
        after={"step": step.key, "status": StepStatus.SKIPPED},
        reason=reason,
    )
    _finish_if_done(session, key, actor, clinical, checklist)
    return step
