"""The portable archive's format: its manifest, its constants and what export and import share.

A portable export is an installation's database and recordings as one zip file.
:func:`~server.exports.portable.export.export_archive` writes the whole database, or only chosen
patients with everything that hangs off them, and
:func:`~server.exports.portable.importer.import_archive` loads such an archive into an *empty*
installation (``limpact export`` / ``limpact import``; docs/export.md has the user's side).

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

The rules of each direction are in their modules' docstrings (and docs/export.md).
"""

from __future__ import annotations

import datetime as dt
import json
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import IO, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import Table

from server.db.models import Base

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "TABLES",
    "Manifest",
    "PortableError",
    "Progress",
    "ProgressFn",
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
_NOT_EXPORTED = {"users": frozenset({"password_hash"})}
_BATCH_ROWS = 1000
_CHUNK_BYTES = 1 << 20
_PROGRESS_BYTES = 8 << 20
_HEX64 = r"^[0-9a-f]{64}$"


class PortableError(ValueError):
    """An export or import refused or failed; the message says why and what to do."""


@dataclass(frozen=True)
class Progress:
    """How far a long step is: ``action`` (exporting, verifying, importing, copying, storing:
    the recordings into the database's chunks) of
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


# -- helpers of both directions -----------------------------------------------------------------


def _table(name: str) -> Table:
    return Base.metadata.tables[name]


def _exported_columns(name: str) -> list[str]:
    skip = _NOT_EXPORTED.get(name, frozenset())
    return [c.name for c in _table(name).columns if c.name not in skip]


def _member(name: str) -> str:
    return f"tables/{name}.jsonl"


def _chunks(f: IO[bytes]) -> Iterator[bytes]:
    while chunk := f.read(_CHUNK_BYTES):
        yield chunk
