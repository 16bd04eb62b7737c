"""The installation's key: one key for every station on one database, checked at every start.

The secret that keys session tokens and the audit chain (server/core/config.py,
``Settings.secret``) belongs to the installation, not to a data directory: a token made at one
station must be accepted at another, and every station must verify the audit rows the others
wrote. The database therefore stores the key's **fingerprint** in its one ``installation`` row:
``HMAC-SHA256(key, "limpact installation key fingerprint")`` as hex (never the key; without the
key nobody can work the fingerprint out, and it says nothing about the key), shown as its first
16 hex digits.

:func:`open_installation` runs at the start of every server and of every command that opens the
database, under the installation's start-up lock (server/db/migrate.py): it migrates the
database, then

* on an empty database (no ``installation`` row, no audit row) it records this key's
  fingerprint; if there is no key yet, it makes one only where that cannot split the
  installation: the data directory's own SQLite database, or ``limpact serve`` (``create_key``)
  on an empty shared database;
* on a database of an earlier version (audit rows, no ``installation`` row) it records the
  fingerprint once the key is seen to sign the newest audit rows;
* else it refuses a key whose fingerprint differs, or a missing key, in one line that says what
  to share (:class:`InstallationRefusedError`). A command never invents a key for a database
  that has one: it would write audit rows no other station verifies.

Then it runs the caller's seeding (built-in protocols) in the same transaction, still under the
lock, so that servers starting at the same instant store each seed once.
"""

from __future__ import annotations

import hashlib
import hmac
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.core.config import Settings
from server.db.engine import Database
from server.db.migrate import installation_lock, upgrade
from server.db.models import AuditEntry, Installation
from server.domain.audit import audit_key, row_hash

__all__ = [
    "FINGERPRINT_LABEL",
    "SHOWN_DIGITS",
    "InstallationKey",
    "InstallationRefusedError",
    "check_installation",
    "key_fingerprint",
    "open_installation",
]

#: What the fingerprint is the HMAC of, under the key.
FINGERPRINT_LABEL = b"limpact installation key fingerprint"
#: Hex digits of the fingerprint shown in messages.
SHOWN_DIGITS = 16
#: How many of the newest audit rows a key must sign one of to be recorded for an existing
#: database (one changed row must not make the right key look wrong).
_SIGNED_ROWS_LOOKED_AT = 20
_DOC = "see docs/installation.md"
_SHARE = "give every station the same key (LIMPACT_SECRET_KEY or the same secret_key file)"

What = Literal["server", "command"]


class InstallationRefusedError(RuntimeError):
    """This process's key is not the installation's (or it has none): it must not start."""


@dataclass(frozen=True)
class InstallationKey:
    """The key a process runs with, checked against the database.

    Attributes
    ----------
    secret : the key
    source : where it came from (``LIMPACT_SECRET_KEY`` or the key file's path)
    fingerprint : its full fingerprint (64 hex digits)
    created_key : this start made the key file
    recorded : this start recorded the fingerprint (the installation's first start)
    """

    secret: str
    source: str
    fingerprint: str
    created_key: bool
    recorded: bool

    @property
    def shown(self) -> str:
        """The fingerprint as messages show it."""
        return self.fingerprint[:SHOWN_DIGITS]


def key_fingerprint(secret: str) -> str:
    """The fingerprint of ``secret`` (64 hex digits; messages show the first 16)."""
    return hmac.new(secret.encode(), FINGERPRINT_LABEL, hashlib.sha256).hexdigest()


def _signs_the_audit_trail(session: Session, secret: str) -> bool:
    """Whether ``secret`` keyed one of the newest audit rows."""
    key = audit_key(secret)
    rows = session.execute(
        select(AuditEntry).order_by(AuditEntry.seq.desc()).limit(_SIGNED_ROWS_LOOKED_AT)
    ).scalars()
    return any(hmac.compare_digest(row_hash(key, e), e.row_hash) for e in rows)


def _missing(settings: Settings, recorded: Installation | None, has_audit: bool, what: What) -> str:
    where = f"LIMPACT_SECRET_KEY is not set and {settings.secret_file} does not exist"
    if recorded is not None:
        return (
            f"this {what} has no installation key ({where}); the database was created with "
            f"the key of fingerprint {recorded.key_fingerprint[:SHOWN_DIGITS]}: {_SHARE}; {_DOC}"
        )
    if has_audit:
        return (
            f"this {what} has no installation key ({where}) and the database has audit rows "
            "but no key fingerprint (made by an earlier version): give it the key the database "
            f"was made with; {_DOC}"
        )
    return (
        f"this {what} has no installation key ({where}) and only the first limpact serve of an "
        "installation makes one for a shared database: set LIMPACT_SECRET_KEY to the "
        f"installation's key, or start that server first; {_DOC}"
    )


def check_installation(
    *, session: Session, settings: Settings, create_key: bool = False, what: What = "command"
) -> InstallationKey:
    """Check this process's key against the database's (see the module docstring); record it
    on the installation's first start. The caller holds the installation lock and commits.

    Raises
    ------
    InstallationRefusedError
        The key differs from the installation's, is missing, or does not sign the audit rows
        of a database without a fingerprint.
    server.core.config.InsecureSecretError
        The key is insecure (a placeholder, too short, a file readable by others).
    """
    recorded = session.get(Installation, 1)
    has_audit = (
        recorded is None and session.execute(select(AuditEntry.seq).limit(1)).first() is not None
    )
    created = False
    if not settings.secret_exists():
        empty = recorded is None and not has_audit
        if not (empty and (settings.own_database or create_key)):
            raise InstallationRefusedError(_missing(settings, recorded, has_audit, what))
        created = True
    secret = settings.secret(create=created)
    fingerprint = key_fingerprint(secret)
    source = settings.secret_source()
    if recorded is None:
        if has_audit and not _signs_the_audit_trail(session, secret):
            raise InstallationRefusedError(
                f"this {what}'s installation key (fingerprint {fingerprint[:SHOWN_DIGITS]}, "
                f"from {source}) did not sign this database's audit trail (none of its newest "
                f"{_SIGNED_ROWS_LOOKED_AT} rows): give it the key the database was made with; "
                f"{_DOC}"
            )
        by = f"{what} on {socket.gethostname()}"
        if what == "server":
            by += f", station {settings.station}"
        session.add(Installation(id=1, key_fingerprint=fingerprint, created_by=by[:200]))
        session.flush()
    elif not hmac.compare_digest(recorded.key_fingerprint, fingerprint):
        raise InstallationRefusedError(
            f"this {what}'s installation key (fingerprint {fingerprint[:SHOWN_DIGITS]}, from "
            f"{source}) is not the one the database was created with (fingerprint "
            f"{recorded.key_fingerprint[:SHOWN_DIGITS]}): {_SHARE}; {_DOC}"
        )
    return InstallationKey(
        secret=secret,
        source=source,
        fingerprint=fingerprint,
        created_key=created,
        recorded=recorded is None,
    )


def open_installation(
    db: Database,
    settings: Settings,
    *,
    create_key: bool = False,
    what: What = "command",
    seed: Callable[[Session, bytes], object] | None = None,
) -> InstallationKey:
    """Under the installation lock: migrate, :func:`check_installation`, then ``seed(session,
    audit key)`` in the same transaction; commit. Raises what :func:`check_installation` does."""
    with installation_lock(db.engine):
        upgrade(db.engine)
        with db.writer() as session:
            installation = check_installation(
                session=session, settings=settings, create_key=create_key, what=what
            )
            if seed is not None:
                seed(session, audit_key(installation.secret))
            session.commit()
    return installation
