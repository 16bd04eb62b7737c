"""Database engines and sessions for SQLite (embedded default) and PostgreSQL (psycopg 3).

SQLite is opened in WAL mode with ``synchronous=FULL`` (the clinical record: an acknowledged
commit survives a power loss; measured here ~1.6-2.3 k commits/s, far above what the API
writes), foreign keys on and a busy timeout. Readers never wait in WAL mode. A session that
writes begins with ``BEGIN IMMEDIATE``: it takes SQLite's write lock at its start, so two
writers never both read the same audit-chain head (a deferred transaction that read before
another writer committed could not write at all). pysqlite's own transaction handling is off
(``isolation_level=None``) and the engine's ``begin`` event issues the ``BEGIN`` itself, as the
SQLAlchemy documentation recommends for SQLite.

PostgreSQL needs nothing of that: readers do not block, and the audit append locks the head row
at the commit (``UPDATE audit_head ... RETURNING``; server/domain/audit.py).

The pool keeps as many connections as requests can query at once (the worker-thread pool's 40
threads; a request holds its connection until its response is sent). A smaller pool closed
and reopened a connection for about every second request once more than its size were in
flight (measured: 157 connects in 320 requests at 32 at once, with a pool of 10), and opening a
SQLite connection with its pragmas costs more than the read it serves: the queue then grew on
itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.orm import Session, sessionmaker

from server.db.read_cache import DEFAULT_ROWS, DataVersion, ReadCache, data_version_of

__all__ = [
    "POOL_OVERFLOW",
    "POOL_SIZE",
    "READS_NEVER_WAIT",
    "READ_CACHE",
    "Database",
    "make_engine",
]

_SQLITE_BUSY_TIMEOUT_MS = 10_000
POOL_SIZE = 40  # connections kept open: the worker threads that can query at once
POOL_OVERFLOW = 20  # opened beyond that under a burst, closed when returned
# Session.info key, True on a reader session whose queries never wait: SQLite in WAL mode, where
# a reader neither takes nor waits for a lock and the file is local. Not PostgreSQL: its reads
# go over a socket, to a server that may be slow or far.
READS_NEVER_WAIT = "limpact.reads_never_wait"
# Session.info key of a reader session: the database's ReadCache (server/db/read_cache.py), on a
# SQLite file only.
READ_CACHE = "limpact.read_cache"


def make_engine(url: str) -> Engine:
    """Create the engine for ``url`` with the pragmas and pool described in the module doc."""
    if url.startswith("sqlite"):
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": _SQLITE_BUSY_TIMEOUT_MS / 1e3},
            pool_size=POOL_SIZE,
            max_overflow=POOL_OVERFLOW,
        )

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn: Any, _record: Any) -> None:
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA busy_timeout={_SQLITE_BUSY_TIMEOUT_MS}")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Connection) -> None:
            immediate = conn.get_execution_options().get("sqlite_immediate", False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    return create_engine(url, pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW, pool_pre_ping=True)


@dataclass
class Database:
    """An engine with a session factory for reading and one for writing."""

    engine: Engine
    reader: sessionmaker[Session]
    writer: sessionmaker[Session]
    read_cache: ReadCache | None = None
    _version: DataVersion | None = field(default=None, repr=False)

    @classmethod
    def open(cls, url: str, *, read_cache_rows: int = DEFAULT_ROWS) -> Database:
        """Open the database at ``url`` (the schema must already be migrated).

        ``read_cache_rows``: rows of light reads' results kept (:class:`ReadCache`; a SQLite
        file only; 0: no cache)."""
        engine = make_engine(url)
        write_bind = engine.execution_options(sqlite_immediate=True)
        never_wait = engine.dialect.name == "sqlite"
        version = data_version_of(engine) if read_cache_rows > 0 else None
        cache = ReadCache(version, read_cache_rows) if version is not None else None
        info: dict[str, Any] = {READS_NEVER_WAIT: never_wait}
        if cache is not None:
            info[READ_CACHE] = cache
        return cls(
            engine=engine,
            reader=sessionmaker(bind=engine, expire_on_commit=False, info=info),
            writer=sessionmaker(bind=write_bind, expire_on_commit=False),
            read_cache=cache,
            _version=version,
        )

    @property
    def dialect(self) -> str:
        """``sqlite`` or ``postgresql``."""
        return self.engine.dialect.name

    def close(self) -> None:
        """Close every pooled connection (and the data-version watcher)."""
        if self._version is not None:
            self._version.close()
        self.engine.dispose()
