"""Portable import: :func:`import_archive` loads an archive made by ``limpact export`` into an
*empty* installation, all or nothing (``limpact import``; the format is in
:mod:`server.exports.portable.manifest`, the reasons in docs/export.md).

* **Import** goes into an installation without clinical data (no patients, sessions, fits,
  checklists, events or trials, no protocols but the built-in ones a server stores at start;
  user accounts and their audit rows may exist), and refuses otherwise. A target's built-in
  protocol with the name and version of one in the archive is replaced by the archive's row
  (it has never run), so that the imported trials point at what they ran. Before it changes
  anything it checks the manifest, the schema revision (an archive from a newer or unknown
  revision is refused; an older one is read, columns it lacks take their defaults), that the
  target is empty and every member's SHA-256. Then, in one transaction, it inserts every row,
  copies the recordings (each checked against its trial's ``recording_sha256`` while it is
  copied; an existing file is never overwritten: one with the archive's bytes exactly, left by
  an import that was killed, is kept), appends the audit rows and commits. Any failure rolls
  the transaction back and removes the files it copied.
* **Recordings for every station**: after that commit, every recording is stored in the
  database's chunks (:func:`server.trials.chunks.store_file`, from the file just copied, its
  SHA-256 checked again), so that every station of the installation reads it, not only the
  one whose data directory holds the file. This step is resumable rather than atomic: the
  chunks of each recording are marked complete only once all are in with the right checksum,
  and :func:`import_archive` run again with the same archive on an installation that holds its
  ``database.import`` row stores what is missing (from the local file, or else from the
  archive) instead of refusing the target as not empty; nothing is stored twice.
* **Users** come without their password hashes: an imported account keeps its id, name, role
  and state but can log in only after ``limpact user passwd NAME``. A name that exists already
  in the target (the target's own ``admin``) is not imported: every reference to the archived
  account is mapped to the target's account of that name.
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

import datetime as dt
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from alembic.script import ScriptDirectory
from sqlalchemy import Table, func, insert, select
from sqlalchemy import types as sqltypes
from sqlalchemy.exc import DataError, IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from server.core.roles import Role
from server.db.engine import Database
from server.db.migrate import alembic_config, current_revision
from server.db.models import AuditEntry, Protocol, Trial, User, UTCDateTime, new_id
from server.domain import audit
from server.exports.portable.manifest import (
    _BATCH_ROWS,
    _NOT_EXPORTED,
    _PROGRESS_BYTES,
    MANIFEST_NAME,
    TABLES,
    Manifest,
    PortableError,
    Progress,
    ProgressFn,
    RecordingInfo,
    _chunks,
    _exported_columns,
    _member,
    _no_progress,
    _table,
    read_manifest,
)
from server.trials.chunks import store_file, stored_state
from server.trials.recording import sha256_file

__all__ = [
    "IMPORTED_PASSWORD_HASH",
    "ImportResult",
    "import_archive",
]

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
    #: Recordings this run stored in the database's chunks (the others were there already).
    recordings_stored: int = 0
    #: The archive had been imported here before: this run only completed its recordings'
    #: copy in the database (``recordings_stored`` of them), nothing else changed.
    resumed: bool = False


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
    present: bool = False  # the file is there with the archive's bytes (a killed import's)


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


def _same_file(path: Path, info: RecordingInfo) -> bool:
    """``path`` is a file with exactly the archive's bytes of this recording."""
    return (
        path.is_file()
        and not path.is_symlink()
        and path.stat().st_size == info.bytes
        and sha256_file(path) == info.sha256
    )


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
        present = _same_file(dest, info)
        if dest.exists() and not present:
            raise PortableError(
                f"{dest} exists already (recording of trial {info.trial_id}); import never "
                "overwrites a file: use a new --data-dir"
            )
        dests.add(dest)
        plans[info.trial_id] = _RecordingPlan(
            info=info, dest=dest, expected_sha256=expected, present=present
        )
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
        archive_sha: str | None = None
        with db.reader() as session:
            try:
                _check_empty(session)
            except PortableError:
                archive_sha = sha256_file(archive)
                if not _imported_before(session, archive_sha):
                    raise
                resume = True
            else:
                resume = False
        _check_members(zf, manifest, report)
        if resume:
            assert archive_sha is not None
            return _resume(db, zf, manifest, data_dir, archive_sha, report)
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
        # Committed: now the database's copy of each recording, for every station.
        jobs = [(tid, p.info, p.expected_sha256) for tid, p in plans.items()]
        result.recordings_stored = _store_recordings(db, zf, data_dir, jobs, report)
    return result


def _imported_before(session: Session, archive_sha: str) -> bool:
    """This installation holds the ``database.import`` row of the archive with this SHA-256."""
    q = select(AuditEntry.seq).where(
        AuditEntry.action == "database.import",
        AuditEntry.target_type == "archive",
        AuditEntry.target_id == archive_sha,
    )
    return session.execute(q.limit(1)).first() is not None


def _resume(
    db: Database,
    zf: zipfile.ZipFile,
    manifest: Manifest,
    data_dir: Path,
    archive_sha: str,
    report: ProgressFn,
) -> ImportResult:
    """The archive was imported here before: store the recordings the database still lacks
    (an import interrupted after its commit, or repeated); nothing else is changed."""
    jobs: list[tuple[str, RecordingInfo, str | None]] = []
    with db.reader() as session:
        for info in manifest.recordings:
            trial = session.get(Trial, info.trial_id)
            if trial is None:
                continue  # deleted since it was imported: nothing to store
            expected = trial.recording_sha256
            if expected is not None and expected != info.sha256:
                raise PortableError(
                    f"the archive's recording of trial {info.trial_id} has SHA-256 "
                    f"{info.sha256} but the imported trial says {expected}; nothing was stored"
                )
            jobs.append((info.trial_id, info, expected))
    stored = _store_recordings(db, zf, data_dir, jobs, report)
    recording_bytes = sum(info.bytes for info in manifest.recordings)
    return ImportResult(
        archive_sha256=archive_sha,
        counts=dict(manifest.counts),
        recordings=len(manifest.recordings),
        recording_bytes=recording_bytes,
        recordings_stored=stored,
        resumed=True,
    )


def _store_recordings(
    db: Database,
    zf: zipfile.ZipFile,
    data_dir: Path,
    jobs: list[tuple[str, RecordingInfo, str | None]],
    report: ProgressFn,
) -> int:
    """Store each (trial id, archive recording, the trial's SHA-256) in the database's chunks
    unless it is complete there; returns how many were stored. The bytes come from the trial's
    file in ``data_dir`` when it has the archive's, else from the archive (through a
    temporary file beside the recordings, removed after)."""
    total = sum(info.bytes for _, info, _ in jobs)
    done = 0
    stored = 0
    report(Progress("storing", "recordings", 0, total, "bytes"))
    for trial_id, info, expected in jobs:
        with db.reader() as session:
            complete = stored_state(session, trial_id)[2]
        if not complete:
            _store_one(db, zf, data_dir, trial_id, info, expected)
            stored += 1
        done += info.bytes
        report(Progress("storing", "recordings", done, total, "bytes"))
    return stored


def _store_one(
    db: Database,
    zf: zipfile.ZipFile,
    data_dir: Path,
    trial_id: str,
    info: RecordingInfo,
    expected: str | None,
) -> None:
    again = (
        "the imported rows and files are in; run the same limpact import again to store the "
        "rest (it stores only what is missing)"
    )
    want = expected or info.sha256
    local = _destination(data_dir, trial_id, info.recording_path)
    temporary: Path | None = None
    try:
        if _same_file(local, info):
            source = local
        else:  # imported at another data directory: take the archive's bytes
            temporary = source = _extract(zf, data_dir, trial_id, info)
        try:
            complete = store_file(db, trial_id, source, want)
        except ValueError as exc:
            raise PortableError(
                f"the recording of trial {trial_id} is not stored in the database: {exc}; "
                "the imported rows and files are in (this station reads the file)"
            ) from None
        except SQLAlchemyError as exc:
            orig = getattr(exc, "orig", None) or exc
            msg = str(orig).splitlines()[0] if str(orig) else type(orig).__name__
            raise PortableError(
                f"the database failed while it stored the recording of trial {trial_id} "
                f"({msg}); {again}"
            ) from None
        if not complete:
            raise PortableError(
                f"the recording of trial {trial_id} could not be stored completely in the "
                f"database; {again}"
            )
    finally:
        if temporary is not None:
            temporary.unlink(missing_ok=True)


def _extract(zf: zipfile.ZipFile, data_dir: Path, trial_id: str, info: RecordingInfo) -> Path:
    """The archive's recording of ``trial_id`` as a temporary file, its SHA-256 checked."""
    data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = data_dir / f".import-{trial_id}-{os.getpid()}.arrows.part"
    sha = hashlib.sha256()
    try:
        with zf.open(info.member) as fin, open(path, "wb") as fout:
            for chunk in _chunks(fin):
                fout.write(chunk)
                sha.update(chunk)
        if sha.hexdigest() != info.sha256:
            raise PortableError(
                f"archive member {info.member!r} (recording of trial {trial_id}) has SHA-256 "
                f"{sha.hexdigest()}, the manifest says {info.sha256}; nothing of it was stored"
            )
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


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
        if plan.present:  # a killed import's copy, with the archive's bytes (checked)
            _check_recording(trial_id, plan, plan.info.sha256)
            done += plan.info.bytes
            continue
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
        _check_recording(trial_id, plan, got)
    report(Progress("copying", "recordings", done, total, "bytes"))


def _check_recording(trial_id: str, plan: _RecordingPlan, got: str) -> None:
    if plan.expected_sha256 is not None and got != plan.expected_sha256:
        raise PortableError(
            f"the recording of trial {trial_id} ({plan.info.member}) has SHA-256 {got} but "
            f"the trial says {plan.expected_sha256}; nothing was imported"
        )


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
            defer=False,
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
