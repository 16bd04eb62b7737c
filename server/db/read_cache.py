"""Results of light reads, kept while the SQLite database has not changed.

The dashboard and protocol scripts poll the same few objects over and over (a session, its
events and fit, the first page of patients). Between two commits the answer to such a read
cannot change, so building it again (queries, ORM rows, the response model) is wasted work: on
this machine that work is most of a light read's ~1-4 ms of CPU, and under 200 requests/s it
decides whether the server keeps up when the VM runs slow.

:class:`DataVersion` asks SQLite whether anything was committed: ``PRAGMA data_version`` on a
connection of its own, which never writes, changes whenever *any other* connection commits to
the file, in this process or another one (a ``limpact user`` command, a second server). One
check costs ~10 us.

:class:`ReadCache` keeps results for one data version. Every lookup reads the version first;
when it moved, every result is dropped. A result is computed after that check, so it is at
least as new as the version it is filed under (a commit in between only makes it newer, and the
next lookup sees the new version and drops it). A result is never served after a commit.

PostgreSQL has no such counter that costs nothing to read, and its reads run on worker threads
anyway (server/api/routing.py): no cache there. In-memory SQLite has no file that a second
connection could watch: no cache either.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

from sqlalchemy.engine import Engine

__all__ = ["DEFAULT_ROWS", "DataVersion", "ReadCache", "data_version_of", "weight_of"]

# Rows kept in all (a page weighs its rows, anything else one): with the largest rows the API
# serves (audit entries with their before and after values, ~1-3 kB each) some 5-15 MB.
DEFAULT_ROWS = 5000


class DataVersion:
    """``PRAGMA data_version`` of a SQLite file, on a connection that only ever asks that."""

    def __init__(self, engine: Engine) -> None:
        dialect = engine.dialect
        cargs, cparams = dialect.create_connect_args(engine.url)
        cparams = {**cparams, "check_same_thread": False, "isolation_level": None}
        self._conn: Any = dialect.loaded_dbapi.connect(*cargs, **cparams)
        self._lock = threading.Lock()

    def __call__(self) -> int:
        """The version: a different number after any other connection committed."""
        with self._lock:
            return int(self._conn.execute("PRAGMA data_version").fetchone()[0])

    def close(self) -> None:
        """Close the watching connection."""
        with self._lock:
            self._conn.close()


def data_version_of(engine: Engine) -> DataVersion | None:
    """A :class:`DataVersion` for a SQLite file engine; None for PostgreSQL or ``:memory:``."""
    if engine.dialect.name != "sqlite":
        return None
    database = engine.url.database or ""
    if database in ("", ":memory:") or "mode=memory" in database:
        return None
    return DataVersion(engine)


def weight_of(value: Any) -> int:
    """What a result counts against the cache's rows: a page (a ``data`` list) 1 + its rows,
    anything else 1."""
    data = getattr(value, "data", None)
    return 1 + len(data) if isinstance(data, list) else 1


class ReadCache:
    """Results of reads, keyed by what the read was asked, valid for one data version.

    Parameters
    ----------
    version : the database's data version (a :class:`DataVersion`)
    max_rows : rows kept at most (:func:`weight_of`; least recently used dropped first); 0 keeps
        nothing
    """

    def __init__(self, version: Callable[[], int], max_rows: int = DEFAULT_ROWS) -> None:
        if max_rows < 0:
            raise ValueError(f"max_rows {max_rows} is negative; allowed: 0 or more")
        self._version = version
        self._max = max_rows
        self._entries: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._rows = 0
        self._at: int | None = None
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def rows(self) -> int:
        """Rows kept now (:func:`weight_of` of every result)."""
        return self._rows

    def get_or_compute(
        self,
        key: Hashable,
        compute: Callable[[], Any],
        *,
        key_after: Callable[[], Hashable] | None = None,
    ) -> Any:
        """The result filed under ``key`` for the current data version, else ``compute()``,
        kept for later unless the version moved meanwhile, or ``key_after()`` (the key made
        again once the result is built, when the key holds more than the arguments) differs
        from ``key``. An exception is not kept."""
        version = self._version()
        with self._lock:
            if version != self._at:
                self._clear()
                self._at = version
            found = self._entries.get(key)
            if found is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return found[0]
            self.misses += 1
        value = compute()
        if key_after is not None and key_after() != key:
            return value
        weight = weight_of(value)
        with self._lock:
            if self._at == version and weight <= self._max and key not in self._entries:
                self._entries[key] = (value, weight)
                self._rows += weight
                while self._rows > self._max:
                    _, (_, dropped) = self._entries.popitem(last=False)
                    self._rows -= dropped
        return value

    def clear(self) -> None:
        """Drop every result."""
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        self._entries.clear()
        self._rows = 0
