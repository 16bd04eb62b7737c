"""The audit chain's anchor: signed head hashes kept outside the database.

The chain (server/domain/audit.py) shows a changed, removed or inserted row, and removing the
newest rows is seen against ``audit_head``. But that head row is in the same database: whoever
can delete the newest rows can also set the head to the new last row (its hash is stored in the
row), and the shortened chain verifies. The anchor is a record of the head kept elsewhere: a
file of one JSON line per anchor::

    {"v":1,"seq":812,"hash":"<row_hash of seq 812>","at":"2026-12-18T11:20:43.123456+00:00",
     "why":"session.close","sig":"<HMAC-SHA256(anchor key, canonical JSON of the rest)>"}

Lines are only ever appended (``O_APPEND``, one ``write`` per line, ``fsync``), by the server at
its start and stop, after each session close and once a day (``audit_anchor_interval_s``).
:func:`verify_anchored` checks every anchor against the chain: an anchored seq beyond the
chain's end means the tail was cut (how many anchored rows are missing, the newest anchor's seq,
hash and time), an anchored row whose hash differs means the chain was rewritten with the key.
A line whose signature does not match was edited (or signed with another key) and is reported
as such; a missing file is a warning ("no anchor; a cut tail cannot be detected"), since a
database that was never served has none.

The key is derived from the server secret (label ``limpact audit anchor v1``, so an anchor line
is never a valid chain hash), or from ``LIMPACT_AUDIT_ANCHOR_KEY_FILE`` to keep it apart from
the data directory. What the anchor cannot see: a cut of rows written after the newest anchor,
and anyone who can also rewrite (or delete) the anchor file and holds its key. docs/server.md
("Audit trail") says where to keep the file so that neither is easy.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session

from server.domain.audit import AuditProblem, ProgressFn, VerifyReport, canonical_json, verify

__all__ = [
    "ANCHOR_VERSION",
    "Anchor",
    "AnchorFile",
    "AnchorWriter",
    "anchor_key",
    "read_anchors",
    "sign",
    "verify_anchored",
]

ANCHOR_VERSION = 1
_FIELDS = {"v": int, "seq": int, "hash": str, "at": str, "why": str, "sig": str}


def anchor_key(secret: str) -> bytes:
    """The anchor's HMAC key, derived from ``secret`` (the server secret or the key file)."""
    return hmac.new(secret.encode(), b"limpact audit anchor v1", hashlib.sha256).digest()


def sign(key: bytes, *, seq: int, head_hash: str, at: str, why: str) -> str:
    """The signature of one anchor line (hex)."""
    content = canonical_json(
        {"v": ANCHOR_VERSION, "seq": seq, "hash": head_hash, "at": at, "why": why}
    )
    return hmac.new(key, content.encode(), hashlib.sha256).hexdigest()


@dataclass(frozen=True)
class Anchor:
    """A head the chain once had: row ``seq`` had ``head_hash`` at ``at`` (UTC, ISO 8601).

    ``why`` says what wrote it (``server.start``, ``session.close``, ...), ``source`` where it
    was read (``<file> line N``, or an export's manifest)."""

    seq: int
    head_hash: str
    at: str
    why: str
    source: str

    def describe(self) -> str:
        """``seq 812 (hash 3fa2...) anchored 2026-... (session.close; <file> line 7)``."""
        return (
            f"seq {self.seq} (hash {self.head_hash}) anchored {self.at} ({self.why}; {self.source})"
        )


@dataclass
class AnchorFile:
    """What :func:`read_anchors` found: the anchors that verify and the lines that do not."""

    path: Path
    exists: bool
    anchors: list[Anchor] = field(default_factory=list)
    bad_lines: list[tuple[int, str]] = field(default_factory=list)  # (line number, why)


def _parse(raw: bytes, key: bytes, source: str) -> Anchor | str:
    """The anchor of one line, or why it is not one."""
    try:
        value: Any = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return "it is not a JSON object (edited, or a write cut short)"
    if not isinstance(value, dict) or set(value) != set(_FIELDS):
        return f"its fields are not {', '.join(_FIELDS)} (edited)"
    for name, kind in _FIELDS.items():
        if not isinstance(value[name], kind) or isinstance(value[name], bool):
            return f"its field {name!r} is not a{'n' if kind is int else ''} {kind.__name__}"
    if value["v"] != ANCHOR_VERSION:
        return f"its version {value['v']} is unknown; allowed: {ANCHOR_VERSION}"
    want = sign(key, seq=value["seq"], head_hash=value["hash"], at=value["at"], why=value["why"])
    if not hmac.compare_digest(want, value["sig"]):
        return "its signature does not match (the line was edited, or signed with another key)"
    return Anchor(value["seq"], value["hash"], value["at"], value["why"], source)


def read_anchors(path: Path, key: bytes) -> AnchorFile:
    """Every line of the anchor file ``path``, checked against ``key``.

    Raises
    ------
    OSError
        The file exists but cannot be read.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return AnchorFile(Path(path), exists=False)
    result = AnchorFile(Path(path), exists=True)
    for number, raw in enumerate(data.splitlines(), start=1):
        if not raw.strip():
            continue
        parsed = _parse(raw, key, f"{path} line {number}")
        if isinstance(parsed, Anchor):
            result.anchors.append(parsed)
        else:
            result.bad_lines.append((number, parsed))
    return result


class AnchorWriter:
    """Appends signed anchor lines to one file (thread-safe; other processes may append too:
    each line is one ``write`` on an ``O_APPEND`` descriptor)."""

    def __init__(self, path: Path, key: bytes) -> None:
        self.path = Path(path)
        self.key = key
        self._lock = threading.Lock()

    def write(self, *, seq: int, head_hash: str, why: str, at: dt.datetime | None = None) -> Anchor:
        """Append the anchor of head ``seq``/``head_hash`` and flush it to disk.

        The file is created (mode 0600) if it is missing, never its directory: a configured
        path on a disk that is not mounted fails instead of writing beside the mount point.

        Raises
        ------
        OSError
            The line could not be written (the caller logs it; the chain is not affected).
        """
        when = (at or dt.datetime.now(dt.UTC)).astimezone(dt.UTC).isoformat(timespec="microseconds")
        record = {
            "v": ANCHOR_VERSION,
            "seq": seq,
            "hash": head_hash,
            "at": when,
            "why": why,
            "sig": sign(self.key, seq=seq, head_hash=head_hash, at=when, why=why),
        }
        line = (canonical_json(record) + "\n").encode()
        with self._lock:
            created = not self.path.exists()
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o600)
            try:
                if os.write(fd, line) != len(line):
                    raise OSError(f"short write to {self.path}")
                os.fsync(fd)
            finally:
                os.close(fd)
            if created:  # the new directory entry must survive a power loss too
                dfd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(dfd)
                finally:
                    os.close(dfd)
        return Anchor(seq, head_hash, when, why, f"{self.path} (just written)")


def verify_anchored(
    *,
    session: Session,
    key: bytes,
    anchor_path: Path,
    anchor_key: bytes,
    extra: list[Anchor] | None = None,
    since_anchor: bool = False,
    progress: ProgressFn | None = None,
) -> VerifyReport:
    """:func:`server.domain.audit.verify` against the anchors of ``anchor_path`` and ``extra``
    (heads named by export manifests), with the anchor file's own problems.

    A line that does not verify is a problem (kind ``anchor``); a missing or empty file is a
    warning, as is a file that cannot be read. ``since_anchor`` starts the walk at the newest
    anchor of the file whose signature holds (the rows before it were verified when it was
    written and are not read again: a verify of the newest day reads the newest day); without
    one the whole chain is walked, with a warning. ``progress``: see
    :func:`server.domain.audit.verify`.
    """
    try:
        found = read_anchors(anchor_path, anchor_key)
    except OSError as exc:
        found = AnchorFile(Path(anchor_path), exists=False)
        unreadable: str | None = f"{anchor_path} cannot be read: {exc.strerror or exc}"
    else:
        unreadable = None
    start = max(found.anchors, key=lambda a: (a.seq, a.at)) if found.anchors else None
    report = verify(
        session=session,
        key=key,
        anchors=[*found.anchors, *(extra or [])],
        start=start if since_anchor else None,
        progress=progress,
    )
    if since_anchor and start is None:
        report.warnings.append("no valid anchor to start from: the whole chain was verified")
    for number, why in found.bad_lines:
        report.problems.append(
            AuditProblem(0, "anchor", f"line {number} of the anchor {anchor_path}: {why}")
        )
    if unreadable is not None:
        report.warnings.append(f"no anchor; a cut tail cannot be detected ({unreadable})")
    elif not found.exists:
        report.warnings.append(
            f"no anchor; a cut tail cannot be detected ({anchor_path} does not exist: a server "
            "writes it at its start; if one ran with this anchor path, the file was removed)"
        )
    elif not found.anchors and not found.bad_lines:
        report.warnings.append(f"no anchor; a cut tail cannot be detected ({anchor_path} is empty)")
    return report
