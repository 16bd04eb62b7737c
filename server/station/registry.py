"""The station's row in the database, kept fresh by its running server (docs/stations.md).

:class:`StationRegistry` registers the station when the server starts (a new ``server_id``
for this start) and refreshes the row every :data:`REFRESH_PERIOD_S` on a thread of its own,
at a low priority of need: the refresh reads the monitor's snapshot (which never waits) and
writes one row, so neither the 1 kHz controller nor the monitor's 20 ms heartbeat ever waits
on it. A database error is logged (once per kind until it clears), never raised: the station
keeps running while the database is away, and shows offline to the others meanwhile. A clean
stop marks the row stopped.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable

from sqlalchemy.exc import SQLAlchemyError

from server.crud import stations as crud
from server.db.engine import Database
from server.db.models import utcnow

__all__ = ["REFRESH_PERIOD_S", "StationRegistry"]

logger = logging.getLogger(__name__)

#: How often the running server refreshes its station's row, s.
REFRESH_PERIOD_S = 1.0


class StationRegistry:
    """The station's row of one server process (see the module docstring)."""

    def __init__(
        self,
        db: Database,
        *,
        station: str,
        backend: str,
        report: Callable[[], crud.StationReport],
        server_id: str | None = None,
        period_s: float = REFRESH_PERIOD_S,
    ) -> None:
        self.db = db
        self.station = station
        self.backend = backend
        self.server_id = server_id or str(uuid.uuid4())
        self.report = report
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_error: str | None = None
        self.refreshes = 0  # successful refreshes (tests, diagnostics)

    def register(self) -> bool:
        """Write the station's row for this start; False (logged) if the database refused."""
        try:
            with self.db.writer() as s:
                before = crud.register(
                    session=s,
                    name=self.station,
                    server_id=self.server_id,
                    host=socket.gethostname(),
                    pid=os.getpid(),
                    backend=self.backend,
                )
                s.commit()
        except SQLAlchemyError as exc:
            logger.error("station %s could not be registered in the database: %s", self.station,
                         exc)  # fmt: skip
            return False
        if (
            before is not None
            and before.stopped_at is None
            and (utcnow() - before.last_seen_at).total_seconds() <= crud.FRESH_WITHIN_S
            and before.host != socket.gethostname()
        ):
            logger.error(
                "station %s was refreshed %s by server %s on host %s: two servers use one "
                "station name; give each station a name of its own (--station)",
                self.station, before.last_seen_at.isoformat(), before.server_id, before.host,
            )  # fmt: skip
        return True

    def refresh_once(self) -> bool:
        """One refresh of the row; False (logged) on a database error or a lost claim."""
        try:
            report = self.report()
            with self.db.writer() as s:
                mine = crud.refresh(
                    session=s,
                    name=self.station,
                    server_id=self.server_id,
                    report=report,
                    now=utcnow(),
                )
                s.commit()
        except Exception as exc:  # the database away, a report that failed: log, go on
            text = f"{type(exc).__name__}: {exc}"
            if text != self._last_error:
                logger.error("station %s's row was not refreshed: %s", self.station, text)
                self._last_error = text
            return False
        if not mine:
            text = "claimed by another server"
            if text != self._last_error:
                logger.error(
                    "station %s's row was registered by another server since this one "
                    "started; two servers use one station name (--station)",
                    self.station,
                )
                self._last_error = text
            return False
        if self._last_error is not None:
            logger.warning("station %s's row is refreshed again", self.station)
            self._last_error = None
        self.refreshes += 1
        return True

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.refresh_once()

    def start(self) -> None:
        """Start refreshing (idempotent)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="station-registry", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop refreshing and mark the row stopped (a failure is logged)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        try:
            with self.db.writer() as s:
                crud.mark_stopped(session=s, name=self.station, server_id=self.server_id)
                s.commit()
        except SQLAlchemyError as exc:
            logger.error("station %s's stop was not recorded: %s", self.station, exc)
