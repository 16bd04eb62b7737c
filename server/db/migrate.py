"""Apply the Alembic migrations programmatically (the only way the schema changes).

``limpact serve`` and every CLI command that touches the data call :func:`upgrade` before they
use the database, so a new version of the server migrates an old database at start.
The migration scripts live in ``migrations/`` at the repository root (next to ``alembic.ini``).

Several servers of one installation may start at the same instant on one PostgreSQL database
(docs/installation.md). :func:`installation_lock` serializes their start-up work across
processes and hosts: a session-level PostgreSQL advisory lock (``pg_advisory_lock``) on the
fixed key :data:`INSTALLATION_LOCK_KEY`, held on a connection of its own while the caller
migrates and seeds on others. The second server waits, then finds the schema at head (alembic
does nothing) and the seeds stored. Without it two servers both created the schema's types and
one crashed (``pg_type_typname_nsp_index``). A server that dies holding the lock closes its
connection, which releases it. SQLite needs no lock: a data directory has one server
(server/services.py), and its writers queue on the database file's lock.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import text
from sqlalchemy.engine import Engine
from sqlalchemy.exc import OperationalError, SQLAlchemyError

__all__ = [
    "INSTALLATION_LOCK_KEY",
    "LOCK_WAIT_S",
    "MIGRATIONS_DIR",
    "InstallationLockTimeoutError",
    "alembic_config",
    "current_revision",
    "head_revision",
    "installation_lock",
    "upgrade",
]

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"
#: The advisory lock's key (a bigint): the bytes ``LIMPACT`` and 1, so that no other program
#: sharing the database is likely to pick it.
INSTALLATION_LOCK_KEY = int.from_bytes(b"LIMPACT\x01", "big")
#: How long a start waits for another start's migrations, s.
LOCK_WAIT_S = 300.0

logger = logging.getLogger(__name__)


class InstallationLockTimeoutError(RuntimeError):
    """Another process held the installation lock for longer than the wait allowed."""


@contextmanager
def installation_lock(engine: Engine, wait_s: float = LOCK_WAIT_S) -> Iterator[None]:
    """Hold the installation's start-up lock (PostgreSQL: an advisory lock; SQLite: nothing)
    for the ``with`` block; wait at most ``wait_s`` for it.

    Raises
    ------
    InstallationLockTimeoutError
        Another process held it for longer than ``wait_s`` (its pid in the message).
    """
    if engine.dialect.name != "postgresql":
        yield
        return
    with engine.connect() as conn:
        got = conn.execute(
            text("SELECT pg_try_advisory_lock(:k)"), {"k": INSTALLATION_LOCK_KEY}
        ).scalar_one()
        if not got:
            holder = conn.execute(
                text(
                    "SELECT pid FROM pg_locks WHERE locktype = 'advisory' AND granted "
                    "AND ((classid::bigint << 32) | objid::bigint) = :k LIMIT 1"
                ),
                {"k": INSTALLATION_LOCK_KEY},
            ).scalar_one_or_none()
            logger.info(
                "waiting for another server's start (database backend pid %s) to migrate", holder
            )
            conn.execute(text(f"SET LOCAL lock_timeout = {int(wait_s * 1000)}"))
            try:
                conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": INSTALLATION_LOCK_KEY})
            except OperationalError:
                raise InstallationLockTimeoutError(
                    f"another server (database backend pid {holder}) has held the "
                    f"installation's start-up lock for over {wait_s:g} s; is its migration "
                    "stuck? (SELECT * FROM pg_stat_activity WHERE pid = "
                    f"{holder})"
                ) from None
        conn.commit()  # the advisory lock is the session's: it outlives this transaction
        try:
            yield
        finally:
            # A lost connection released the lock with it.
            with suppress(SQLAlchemyError):
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": INSTALLATION_LOCK_KEY})
                conn.commit()


def alembic_config() -> Config:
    """An Alembic configuration pointing at ``migrations/``."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Migrate the database of ``engine`` to ``revision`` (default the newest). Callers that
    may run beside another server's start hold :func:`installation_lock` around it."""
    cfg = alembic_config()
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)


def head_revision() -> str | None:
    """The newest revision of the migration scripts."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (None for an empty database)."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()
