"""SQLAlchemy 2.0 models of the clinical record (the database side; wire schemas are apart).

SI units in every column (m, kg, rad, N, s); times are UTC. Identifiers of clinical objects are
random UUIDs, so no object can be found by counting ids. The schema changes only through the
Alembic migrations in ``migrations/`` (a test compares these models with the migrated database).

Tables: ``users``, ``auth_sessions`` (browser sessions and bearer tokens, stored as keyed
hashes), ``audit_log`` + ``audit_head`` (the hash-chained, append-only audit trail; database
triggers refuse UPDATE and DELETE of ``audit_log``), ``patients``, ``clinical_sessions``,
``fits``, ``checklists`` + ``checklist_steps``, ``session_events``, ``protocols`` (named,
versioned perturbation protocols; a version that has been run is locked), ``trials`` (one run
of a protocol version in a session, with its outcome and its recording's metadata) and
``stations`` (each station of the installation as its running server last reported it:
docs/stations.md).
"""

from __future__ import annotations

import datetime as dt
import uuid
from enum import StrEnum
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    false,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

__all__ = [
    "UNFINISHED",
    "AuditEntry",
    "AuditHead",
    "AuthSession",
    "Base",
    "Checklist",
    "ChecklistStep",
    "ClinicalSession",
    "Fit",
    "Installation",
    "Patient",
    "Protocol",
    "RecordingChunk",
    "RecordingStore",
    "SessionEvent",
    "SessionStatus",
    "Station",
    "StepStatus",
    "Trial",
    "TrialStatus",
    "UTCDateTime",
    "User",
    "new_id",
    "utcnow",
]


def utcnow() -> dt.datetime:
    """The current time, UTC, timezone-aware."""
    return dt.datetime.now(dt.UTC)


def new_id() -> str:
    """A new random object id (UUID4 string)."""
    return str(uuid.uuid4())


class TrialStatus(StrEnum):
    """Where a trial is, or how it ended: the one spelling of each, stored as it is here
    (``trials.status``).

    A ``StrEnum``: a member *is* its string (``TrialStatus.RUNNING == "running"``), so the
    database, the audit rows, the session events and the JSON hold the plain words.
    """

    STARTING = "starting"
    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"
    TRIPPED = "tripped"
    FAILED = "failed"
    INTERRUPTED = "interrupted"  # the server stopped while it ran; closed at the next start


class SessionStatus(StrEnum):
    """Whether a clinical session is open (trials may run) or closed (``sessions.status``)."""

    OPEN = "open"
    CLOSED = "closed"


class StepStatus(StrEnum):
    """Where a checklist step is (``checklist_steps.status``): still to do, or done one way."""

    PENDING = "pending"
    CONFIRMED = "confirmed"
    SKIPPED = "skipped"


#: A trial still under way (or left so by a server that died): not ended yet.
UNFINISHED: tuple[TrialStatus, ...] = (TrialStatus.STARTING, TrialStatus.RUNNING)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timezone-aware UTC datetime on both SQLite (which stores naive text) and PostgreSQL."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"datetime {value!r} is naive; allowed: timezone-aware (UTC)")
        value = value.astimezone(dt.UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(
        self, value: dt.datetime | None, dialect: Dialect
    ) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    """Declarative base of every table."""

    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dt.datetime: UTCDateTime(),
        dict[str, Any]: JSON,
        list[Any]: JSON,
    }


class User(Base):
    """A person (or script account) who logs in; ``role`` is viewer/operator/clinician/admin."""

    __tablename__ = "users"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    username: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    password_hash: Mapped[str] = mapped_column(String(255))
    is_active: Mapped[bool] = mapped_column(Boolean, default=True)
    #: Set for a one-time password (the bootstrapped admin, an account an admin made through
    #: the API): every route but the password change refuses until it is changed.
    must_change_password: Mapped[bool] = mapped_column(
        Boolean, default=False, server_default=false()
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class AuthSession(Base):
    """A browser session (``kind='cookie'``) or a bearer token (``kind='bearer'``)."""

    __tablename__ = "auth_sessions"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    user_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(8))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[dt.datetime]
    revoked_at: Mapped[dt.datetime | None]


class AuditEntry(Base):
    """One row of the audit trail; ``row_hash`` chains it to the row before (``prev_hash``).

    ``ts`` is the UTC time as ISO 8601 text and ``before_json``/``after_json`` are canonical
    JSON text, so that the hashed bytes come back unchanged from any database.
    """

    __tablename__ = "audit_log"
    # keyset pages of a filtered listing, newest first (0007)
    __table_args__ = (
        Index("ix_audit_log_action_seq", "action", "seq"),
        Index("ix_audit_log_username_seq", "username", "seq"),
        Index("ix_audit_log_target_seq", "target_type", "target_id", "seq"),
    )

    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    ts: Mapped[str] = mapped_column(String(32), index=True)
    user_id: Mapped[str | None] = mapped_column(String(36))
    username: Mapped[str | None] = mapped_column(String(64), index=True)
    action: Mapped[str] = mapped_column(String(64), index=True)
    target_type: Mapped[str] = mapped_column(String(32), index=True)
    target_id: Mapped[str | None] = mapped_column(String(64), index=True)
    before_json: Mapped[str | None] = mapped_column(Text)
    after_json: Mapped[str | None] = mapped_column(Text)
    reason: Mapped[str | None] = mapped_column(Text)
    prev_hash: Mapped[str] = mapped_column(String(64))
    row_hash: Mapped[str] = mapped_column(String(64))


class AuditHead(Base):
    """The single row (id 1) naming the newest audit entry; locked while appending."""

    __tablename__ = "audit_head"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    last_seq: Mapped[int] = mapped_column(Integer)
    last_hash: Mapped[str] = mapped_column(String(64))


class Installation(Base):
    """The single row (id 1) naming the installation: the fingerprint of the key the database
    was created with (never the key; server/domain/installation.py, docs/installation.md)."""

    __tablename__ = "installation"
    __table_args__ = (CheckConstraint("id = 1", name="installation_single_row"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    key_fingerprint: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    created_by: Mapped[str] = mapped_column(String(200))


class Patient(Base):
    """A pseudonymised patient: no name, a code; measurements in SI units."""

    __tablename__ = "patients"
    # the search's trigram indexes, on PostgreSQL only (0008)
    __table_args__ = tuple(
        Index(
            name,
            text(expression),
            postgresql_using="gin",
            postgresql_ops={expression: "gin_trgm_ops"},
        ).ddl_if(dialect="postgresql")
        for name, expression in (
            ("ix_patients_code_trgm", "lower(code)"),
            ("ix_patients_diagnosis_trgm", "lower(coalesce(diagnosis, ''))"),
        )
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    code: Mapped[str] = mapped_column(String(32), unique=True)
    birth_year: Mapped[int] = mapped_column(Integer)
    sex: Mapped[str] = mapped_column(String(8))
    body_mass_kg: Mapped[float] = mapped_column(Float)
    height_m: Mapped[float] = mapped_column(Float)
    affected_side: Mapped[str] = mapped_column(String(8))
    diagnosis: Mapped[str | None] = mapped_column(String(200))
    diagnosis_date: Mapped[dt.date | None] = mapped_column(Date)
    fugl_meyer_ue: Mapped[int | None] = mapped_column(Integer)
    modified_ashworth: Mapped[str | None] = mapped_column(String(2))
    #: Measured passive range of motion, rad: [[min, max] per joint q1..q4] (or None).
    passive_rom_rad: Mapped[list[Any] | None] = mapped_column(JSON)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class SessionCount(Base):
    """How many sessions have ``status``: kept exact by triggers on ``clinical_sessions``
    (0009), so the session list's count is a read of two rows, not a scan of the table."""

    __tablename__ = "session_counts"

    status: Mapped[str] = mapped_column(String(8), primary_key=True)
    n: Mapped[int] = mapped_column(BigInteger)


class ClinicalSession(Base):
    """A measurement session of one patient at one station, run by an operator."""

    __tablename__ = "clinical_sessions"
    # keyset pages of the session list, newest first, whole or by patient or status (0007)
    __table_args__ = (
        Index("ix_clinical_sessions_created_id", "created_at", "id"),
        Index("ix_clinical_sessions_patient_created_id", "patient_id", "created_at", "id"),
        Index("ix_clinical_sessions_status_created_id", "status", "created_at", "id"),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    patient_id: Mapped[str] = mapped_column(
        ForeignKey("patients.id", ondelete="RESTRICT"), index=True
    )
    operator_id: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))
    station: Mapped[str] = mapped_column(String(32))
    status: Mapped[str] = mapped_column(String(8), default=SessionStatus.OPEN)
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow, index=True)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[dt.datetime | None]


class Fit(Base):
    """The exoskeleton settings computed for a session (inputs and result in SI units)."""

    __tablename__ = "fits"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    session_id: Mapped[str] = mapped_column(
        ForeignKey("clinical_sessions.id", ondelete="CASCADE"), index=True
    )
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    created_by: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))
    inputs: Mapped[dict[str, Any]] = mapped_column(JSON)
    result: Mapped[dict[str, Any]] = mapped_column(JSON)


class Checklist(Base):
    """A don or doff checklist of a session, made from a template."""

    __tablename__ = "checklists"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    session_id: Mapped[str] = mapped_column(
        ForeignKey("clinical_sessions.id", ondelete="CASCADE"), index=True
    )
    kind: Mapped[str] = mapped_column(String(8))
    template_version: Mapped[str] = mapped_column(String(16))
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_by: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))
    completed_at: Mapped[dt.datetime | None]


class ChecklistStep(Base):
    """One step of a checklist: pending, confirmed (by whom, when) or skipped (with reason)."""

    __tablename__ = "checklist_steps"
    __table_args__ = (UniqueConstraint("checklist_id", "position"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    checklist_id: Mapped[str] = mapped_column(
        ForeignKey("checklists.id", ondelete="CASCADE"), index=True
    )
    position: Mapped[int] = mapped_column(Integer)
    key: Mapped[str] = mapped_column(String(40))
    title: Mapped[str] = mapped_column(String(200))
    status: Mapped[str] = mapped_column(String(12), default=StepStatus.PENDING)
    done_at: Mapped[dt.datetime | None]
    done_by: Mapped[str | None] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))
    note: Mapped[str | None] = mapped_column(Text)
    skip_reason: Mapped[str | None] = mapped_column(Text)


class SessionEvent(Base):
    """Something that happened during a session (fit recorded, checklist done, e-stop, note)."""

    __tablename__ = "session_events"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    session_id: Mapped[str] = mapped_column(
        ForeignKey("clinical_sessions.id", ondelete="CASCADE"), index=True
    )
    ts: Mapped[dt.datetime] = mapped_column(default=utcnow)
    kind: Mapped[str] = mapped_column(String(40))
    user_id: Mapped[str | None] = mapped_column(String(36))
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class Protocol(Base):
    """One version of a perturbation protocol; ``body`` is its wire form (API units).

    A version that has been run (``locked``) never changes; editing it makes version + 1.
    """

    __tablename__ = "protocols"
    __table_args__ = (UniqueConstraint("name", "version"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(100), index=True)
    version: Mapped[int] = mapped_column(Integer)
    description: Mapped[str] = mapped_column(Text, default="")
    kind: Mapped[str] = mapped_column(String(8))  # torque | position
    body: Mapped[dict[str, Any]] = mapped_column(JSON)
    duration_s: Mapped[float] = mapped_column(Float)
    builtin: Mapped[bool] = mapped_column(Boolean, default=False)
    locked: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    created_by: Mapped[str | None] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))


class Trial(Base):
    """One run of a protocol version in a session, its outcome and its recording.

    ``status``: a :class:`TrialStatus` (starting, running, completed, aborted, tripped, failed
    or interrupted: the server stopped while it ran; found and closed at the next start).
    ``recording_path`` is relative to the data directory; ``lost_samples`` counts samples the
    controller played that are not in the recording (0 in a normal run; None where it could not
    be determined).
    """

    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("session_id", "run"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    session_id: Mapped[str] = mapped_column(
        ForeignKey("clinical_sessions.id", ondelete="CASCADE"), index=True
    )
    protocol_id: Mapped[str] = mapped_column(ForeignKey("protocols.id", ondelete="RESTRICT"))
    run: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(12), index=True)
    reason: Mapped[str] = mapped_column(Text, default="")
    faults: Mapped[list[Any]] = mapped_column(JSON, default=list)
    trip: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    started_by: Mapped[str] = mapped_column(ForeignKey("users.id", ondelete="RESTRICT"))
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[dt.datetime | None]
    seed: Mapped[int] = mapped_column(Integer, default=0)
    mode: Mapped[str] = mapped_column(String(12))
    limits: Mapped[dict[str, Any]] = mapped_column(JSON)
    events: Mapped[list[Any]] = mapped_column(JSON, default=list)
    n_samples: Mapped[int] = mapped_column(Integer)
    samples_played: Mapped[int | None] = mapped_column(Integer)
    program_id: Mapped[int | None] = mapped_column(Integer)
    controller_pid: Mapped[int | None] = mapped_column(Integer)
    started_tick: Mapped[int | None] = mapped_column(BigInteger)
    ended_tick: Mapped[int | None] = mapped_column(BigInteger)
    recording_path: Mapped[str] = mapped_column(String(255))
    recording_format: Mapped[str] = mapped_column(String(40), default="arrow-ipc-stream+zstd")
    samples_recorded: Mapped[int | None] = mapped_column(Integer)
    lost_samples: Mapped[int | None] = mapped_column(Integer)
    recording_complete: Mapped[bool] = mapped_column(Boolean, default=False)
    recording_sha256: Mapped[str | None] = mapped_column(String(64))
    recording_bytes: Mapped[int | None] = mapped_column(BigInteger)
    #: The station that ran it and the identity of its server then (``stations.server_id``);
    #: None on rows written before stations were recorded.
    station: Mapped[str | None] = mapped_column(String(32), index=True)
    server_id: Mapped[str | None] = mapped_column(String(36))


class RecordingStore(Base):
    """A trial's recording as the database holds it (``recordings``; docs/recordings.md).

    ``chunks``/``rows``/``bytes``: what is stored so far; ``sha256`` is the whole file's, known
    once the recorder has closed it; ``complete`` is True only when every chunk is stored and
    their bytes put together have that SHA-256. Nothing reads a recording that is not complete
    as final.
    """

    __tablename__ = "recordings"

    trial_id: Mapped[str] = mapped_column(
        ForeignKey("trials.id", ondelete="CASCADE"), primary_key=True
    )
    format: Mapped[str] = mapped_column(String(40))
    chunks: Mapped[int] = mapped_column(Integer, default=0)
    rows: Mapped[int] = mapped_column(BigInteger, default=0)
    bytes: Mapped[int] = mapped_column(BigInteger, default=0)
    sha256: Mapped[str | None] = mapped_column(String(64))
    complete: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class RecordingChunk(Base):
    """One stored piece of a recording file (``recording_chunks``): the file's bytes from
    ``byte_offset`` (an Arrow IPC message or several; the first holds the schema), the
    ``rows`` samples from ``first_row`` they hold, and their SHA-256."""

    __tablename__ = "recording_chunks"

    trial_id: Mapped[str] = mapped_column(
        ForeignKey("recordings.trial_id", ondelete="CASCADE"), primary_key=True
    )
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    first_row: Mapped[int] = mapped_column(BigInteger)
    rows: Mapped[int] = mapped_column(Integer)
    byte_offset: Mapped[int] = mapped_column(BigInteger)
    payload: Mapped[bytes] = mapped_column(LargeBinary)
    sha256: Mapped[str] = mapped_column(String(64))


class Station(Base):
    """A station of the installation (one ``limpact serve`` and its controller), as its
    running server reports it about once a second (docs/stations.md).

    ``name`` is the shared-memory station name. ``server_id`` is made afresh at each start of
    its server; ``last_seen_at`` is the server's liveness (a row not refreshed for a few
    seconds is offline). The controller's state is the server's view of it; ``session_id`` is
    the session whose trial it runs, else the newest session open at the station.
    """

    __tablename__ = "stations"

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    server_id: Mapped[str] = mapped_column(String(36))
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[dt.datetime]
    last_seen_at: Mapped[dt.datetime] = mapped_column(index=True)
    stopped_at: Mapped[dt.datetime | None]
    backend: Mapped[str] = mapped_column(String(8))  # sim | daq
    controller_alive: Mapped[bool] = mapped_column(Boolean, default=False)
    safety_state: Mapped[str | None] = mapped_column(String(16))
    mode: Mapped[str | None] = mapped_column(String(16))
    latched_fault: Mapped[bool] = mapped_column(Boolean, default=False)
    faults: Mapped[str] = mapped_column(String(500), default="")
    session_id: Mapped[str | None] = mapped_column(String(36))
    trial_id: Mapped[str | None] = mapped_column(String(36))
    operator_username: Mapped[str | None] = mapped_column(String(64))
