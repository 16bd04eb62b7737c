"""Portable export: :func:`export_archive` writes the database, or chosen patients, and their
recordings to one zip file (``limpact export``; the format is in
:mod:`server.exports.portable.manifest`, the reasons in docs/export.md).

* **Export** reads one consistent snapshot (a read transaction; REPEATABLE READ on PostgreSQL).
  A patient filter takes those patients, their sessions and the sessions' fits, checklists with
  their steps, events and trials, the protocols those trials ran, the users any of these rows
  name, and the audit rows whose target is one of the exported objects. A recording whose bytes
  do not match its trial's ``recording_sha256`` stops the export (such an archive could not be
  imported). A recording not in this data directory (or not intact there) is taken from the
  database's chunks (:mod:`server.trials.chunks`, each checked: a bad one stops the export,
  naming the trial and the chunk); one complete in neither, or of a trial still running, is
  listed in the manifest's ``missing_recordings`` (the archive is then incomplete, and
  ``limpact export`` says so). The archive is
  written next to its final name and renamed when complete, mode 0600; the export is audited
  (``database.export``) with the counts and the archive's SHA-256.
* **Users** travel without their password hashes (an archive is a file that travels; a hash in
  it could be attacked offline). An imported account keeps its id, name, role and state but can
  log in only after ``limpact user passwd NAME``. A name that exists already in the target (the
  target's own ``admin``) is not imported: every reference to the archived account is mapped to
  the target's account of that name.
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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any

from sqlalchemy import CompoundSelect, Select, func, select, union
from sqlalchemy.orm import Session

from server.db.engine import Database
from server.db.migrate import current_revision
from server.db.models import (
    AuditEntry,
    Checklist,
    ChecklistStep,
    ClinicalSession,
    Fit,
    Patient,
    Protocol,
    SessionEvent,
    Trial,
    User,
    utcnow,
)
from server.domain import audit
from server.exports.portable.manifest import (
    _BATCH_ROWS,
    _PROGRESS_BYTES,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_NAME,
    TABLES,
    AuditInfo,
    FilterInfo,
    Manifest,
    MemberInfo,
    MissingRecording,
    PortableError,
    Progress,
    ProgressFn,
    RecordingInfo,
    UsersInfo,
    _chunks,
    _exported_columns,
    _member,
    _no_progress,
    _table,
)
from server.trials.chunks import RecordingCorruptError, RecordingUnavailableError, read_stored
from server.trials.recording import sha256_file

__all__ = [
    "ExportResult",
    "export_archive",
]

_SAFE_SUFFIX = re.compile(r"^\.[A-Za-z0-9]{1,12}$")


def _json_default(value: Any) -> Any:
    if isinstance(value, dt.datetime | dt.date):
        return value.isoformat()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _json_line(row: dict[str, Any]) -> bytes:
    text = json.dumps(row, ensure_ascii=False, separators=(",", ":"), default=_json_default)
    return (text + "\n").encode()


def _zipinfo(name: str, when: dt.datetime, compress: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=when.timetuple()[:6])
    info.compress_type = compress
    info.external_attr = 0o600 << 16
    return info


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
        recordings, missing = _write_recordings(zf, data_dir, trials, created, report, session)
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
    session: Session,
) -> tuple[list[RecordingInfo], list[MissingRecording]]:
    present: list[tuple[str, str, str | None, Path | bytes, int]] = []
    missing: list[MissingRecording] = []
    for trial_id, rel, expected in trials:
        if not rel:
            continue  # the trial was refused before it recorded anything
        src = data_dir / rel
        if src.is_file() and (expected is None or sha256_file(src) == expected):
            present.append((trial_id, rel, expected, src, src.stat().st_size))
            continue
        try:  # not here (another station recorded it, or this disk lost it): the database's
            blob = read_stored(session, trial_id, expected_sha256=expected)
        except RecordingCorruptError as exc:
            raise PortableError(str(exc)) from None
        except RecordingUnavailableError:
            if src.is_file():  # not intact, and no good copy elsewhere: the check below says so
                present.append((trial_id, rel, expected, src, src.stat().st_size))
            else:
                missing.append(MissingRecording(trial_id=trial_id, recording_path=rel))
            continue
        present.append((trial_id, rel, expected, blob, len(blob)))
    total = sum(p[4] for p in present)
    done = 0
    last_report = 0
    out: list[RecordingInfo] = []
    report(Progress("exporting", "recordings", 0, total, "bytes"))
    for trial_id, rel, expected, source, _size in present:
        member = _recording_member(trial_id, rel)
        # Recordings are zstd-compressed already: stored, not deflated again.
        info = _zipinfo(member, created, zipfile.ZIP_STORED)
        opened: IO[bytes] = (
            io.BytesIO(source) if isinstance(source, bytes) else open(source, "rb")  # noqa: SIM115
        )
        with opened as fin, zf.open(info, "w", force_zip64=True) as f:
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
