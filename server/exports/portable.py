"""Portable export and import of an installation's database and recordings as one zip file.

:func:`export_archive` writes the whole database, or only chosen patients with everything that
hangs off them, and :func:`import_archive` loads such an archive into an *empty* installation
(``limpact export`` / ``limpact import``; docs/export.md has the user's side).

Layout of an archive (format ``limpact-export``, version :data:`FORMAT_VERSION`)::

    manifest.json                  format, schema revision, time, filter, counts, columns,
                                   SHA-256 and size of every other member, recordings, audit
    tables/<table>.jsonl           one JSON object per row, keys = column names
    recordings/<trial id>.arrows   each trial's recording file, byte for byte

Values are JSON as they are in the database (SI units), times as ISO 8601 UTC text, dates as
``YYYY-MM-DD``. Exported tables, in the order they are inserted: ``users``, ``patients``,
``protocols``, ``clinical_sessions``, ``fits``, ``checklists``, ``checklist_steps``,
``session_events``, ``trials``, ``audit_log``. Never exported: ``auth_sessions`` (login tokens),
``audit_head`` (its seq and hash are in the manifest) and the users' password hashes.

Rules (the reasons are in docs/export.md):

* **Export** reads one consistent snapshot (a read transaction; REPEATABLE READ on PostgreSQL).
  A patient filter takes those patients, their sessions and the sessions' fits, checklists with
  their steps, events and trials, the protocols those trials ran, the users any of these rows
  name, and the audit rows whose target is one of the exported objects. A recording whose bytes
  do not match its trial's ``recording_sha256`` stops the export (such an archive could not be
  imported); a recording file that is not there is listed in the manifest. The archive is
  written next to its final name and renamed when complete, mode 0600; the export is audited
  (``database.export``) with the counts and the archive's SHA-256.
* **Users** travel without their password hashes (an archive is a file that travels; a hash in
  it could be attacked offline). An imported account keeps its id, name, role and state but can
  log in only after ``limpact user passwd NAME``. A name that exists already in the target (the
  target's own ``admin``) is not imported: every reference to the archived account is mapped to
  the target's account of that name.
* **Import** goes into an installation without clinical data (no patients, sessions, fits,
  checklists, events or trials, no protocols but the built-in ones a server stores at start;
  user accounts and their audit rows may exist), and refuses otherwise. A target's built-in
  protocol with the name and version of one in the archive is replaced by the archive's row
  (it has never run), so that the imported trials point at what they ran. Before it changes
  anything it checks the manifest, the schema revision (an archive from a newer or unknown
  revision is refused; an older one is read, columns it lacks take their defaults), that the
  target is empty and every member's SHA-256. Then, in one transaction, it inserts every row,
  copies the recordings (each checked against its trial's ``recording_sha256`` while it is
  copied; an existing file is never overwritten), appends the audit rows and commits. Any
  failure rolls the transaction back and removes the files it copied.
* **Audit trail**: the target's chain is keyed with the target's secret, so the source's rows
  (keyed with the source's) cannot be verified there. Each archived audit row is appended to
  the target's chain as an ``audit.imported`` row (same target type and id, user None) whose
  ``after`` holds the original row verbatim: time, user, action, before/after text, reason,
  ``prev_hash`` and ``row_hash``. The target's ``limpact audit verify`` passes, and whoever has
  the source's secret can still check every original row from these payloads. A final
  ``database.import`` row records the archive's SHA-256, the counts, the source chain's head
  seq and hash (and whether it verified at export) and how the users were mapped.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import io
import json
import os
import re
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any, Literal

from alembic.script import ScriptDirectory
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import CompoundSelect, Select, Table, func, insert, select, union
from sqlalchemy import types as sqltypes
from sqlalchemy.exc import DataError, IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from server.core.roles import Role
from server.db.engine import Database
from server.db.migrate import alembic_config, current_revision
from server.db.models import (
    AuditEntry,
    Base,
    Checklist,
    ChecklistStep,
    ClinicalSession,
    Fit,
    Patient,
    Protocol,
    SessionEvent,
    Trial,
    User,
    UTCDateTime,
    new_id,
    utcnow,
)
from server.domain import audit
from server.trials.recording import sha256_file

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "IMPORTED_PASSWORD_HASH",
    "TABLES",
    "ExportResult",
    "ImportResult",
    "Manifest",
    "PortableError",
    "Progress",
    "ProgressFn",
    "export_archive",
    "import_archive",
    "read_manifest",
]

FORMAT: Literal["limpact-export"] = "limpact-export"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
#: Exported tables in insertion order (a table's foreign keys point at tables before it).
TABLES: tuple[str, ...] = (
    "users",
    "patients",
    "protocols",
    "clinical_sessions",
    "fits",
    "checklists",
    "checklist_steps",
    "session_events",
    "trials",
    "audit_log",
)
#: Tables that must be empty in the target of an import.
CLINICAL_TABLES: tuple[str, ...] = (
    "patients",
    "clinical_sessions",
    "fits",
    "checklists",
    "checklist_steps",
    "session_events",
    "protocols",
    "trials",
)
#: Columns that name a user, per table (mapped when an archived user becomes a target user).
USER_COLUMNS: dict[str, tuple[str, ...]] = {
    "clinical_sessions": ("operator_id",),
    "fits": ("created_by",),
    "checklists": ("started_by",),
    "checklist_steps": ("done_by",),
    "session_events": ("user_id",),
    "protocols": ("created_by",),
    "trials": ("started_by",),
}
#: The password hash of an imported account: no argon2 hash, so no password matches it.
IMPORTED_PASSWORD_HASH = "!imported: no password; set one with limpact user passwd"
_NOT_EXPORTED = {"users": frozenset({"password_hash"})}
_BATCH_ROWS = 1000
_CHUNK_BYTES = 1 << 20
_PROGRESS_BYTES = 8 << 20
_HEX64 = r"^[0-9a-f]{64}$"
_SAFE_SUFFIX = re.compile(r"^\.[A-Za-z0-9]{1,12}$")


class PortableError(ValueError):
    """An export or import refused or failed; the message says why and what to do."""


@dataclass(frozen=True)
class Progress:
    """How far a long step is: ``action`` (exporting, verifying, importing, copying) of
    ``item`` (a table, ``recordings`` or ``archive``), ``done`` of ``total`` ``unit``
    (``rows`` or ``bytes``)."""

    action: str
    item: str
    done: int
    total: int
    unit: Literal["rows", "bytes"]


ProgressFn = Callable[[Progress], None]


def _no_progress(_p: Progress) -> None:
    return None


# -- the manifest --------------------------------------------------------------------------------


class MemberInfo(BaseModel):
    """Checksum and size of one archive member."""

    model_config = ConfigDict(extra="forbid")
    sha256: str = Field(pattern=_HEX64)
    bytes: int = Field(ge=0)


class RecordingInfo(BaseModel):
    """One trial's recording file in the archive."""

    model_config = ConfigDict(extra="forbid")
    trial_id: str
    member: str
    recording_path: str
    sha256: str = Field(pattern=_HEX64)
    bytes: int = Field(ge=0)


class MissingRecording(BaseModel):
    """A trial whose recording file was not in the source's data directory."""

    model_config = ConfigDict(extra="forbid")
    trial_id: str
    recording_path: str


class FilterInfo(BaseModel):
    """What was exported: ``patients`` None for the whole database, else the codes."""

    model_config = ConfigDict(extra="forbid")
    patients: list[str] | None = None


class AuditInfo(BaseModel):
    """The source's audit chain at export."""

    model_config = ConfigDict(extra="forbid")
    scope: Literal["all", "exported objects"]
    rows: int = Field(ge=0)
    source_head_seq: int = Field(ge=0)
    source_head_hash: str = Field(pattern=_HEX64)
    source_chain_ok: bool


class UsersInfo(BaseModel):
    """How the accounts were exported."""

    model_config = ConfigDict(extra="forbid")
    password_hashes: bool = False


class Manifest(BaseModel):
    """``manifest.json``: what the archive holds and how to check it."""

    model_config = ConfigDict(extra="forbid")
    format: Literal["limpact-export"]
    format_version: int
    schema_revision: str
    created_at: dt.datetime
    filter: FilterInfo
    counts: dict[str, int]
    columns: dict[str, list[str]]
    members: dict[str, MemberInfo]
    recordings: list[RecordingInfo]
    missing_recordings: list[MissingRecording]
    audit: AuditInfo
    users: UsersInfo


def read_manifest(zf: zipfile.ZipFile) -> Manifest:
    """The archive's manifest, checked; :class:`PortableError` naming what is wrong."""
    try:
        raw = json.loads(zf.read(MANIFEST_NAME))
    except KeyError:
        raise PortableError(
            f"the archive has no {MANIFEST_NAME}; allowed: an archive made by limpact export"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PortableError(f"{MANIFEST_NAME} is not valid JSON: {exc}") from None
    except (zipfile.BadZipFile, OSError) as exc:
        raise PortableError(f"archive member {MANIFEST_NAME!r} is corrupted: {exc}") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        got = raw.get("format") if isinstance(raw, dict) else None
        raise PortableError(f"{MANIFEST_NAME} has format {got!r}; allowed: {FORMAT!r}")
    version = raw.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version > FORMAT_VERSION:
        raise PortableError(
            f"{MANIFEST_NAME} has format_version {version!r}; this server reads versions "
            f"1-{FORMAT_VERSION}: upgrade the server"
        )
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise PortableError(f"{MANIFEST_NAME} field {where} is not valid: {err['msg']}") from None
    unknown = sorted(set(manifest.counts) - set(TABLES))
    if unknown:
        raise PortableError(
            f"{MANIFEST_NAME} names table(s) {unknown}; allowed: {', '.join(TABLES)}"
        )
    return manifest


# -- helpers -------------------------------------------------------------------------------------


def _table(name: str) -> Table:
    return Base.metadata.tables[name]


def _exported_columns(name: str) -> list[str]:
    skip = _NOT_EXPORTED.get(name, frozenset())
    return [c.name for c in _table(name).columns if c.name not in skip]


def _json_default(value: Any) -> Any:
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _json_line(row: dict[str, Any]) -> bytes:
    text = json.dumps(row, ensure_ascii=False, separators=(",", ":"), default=_json_default)
    return (text + "\n").encode()


def _member(name: str) -> str:
    return f"tables/{name}.jsonl"


def _zipinfo(name: str, when: dt.datetime, compress: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=when.timetuple()[:6])
    info.compress_type = compress
    info.external_attr = 0o600 << 16
    return info


def _chunks(f: IO[bytes]) -> Iterator[bytes]:
    while chunk := f.read(_CHUNK_BYTES):
        yield chunk


class _HashingWriter:
    """Write to a zip member, counting bytes and hashing them."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.sha = hashlib.sha256()
        self.bytes = 0

    def write(self, data: bytes) -> None:
        self._f.write(data)
        self.sha.update(data)
        self.bytes += len(data)

    def info(self) -> MemberInfo:
        return MemberInfo(sha256=self.sha.hexdigest(), bytes=self.bytes)


@contextlib.contextmanager
def _snapshot(db: Database) -> Iterator[Session]:
    """A read-only session that sees one consistent state of the whole database."""
    if db.dialect == "postgresql":
        with db.engine.connect() as conn:
            conn.execution_options(isolation_level="REPEATABLE READ", postgresql_readonly=True)
            with Session(bind=conn) as session:
                yield session
        return
    # SQLite in WAL mode: a read transaction sees the state at its first read.
    with db.reader() as session:
        yield session


def _count(session: Session, stmt: Select[Any]) -> int:
    return int(session.execute(select(func.count()).select_from(stmt.subquery())).scalar_one())


# -- export --------------------------------------------------------------------------------------


@dataclass
class ExportResult:
    """What :func:`export_archive` wrote."""

    path: Path
    sha256: str
    bytes: int
    counts: dict[str, int]
    recordings: int
    recording_bytes: int
    missing_recordings: list[MissingRecording]
    source_chain_ok: bool
    source_head_seq: int  # the audit chain's head in the manifest (an anchor to keep)
    source_head_hash: str


def _selection(codes: Sequence[str] | None) -> dict[str, Select[Any]]:
    """The SELECT of each exported table (all rows, or what hangs off the chosen patients)."""
    tables = {name: _table(name) for name in TABLES}
    pk = {name: list(t.primary_key.columns) for name, t in tables.items()}
    if codes is None:
        return {name: select(t).order_by(*pk[name]) for name, t in tables.items()}
    lowered = sorted({c.strip().lower() for c in codes})
    patients = select(Patient.id).where(func.lower(Patient.code).in_(lowered))
    sessions = select(ClinicalSession.id).where(ClinicalSession.patient_id.in_(patients))
    checklists = select(Checklist.id).where(Checklist.session_id.in_(sessions))
    protocols = select(Trial.protocol_id).where(Trial.session_id.in_(sessions))
    users: CompoundSelect[Any] = union(
        select(ClinicalSession.operator_id).where(ClinicalSession.id.in_(sessions)),
        select(Fit.created_by).where(Fit.session_id.in_(sessions)),
        select(Checklist.started_by).where(Checklist.id.in_(checklists)),
        select(ChecklistStep.done_by).where(ChecklistStep.checklist_id.in_(checklists)),
        select(SessionEvent.user_id).where(SessionEvent.session_id.in_(sessions)),
        select(Protocol.created_by).where(Protocol.id.in_(protocols)),
        select(Trial.started_by).where(Trial.session_id.in_(sessions)),
    )
    where = {
        "users": User.id.in_(users),
        "patients": Patient.id.in_(patients),
        "protocols": Protocol.id.in_(protocols),
        "clinical_sessions": ClinicalSession.id.in_(sessions),
        "fits": Fit.session_id.in_(sessions),
        "checklists": Checklist.id.in_(checklists),
        "checklist_steps": ChecklistStep.checklist_id.in_(checklists),
        "session_events": SessionEvent.session_id.in_(sessions),
        "trials": Trial.session_id.in_(sessions),
    }
    out = {
        name: select(tables[name]).where(cond).order_by(*pk[name]) for name, cond in where.items()
    }
    # The audit rows are filtered while they are written (their targets are known by then).
    out["audit_log"] = select(tables["audit_log"]).order_by(AuditEntry.seq)
    return out


def _check_codes(session: Session, codes: Sequence[str]) -> list[str]:
    if not codes:
        raise PortableError("--patient was given without a code; allowed: a patient code")
    found = {
        c.lower(): c
        for c in session.execute(
            select(Patient.code).where(func.lower(Patient.code).in_([x.lower() for x in codes]))
        ).scalars()
    }
    missing = [c for c in codes if c.strip().lower() not in found]
    if missing:
        raise PortableError(
            f"patient code {missing[0]!r} is not in the database; allowed: an existing patient code"
        )
    return sorted(set(found.values()))


def export_archive(
    *,
    db: Database,
    key: bytes,
    data_dir: Path,
    out: Path,
    patient_codes: Sequence[str] | None = None,
    progress: ProgressFn | None = None,
    actor: User | None = None,
) -> ExportResult:
    """Write the database (or the patients with ``patient_codes``) and their recordings to
    the zip file ``out`` (which must not exist); audit it as ``database.export`` (by
    ``actor``: the API's user; None for the CLI).

    ``key`` is the installation's audit key (to check the chain at export); ``data_dir`` is
    where the trials' ``recording_path`` are relative to.
    """
    report = progress or _no_progress
    out = Path(out)
    if out.exists():
        raise PortableError(f"--out {str(out)!r} exists; allowed: a file name not in use")
    if not out.parent.is_dir():
        raise PortableError(f"--out {str(out)!r}: the directory {str(out.parent)!r} does not exist")
    part = out.with_name(f".{out.name}.part")
    created = utcnow()
    try:
        fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    except OSError as exc:
        raise PortableError(f"--out {str(out)!r} cannot be written: {exc.strerror}") from None
    try:
        with (
            os.fdopen(fd, "wb") as raw,
            zipfile.ZipFile(raw, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf,
        ):
            manifest = _write_archive(zf, db, key, data_dir, patient_codes, created, report)
        sha = sha256_file(part)
        size = part.stat().st_size
        with db.writer() as session:
            audit.append(
                session=session,
                key=key,
                user=actor,
                action="database.export",
                target_type="archive",
                target_id=sha,
                after={
                    "file": out.name,
                    "bytes": size,
                    "format_version": FORMAT_VERSION,
                    "schema_revision": manifest.schema_revision,
                    "filter": manifest.filter.model_dump(),
                    "counts": manifest.counts,
                    "recordings": len(manifest.recordings),
                    "missing_recordings": len(manifest.missing_recordings),
                },
            )
            session.flush()
            os.replace(part, out)
            try:
                session.commit()
            except BaseException:
                out.unlink(missing_ok=True)
                raise
    except OSError as exc:
        part.unlink(missing_ok=True)
        raise PortableError(f"the export to {str(out)!r} failed: {exc}") from None
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    return ExportResult(
        path=out,
        sha256=sha,
        bytes=size,
        counts=manifest.counts,
        recordings=len(manifest.recordings),
        recording_bytes=sum(r.bytes for r in manifest.recordings),
        missing_recordings=manifest.missing_recordings,
        source_chain_ok=manifest.audit.source_chain_ok,
        source_head_seq=manifest.audit.source_head_seq,
        source_head_hash=manifest.audit.source_head_hash,
    )


def _write_archive(
    zf: zipfile.ZipFile,
    db: Database,
    key: bytes,
    data_dir: Path,
    patient_codes: Sequence[str] | None,
    created: dt.datetime,
    report: ProgressFn,
) -> Manifest:
    members: dict[str, MemberInfo] = {}
    counts: dict[str, int] = {}
    exported_ids: set[str] = set()
    trials: list[tuple[str, str, str | None]] = []  # id, recording_path, recording_sha256
    with _snapshot(db) as session:
        revision = current_revision(db.engine)
        if revision is None:
            raise PortableError("the database has no schema; run limpact serve once first")
        codes = None if patient_codes is None else _check_codes(session, patient_codes)
        selection = _selection(codes)
        for name in TABLES:
            stmt = selection[name]
            total = _count(session, stmt)
            columns = _exported_columns(name)
            keep_audit = name == "audit_log" and codes is not None
            info = _zipinfo(_member(name), created, zipfile.ZIP_DEFLATED)
            with zf.open(info, "w", force_zip64=True) as f:
                w = _HashingWriter(f)
                n = 0
                rows = session.execute(stmt, execution_options={"yield_per": _BATCH_ROWS})
                for mapping in rows.mappings():
                    if keep_audit and mapping["target_id"] not in exported_ids:
                        continue
                    row = {c: mapping[c] for c in columns}
                    w.write(_json_line(row))
                    n += 1
                    if name != "audit_log":
                        exported_ids.add(row["id"])
                    if name == "trials":
                        trials.append((row["id"], row["recording_path"], row["recording_sha256"]))
                    if n % _BATCH_ROWS == 0:
                        report(Progress("exporting", name, n, total, "rows"))
            report(Progress("exporting", name, n, n if keep_audit else total, "rows"))
            members[_member(name)] = w.info()
            counts[name] = n
        recordings, missing = _write_recordings(zf, data_dir, trials, created, report)
        for r in recordings:
            members[r.member] = MemberInfo(sha256=r.sha256, bytes=r.bytes)
        check = audit.verify(session=session, key=key)
    manifest = Manifest(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        schema_revision=revision,
        created_at=created,
        filter=FilterInfo(patients=codes),
        counts=counts,
        columns={name: _exported_columns(name) for name in TABLES},
        members=members,
        recordings=recordings,
        missing_recordings=missing,
        audit=AuditInfo(
            scope="all" if codes is None else "exported objects",
            rows=counts["audit_log"],
            source_head_seq=check.head_seq,
            source_head_hash=check.head_hash,
            source_chain_ok=check.ok,
        ),
        users=UsersInfo(password_hashes=False),
    )
    text = json.dumps(manifest.model_dump(mode="json"), indent=2, ensure_ascii=False) + "\n"
    zf.writestr(_zipinfo(MANIFEST_NAME, created, zipfile.ZIP_DEFLATED), text.encode())
    return manifest


def _recording_member(trial_id: str, recording_path: str) -> str:
    suffix = PurePosixPath(recording_path).suffix
    return f"recordings/{trial_id}{suffix if _SAFE_SUFFIX.match(suffix) else ''}"


def _write_recordings(
    zf: zipfile.ZipFile,
    data_dir: Path,
    trials: list[tuple[str, str, str | None]],
    created: dt.datetime,
    report: ProgressFn,
) -> tuple[list[RecordingInfo], list[MissingRecording]]:
    present: list[tuple[str, str, str | None, Path, int]] = []
    missing: list[MissingRecording] = []
    for trial_id, rel, expected in trials:
        if not rel:
            continue  # the trial was refused before it recorded anything
        src = data_dir / rel
        if src.is_file():
            present.append((trial_id, rel, expected, src, src.stat().st_size))
        else:
            missing.append(MissingRecording(trial_id=trial_id, recording_path=rel))
    total = sum(p[4] for p in present)
    done = 0
    last_report = 0
    out: list[RecordingInfo] = []
    report(Progress("exporting", "recordings", 0, total, "bytes"))
    for trial_id, rel, expected, src, _size in present:
        member = _recording_member(trial_id, rel)
        # Recordings are zstd-compressed already: stored, not deflated again.
        info = _zipinfo(member, created, zipfile.ZIP_STORED)
        with open(src, "rb") as fin, zf.open(info, "w", force_zip64=True) as f:
            w = _HashingWriter(f)
            for chunk in _chunks(fin):
                w.write(chunk)
                done += len(chunk)
                if done - last_report >= _PROGRESS_BYTES:
                    last_report = done
                    report(Progress("exporting", "recordings", done, total, "bytes"))
        got = w.info()
        if expected is not None and got.sha256 != expected:
            raise PortableError(
                f"the recording of trial {trial_id} ({rel}) has SHA-256 {got.sha256} but the "
                f"trial says {expected}: the file was changed or damaged; restore it from a "
                "backup, or export without this patient"
            )
        out.append(
            RecordingInfo(
                trial_id=trial_id,
                member=member,
                recording_path=rel,
                sha256=got.sha256,
                bytes=got.bytes,
            )
        )
    report(Progress("exporting", "recordings", done, done, "bytes"))
    return out, missing


# -- import --------------------------------------------------------------------------------------


@dataclass
class ImportResult:
    """What :func:`import_archive` loaded."""

    archive_sha256: str
    counts: dict[str, int]
    recordings: int
    recording_bytes: int
    users_created: list[str] = field(default_factory=list)
    users_mapped: list[str] = field(default_factory=list)
    audit_rows_imported: int = 0


def _check_revision(db: Database, revision: str) -> None:
    target = current_revision(db.engine)
    if target is None:
        raise PortableError("the target database has no schema; it must be migrated first")
    script = ScriptDirectory.from_config(alembic_config())
    known = {r.revision for r in script.iterate_revisions(target, "base")}
    if revision not in known:
        raise PortableError(
            f"the archive has schema revision {revision!r}, newer than (or unknown to) this "
            f"installation's {target!r}; upgrade the server and import again"
        )


def _check_empty(session: Session) -> None:
    """No clinical data: the built-in protocols a server stores at start are allowed."""
    found = []
    for name in CLINICAL_TABLES:
        q = select(func.count()).select_from(_table(name))
        if name == "protocols":
            q = q.where(Protocol.builtin.is_(False))
        n = session.execute(q).scalar_one()
        if n:
            found.append(f"{n} {name}" if name != "protocols" else f"{n} own protocols")
    if found:
        raise PortableError(
            f"the target installation is not empty (it has {', '.join(found)}); import goes "
            "only into an installation without clinical data: use a new --data-dir (or an "
            "empty database); user accounts and the built-in protocols may exist"
        )


def _replace_builtins(session: Session, zf: zipfile.ZipFile, manifest: Manifest) -> list[Any]:
    """Delete the target's built-in protocols that the archive has a version of (same name
    and version); the archive's rows take their place. None of them has run: the target has
    no trials. Returns what was replaced."""
    wanted = {(row["name"], row["version"]) for row in _Reader(zf, manifest, "protocols")}
    replaced: list[Any] = []
    for p in session.execute(select(Protocol).where(Protocol.builtin.is_(True))).scalars():
        if (p.name, p.version) in wanted:
            replaced.append({"id": p.id, "name": p.name, "version": p.version})
            session.delete(p)
    session.flush()
    return replaced


def _check_members(zf: zipfile.ZipFile, manifest: Manifest, report: ProgressFn) -> None:
    """Every member is listed, no listed member is missing, and every checksum matches."""
    names = [n for n in zf.namelist() if not n.endswith("/")]  # directory entries hold nothing
    if len(names) != len(set(names)):
        dup = next(n for n in names if names.count(n) > 1)
        raise PortableError(f"archive member {dup!r} is in the archive twice")
    present = set(names) - {MANIFEST_NAME}
    listed = set(manifest.members)
    missing = sorted(listed - present)
    if missing:
        raise PortableError(f"archive member {missing[0]!r} is listed in the manifest but missing")
    extra = sorted(present - listed)
    if extra:
        raise PortableError(f"archive member {extra[0]!r} is not listed in the manifest")
    for name in TABLES:
        if manifest.counts.get(name, 0) and _member(name) not in listed:
            raise PortableError(f"archive member {_member(name)!r} is missing")
    total = sum(m.bytes for m in manifest.members.values())
    done = 0
    last_report = 0
    report(Progress("verifying", "archive", 0, total, "bytes"))
    for name in sorted(listed):
        want = manifest.members[name]
        sha = hashlib.sha256()
        size = 0
        try:
            with zf.open(name) as f:
                for chunk in _chunks(f):
                    sha.update(chunk)
                    size += len(chunk)
                    done += len(chunk)
                    if size > want.bytes:
                        break
                    if done - last_report >= _PROGRESS_BYTES:
                        last_report = done
                        report(Progress("verifying", "archive", done, total, "bytes"))
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise PortableError(f"archive member {name!r} is corrupted: {exc}") from None
        if size != want.bytes or sha.hexdigest() != want.sha256:
            raise PortableError(
                f"archive member {name!r} is corrupted: {size} bytes with SHA-256 "
                f"{sha.hexdigest()}, the manifest says {want.bytes} bytes with {want.sha256}"
            )
    report(Progress("verifying", "archive", done, total, "bytes"))


def _rows(zf: zipfile.ZipFile, manifest: Manifest, name: str) -> Iterator[tuple[int, Any]]:
    """(line number, decoded JSON) of each row of a table member."""
    member = _member(name)
    if member not in manifest.members:
        return
    with zf.open(member) as raw:
        text = io.TextIOWrapper(raw, encoding="utf-8", newline="\n")
        for lineno, line in enumerate(text, start=1):
            if not line.strip():
                continue
            try:
                yield lineno, json.loads(line)
            except json.JSONDecodeError as exc:
                raise PortableError(f"{member} line {lineno} is not valid JSON: {exc}") from None


def _convert(table: Table, member: str, lineno: int, name: str, value: Any) -> Any:
    """A JSON value as the column's Python value, checked against the column's type."""
    col = table.c[name]
    where = f"{member} line {lineno} column {name}"
    if value is None:
        if not col.nullable:
            raise PortableError(f"{where} is null; allowed: a value")
        return None
    kind = col.type
    try:
        if isinstance(kind, UTCDateTime):
            if not isinstance(value, str):
                raise TypeError
            parsed = dt.datetime.fromisoformat(value)
            if parsed.tzinfo is None:
                raise PortableError(f"{where} {value!r} has no time zone; allowed: UTC time")
            return parsed
        if isinstance(kind, sqltypes.Date):
            if not isinstance(value, str):
                raise TypeError
            return dt.date.fromisoformat(value)
        if isinstance(kind, sqltypes.Boolean):
            if not isinstance(value, bool):
                raise TypeError
            return value
        if isinstance(kind, sqltypes.Integer):
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError
            return value
        if isinstance(kind, sqltypes.Float):
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise TypeError
            return float(value)
        if isinstance(kind, sqltypes.String):
            if not isinstance(value, str):
                raise TypeError
            if kind.length is not None and len(value) > kind.length:
                raise PortableError(
                    f"{where} has {len(value)} characters; allowed: at most {kind.length}"
                )
            return value
        return value  # JSON
    except (TypeError, ValueError) as exc:
        if isinstance(exc, PortableError):
            raise
        shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
        raise PortableError(f"{where} {shown} is not a valid {kind}") from None


class _Reader:
    """Reads one table's rows from the archive, checked against its columns and types."""

    def __init__(self, zf: zipfile.ZipFile, manifest: Manifest, name: str) -> None:
        self.zf, self.manifest, self.name = zf, manifest, name
        self.table = _table(name)
        self.member = _member(name)
        columns = manifest.columns.get(name, _exported_columns(name))
        unknown = [c for c in columns if c not in self.table.c]
        if unknown:
            raise PortableError(
                f"the archive's table {name} has column {unknown[0]!r}, which this schema "
                "does not have; allowed: an archive of this or an older schema revision"
            )
        lacking = [
            c.name
            for c in self.table.columns
            if c.name not in columns
            and not c.nullable
            and c.default is None
            and c.server_default is None
            and c.name not in _NOT_EXPORTED.get(name, ())
        ]
        if lacking:
            raise PortableError(
                f"the archive's table {name} lacks column {lacking[0]!r}, which has no default"
            )
        self.columns = columns

    def __iter__(self) -> Iterator[dict[str, Any]]:
        keys = set(self.columns)
        for lineno, raw in _rows(self.zf, self.manifest, self.name):
            if not isinstance(raw, dict) or set(raw) != keys:
                got = sorted(raw) if isinstance(raw, dict) else type(raw).__name__
                raise PortableError(
                    f"{self.member} line {lineno} has columns {got}; the manifest lists "
                    f"{sorted(keys)}"
                )
            yield {c: _convert(self.table, self.member, lineno, c, raw[c]) for c in self.columns}


@dataclass
class _RecordingPlan:
    info: RecordingInfo
    dest: Path
    expected_sha256: str | None


def _destination(data_dir: Path, trial_id: str, rel: str) -> Path:
    p = PurePosixPath(rel)
    if not rel or p.is_absolute() or "\\" in rel or any(part == ".." for part in p.parts):
        raise PortableError(
            f"trial {trial_id} has recording_path {rel!r}; allowed: a relative path inside "
            "the data directory"
        )
    dest = data_dir.joinpath(*p.parts)
    root = data_dir.resolve()
    if not dest.resolve().is_relative_to(root):
        raise PortableError(
            f"trial {trial_id} has recording_path {rel!r}, which leads out of the data directory"
        )
    return dest


def _plan_recordings(
    zf: zipfile.ZipFile, manifest: Manifest, data_dir: Path
) -> dict[str, _RecordingPlan]:
    """Where each recording goes, checked before anything is changed."""
    trials: dict[str, tuple[str, str | None]] = {}
    for row in _Reader(zf, manifest, "trials"):
        trials[row["id"]] = (row.get("recording_path") or "", row.get("recording_sha256"))
    plans: dict[str, _RecordingPlan] = {}
    dests: set[Path] = set()
    for info in manifest.recordings:
        if info.member not in manifest.members or not info.member.startswith("recordings/"):
            raise PortableError(f"the manifest names recording member {info.member!r} wrongly")
        if info.trial_id not in trials:
            raise PortableError(
                f"the manifest has a recording of trial {info.trial_id}, which is not in "
                f"{_member('trials')}"
            )
        if info.trial_id in plans:
            raise PortableError(f"the manifest has two recordings of trial {info.trial_id}")
        rel, expected = trials[info.trial_id]
        if rel != info.recording_path:
            raise PortableError(
                f"trial {info.trial_id} has recording_path {rel!r} but the manifest says "
                f"{info.recording_path!r}"
            )
        dest = _destination(data_dir, info.trial_id, rel)
        if dest in dests:
            raise PortableError(f"two trials have the recording_path {rel!r}")
        if dest.exists():
            raise PortableError(
                f"{dest} exists already (recording of trial {info.trial_id}); import never "
                "overwrites a file: use a new --data-dir"
            )
        dests.add(dest)
        plans[info.trial_id] = _RecordingPlan(info=info, dest=dest, expected_sha256=expected)
    return plans


def import_archive(
    *,
    db: Database,
    key: bytes,
    data_dir: Path,
    archive: Path,
    progress: ProgressFn | None = None,
) -> ImportResult:
    """Load ``archive`` into the empty installation of ``db`` and ``data_dir``, all or nothing.

    ``key`` is this installation's audit key. Raises :class:`PortableError` (nothing changed)
    when the archive or the target does not qualify, or when anything fails on the way.
    """
    report = progress or _no_progress
    archive = Path(archive)
    try:
        zf = zipfile.ZipFile(archive)
    except FileNotFoundError:
        raise PortableError(f"archive {str(archive)!r} does not exist") from None
    except IsADirectoryError:
        raise PortableError(
            f"archive {str(archive)!r} is a directory; allowed: a zip file"
        ) from None
    except zipfile.BadZipFile:
        raise PortableError(
            f"{str(archive)!r} is not a zip archive (or it was cut short)"
        ) from None
    except OSError as exc:
        raise PortableError(f"archive {str(archive)!r} cannot be read: {exc.strerror}") from None
    with zf:
        manifest = read_manifest(zf)
        _check_revision(db, manifest.schema_revision)
        with db.reader() as session:
            _check_empty(session)
        _check_members(zf, manifest, report)
        plans = _plan_recordings(zf, manifest, data_dir)
        archive_sha = sha256_file(archive)
        copied: list[Path] = []
        try:
            with db.writer() as session:
                result = _load(session, zf, manifest, key, plans, copied, archive_sha, report)
                session.commit()
        except BaseException as exc:
            for path in copied:
                path.unlink(missing_ok=True)
            if isinstance(exc, SQLAlchemyError):
                orig = getattr(exc, "orig", None) or exc
                msg = str(orig).splitlines()[0] if str(orig) else type(orig).__name__
                if isinstance(exc, IntegrityError | DataError):
                    why = f"the archive's rows do not fit the database ({msg})"
                else:
                    why = f"the database failed ({msg}); stop the server, then import again"
                raise PortableError(f"the import failed and nothing was changed: {why}") from None
            if isinstance(exc, OSError):
                raise PortableError(f"the import failed and nothing was changed: {exc}") from None
            raise
    return result


def _load(
    session: Session,
    zf: zipfile.ZipFile,
    manifest: Manifest,
    key: bytes,
    plans: dict[str, _RecordingPlan],
    copied: list[Path],
    archive_sha: str,
    report: ProgressFn,
) -> ImportResult:
    _check_empty(session)  # again, under the write lock
    user_map, created, mapped = _load_users(session, zf, manifest, report)
    replaced = _replace_builtins(session, zf, manifest)
    counts: dict[str, int] = {"users": len(created) + len(mapped)}
    for name in TABLES[1:-1]:
        counts[name] = _load_table(session, zf, manifest, name, user_map, report)
    session.flush()
    _copy_recordings(zf, plans, copied, report)
    first_seq, n_audit = _load_audit(session, zf, manifest, key, user_map, archive_sha, report)
    counts["audit_log"] = n_audit
    for name, n in counts.items():
        if n != manifest.counts.get(name, 0):
            raise PortableError(
                f"{_member(name)} has {n} rows but the manifest says {manifest.counts.get(name, 0)}"
            )
    recording_bytes = sum(p.info.bytes for p in plans.values())
    audit.append(
        session=session,
        key=key,
        user=None,
        action="database.import",
        target_type="archive",
        target_id=archive_sha,
        after={
            "counts": counts,
            "recordings": len(plans),
            "recording_bytes": recording_bytes,
            "missing_recordings": len(manifest.missing_recordings),
            "users_created": created,
            "users_mapped": mapped,
            "builtin_protocols_replaced": replaced,
            "imported_audit_seq": [first_seq, first_seq + n_audit - 1] if n_audit else None,
            "source": {
                "created_at": manifest.created_at.isoformat(),
                "format_version": manifest.format_version,
                "schema_revision": manifest.schema_revision,
                "filter": manifest.filter.model_dump(),
                "audit_scope": manifest.audit.scope,
                "audit_head_seq": manifest.audit.source_head_seq,
                "audit_head_hash": manifest.audit.source_head_hash,
                "audit_chain_ok": manifest.audit.source_chain_ok,
            },
        },
    )
    return ImportResult(
        archive_sha256=archive_sha,
        counts=counts,
        recordings=len(plans),
        recording_bytes=recording_bytes,
        users_created=created,
        users_mapped=mapped,
        audit_rows_imported=n_audit,
    )


def _load_users(
    session: Session, zf: zipfile.ZipFile, manifest: Manifest, report: ProgressFn
) -> tuple[dict[str, str], list[str], list[str]]:
    """Insert the archive's accounts; map those whose name exists already."""
    total = manifest.counts.get("users", 0)
    existing = {u.username: u.id for u in session.execute(select(User)).scalars()}
    taken_ids = set(existing.values())
    user_map: dict[str, str] = {}
    created: list[str] = []
    mapped: list[str] = []
    batch: list[dict[str, Any]] = []
    reader = _Reader(zf, manifest, "users")
    for row in reader:
        try:
            Role.parse(row["role"])
        except ValueError as exc:
            raise PortableError(f"{reader.member}: user {row['username']!r}: {exc}") from None
        name = row["username"].strip().lower()
        if name in existing:
            user_map[row["id"]] = existing[name]
            mapped.append(name)
            continue
        if row["id"] in taken_ids:
            user_map[row["id"]] = row["id"] = new_id()
        row["username"] = name
        row["password_hash"] = IMPORTED_PASSWORD_HASH
        existing[name] = row["id"]
        taken_ids.add(row["id"])
        created.append(name)
        batch.append(row)
    if batch:
        session.execute(insert(_table("users")), batch)
    report(Progress("importing", "users", len(created) + len(mapped), total, "rows"))
    return user_map, created, mapped


def _load_table(
    session: Session,
    zf: zipfile.ZipFile,
    manifest: Manifest,
    name: str,
    user_map: dict[str, str],
    report: ProgressFn,
) -> int:
    table = _table(name)
    user_columns = USER_COLUMNS.get(name, ())
    total = manifest.counts.get(name, 0)
    batch: list[dict[str, Any]] = []
    n = 0
    for row in _Reader(zf, manifest, name):
        for c in user_columns:
            if row.get(c) in user_map:
                row[c] = user_map[row[c]]
        batch.append(row)
        n += 1
        if len(batch) >= _BATCH_ROWS:
            session.execute(insert(table), batch)
            batch.clear()
            report(Progress("importing", name, n, total, "rows"))
    if batch:
        session.execute(insert(table), batch)
    report(Progress("importing", name, n, total, "rows"))
    return n


def _copy_recordings(
    zf: zipfile.ZipFile,
    plans: dict[str, _RecordingPlan],
    copied: list[Path],
    report: ProgressFn,
) -> None:
    total = sum(p.info.bytes for p in plans.values())
    done = 0
    last_report = 0
    report(Progress("copying", "recordings", 0, total, "bytes"))
    for trial_id, plan in plans.items():
        plan.dest.parent.mkdir(parents=True, exist_ok=True)
        sha = hashlib.sha256()
        with zf.open(plan.info.member) as fin, open(plan.dest, "xb") as fout:
            copied.append(plan.dest)
            for chunk in _chunks(fin):
                fout.write(chunk)
                sha.update(chunk)
                done += len(chunk)
                if done - last_report >= _PROGRESS_BYTES:
                    last_report = done
                    report(Progress("copying", "recordings", done, total, "bytes"))
            fout.flush()
            os.fsync(fout.fileno())
        got = sha.hexdigest()
        if got != plan.info.sha256:
            raise PortableError(
                f"archive member {plan.info.member!r} changed while it was copied "
                f"(SHA-256 {got}); nothing was imported"
            )
        if plan.expected_sha256 is not None and got != plan.expected_sha256:
            raise PortableError(
                f"the recording of trial {trial_id} ({plan.info.member}) has SHA-256 {got} but "
                f"the trial says {plan.expected_sha256}; nothing was imported"
            )
    report(Progress("copying", "recordings", done, total, "bytes"))


def _load_audit(
    session: Session,
    zf: zipfile.ZipFile,
    manifest: Manifest,
    key: bytes,
    user_map: dict[str, str],
    archive_sha: str,
    report: ProgressFn,
) -> tuple[int, int]:
    """Append each archived audit row to this chain as ``audit.imported``; (first seq, n)."""
    total = manifest.counts.get("audit_log", 0)
    reason = f"imported from archive {archive_sha[:16]}"
    first_seq = 0
    n = 0
    for row in _Reader(zf, manifest, "audit_log"):
        target_id = row["target_id"]
        if row["target_type"] == "user" and target_id in user_map:
            target_id = user_map[target_id]
        entry = audit.append(
            session=session,
            key=key,
            user=None,
            action="audit.imported",
            target_type=row["target_type"],
            target_id=target_id,
            after={"source_" + k if k == "seq" else k: v for k, v in row.items()},
            reason=reason,
        )
        n += 1
        if n == 1:
            first_seq = entry.seq
        if n % _BATCH_ROWS == 0:
            session.expunge_all()  # keeps memory flat on a long trail; rows are flushed
            report(Progress("importing", "audit_log", n, total, "rows"))
    report(Progress("importing", "audit_log", n, total, "rows"))
    return first_seq, n
