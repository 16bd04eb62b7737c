"""The portable database export and import: ``manifest`` (the archive's format, shared by both
directions), ``export`` (``export_archive``) and ``importer`` (``import_archive``)."""

from server.exports.portable.export import ExportResult, export_archive
from server.exports.portable.importer import IMPORTED_PASSWORD_HASH, ImportResult, import_archive
from server.exports.portable.manifest import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST_NAME,
    TABLES,
    Manifest,
    PortableError,
    Progress,
    ProgressFn,
    read_manifest,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "IMPORTED_PASSWORD_HASH",
    "MANIFEST_NAME",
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
