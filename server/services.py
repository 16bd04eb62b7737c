"""The objects one server process shares between requests, and how they are built: the
database (migrated, the built-in protocols stored, unfinished trials of a dead server closed),
hashing, keys, the rate limit, the token cache, the controller's station monitor and
supervisor, and the trial manager."""

from __future__ import annotations

import fcntl
import logging
import os
import shlex
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from controller.rt.link import LinkClient, LinkError
from server.core.config import Settings
from server.core.ratelimit import LoginThrottle, ThrottlePolicy
from server.core.security import Passwords, TokenKeys
from server.crud.auth import recent_login_events
from server.crud.protocols import seed_builtins
from server.db.engine import Database
from server.db.migrate import upgrade
from server.db.models import AuditHead, ClinicalSession, SessionEvent, utcnow
from server.domain import audit
from server.domain.anchor import Anchor, AnchorWriter, anchor_key
from server.domain.audit import audit_key
from server.station.monitor import StationMonitor, take_station_lock
from server.station.supervisor import ControllerSupervisor
from server.trials.dryruns import DryRunCache, DryRunner
from server.trials.manager import TrialManager, recover

__all__ = [
    "AppServices",
    "AuthCache",
    "ServerLockError",
    "build_services",
    "default_controller_command",
]

logger = logging.getLogger(__name__)


class AuthCache:
    """Token lookups of the last ``ttl_s`` seconds, so that most requests skip the database.

    The server clears it whenever it ends a session, changes a password or a user; a change
    made by another process (``limpact user passwd``) is seen within ``ttl_s``.
    """

    def __init__(self, ttl_s: float = 2.0, max_entries: int = 10_000) -> None:
        self._ttl_s = ttl_s
        self._max = max_entries
        self._entries: dict[str, tuple[float, Any]] = {}
        self._touched: dict[str, float] = {}  # login id -> when its idle clock was last advanced
        self._lock = threading.Lock()

    def get(self, key: str) -> Any:
        """The cached value, or None if absent or older than the TTL."""
        entry = self._entries.get(key)
        if entry is None or entry[0] < time.monotonic():
            return None
        return entry[1]

    def put(self, key: str, value: Any) -> None:
        """Cache ``value`` for the TTL."""
        with self._lock:
            if len(self._entries) >= self._max:
                self._entries.clear()
            self._entries[key] = (time.monotonic() + self._ttl_s, value)

    def claim_touch(self, auth_id: str, every_s: float) -> bool:
        """Whether this request should advance ``auth_id``'s idle clock: True at most once per
        ``every_s`` per login. A cached login keeps its old ``last_seen_at`` until the entry
        expires, so without the claim every request of that window (hundreds under load) would
        queue its own write."""
        now = time.monotonic()
        with self._lock:
            last = self._touched.get(auth_id)
            if last is not None and now - last < every_s:
                return False
            if len(self._touched) >= self._max:
                self._touched.clear()
            self._touched[auth_id] = now
            return True

    def clear(self) -> None:
        """Forget everything (after a logout, a password or user change)."""
        with self._lock:
            self._entries.clear()
            self._touched.clear()


@dataclass
class AppServices:
    """Settings, database, hashing, keys, rate limit, and the controller's monitor/supervisor."""

    settings: Settings
    db: Database
    passwords: Passwords
    keys: TokenKeys
    audit_key: bytes
    anchor: AnchorWriter  # the audit chain's anchor file (server/domain/anchor.py)
    limiter: LoginThrottle
    monitor: StationMonitor | None = None
    supervisor: ControllerSupervisor | None = None
    trials: TrialManager | None = None
    dry_runs: DryRunCache = field(default_factory=DryRunCache)
    dry_runner: DryRunner = field(default_factory=DryRunner)
    server_lock: int | None = None  # fd of <data dir>/server.lock while this process serves
    auth_cache: AuthCache = field(default_factory=AuthCache)
    started_monotonic: float = field(default_factory=time.monotonic)

    @classmethod
    def build(cls, settings: Settings, db: Database) -> AppServices:
        """Everything but the controller side, from the settings."""
        secret = settings.secret()
        return cls(
            settings=settings,
            db=db,
            passwords=Passwords(
                time_cost=settings.argon2_time_cost,
                memory_kib=settings.argon2_memory_kib,
                parallelism=settings.argon2_parallelism,
            ),
            keys=TokenKeys(secret.encode()),
            audit_key=audit_key(secret),
            anchor=AnchorWriter(settings.audit_anchor_path, anchor_key(settings.anchor_secret())),
            limiter=LoginThrottle(
                ThrottlePolicy(
                    free_failures=settings.login_free_failures,
                    delay_base_s=settings.login_delay_base_s,
                    delay_max_s=settings.login_delay_max_s,
                    forget_after_s=settings.login_forget_after_s,
                    failures_per_source=settings.login_failures_per_source,
                    failures_per_account=settings.login_failures_per_account,
                    window_s=settings.login_window_s,
                )
            ),
        )

    def anchor_audit(self, why: str) -> Anchor | None:
        """Append the audit chain's current head to the anchor file (``why``: what asks).

        A failure is logged, not raised: the change that asked is committed already, and the
        next anchor (at the latest the daily one) covers what this one would have."""
        try:
            with self.db.reader() as session:
                head = session.get(AuditHead, 1)
                if head is None:
                    return None
                seq, head_hash = head.last_seq, head.last_hash
            return self.anchor.write(seq=seq, head_hash=head_hash, why=why)
        except (OSError, SQLAlchemyError) as exc:  # a full or unmounted disk, a lost database
            logger.error(
                "the audit chain was not anchored (%s) in %s: %s; a cut of its newest rows is "
                "seen only against an earlier anchor",
                why,
                self.anchor.path,
                exc,
            )
            return None


def default_controller_command(settings: Settings) -> list[str]:
    """The controller's spawn command: ``settings.controller_command`` with its placeholders
    filled in, else ``python -m controller.cli controller --station S --backend B``."""
    if settings.controller_command:
        return [
            part.format(station=settings.station, backend=settings.backend, python=sys.executable)
            for part in shlex.split(settings.controller_command)
        ]
    return [
        sys.executable,
        "-m",
        "controller.cli",
        "controller",
        "--station",
        settings.station,
        "--backend",
        settings.backend,
    ]


def _record_controller_event(services: AppServices, action: str, detail: dict[str, Any]) -> None:
    """Audit a supervisor event and note it in the station's open sessions."""
    with services.db.writer() as session:
        audit.append(
            session=session,
            key=services.audit_key,
            user=None,
            action=action,
            target_type="controller",
            target_id=services.settings.station,
            after=detail,
        )
        open_sessions = session.execute(
            select(ClinicalSession.id).where(
                ClinicalSession.station == services.settings.station,
                ClinicalSession.status == "open",
            )
        ).scalars()
        for sid in open_sessions:
            session.add(
                SessionEvent(
                    session_id=sid, kind=action.replace(".", "_"), detail=detail, ts=utcnow()
                )
            )
        session.commit()


class ServerLockError(ValueError):
    """Another server holds the data directory."""


def _take_server_lock(data_dir: Path) -> int:
    """Hold ``<data dir>/server.lock`` for the process's lifetime; refuse a second server."""
    path = Path(data_dir) / "server.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise ServerLockError(
            f"another server (pid {other}) runs on the data directory {data_dir}; allowed: one "
            "server per data directory"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _recover_trials(services: AppServices) -> None:
    """Close the trials a server that died left running (see :func:`server.trials.manager.recover`).

    If the controller outlived that server, its ring still holds what was played after the
    recording stops, which tells how many samples were lost."""
    client = None
    try:
        client = LinkClient.attach(services.settings.station)
    except (LinkError, OSError):
        client = None
    try:
        closed = recover(services, client=client)
        if closed:
            logger.warning("closed %d trial(s) left unfinished by a stopped server", len(closed))
    finally:
        if client is not None:
            client.detach()


def build_services(
    settings: Settings,
    *,
    migrate: bool = True,
    monitor: bool = True,
    controller_command: Sequence[str] | None = None,
) -> AppServices:
    """Open (and migrate) the database and make the services; threads are not started yet."""
    settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    db = Database.open(settings.sqlalchemy_url, read_cache_rows=settings.read_cache_rows)
    if migrate:
        upgrade(db.engine)
    services = AppServices.build(settings, db)
    with db.writer() as session:
        if seed_builtins(session=session, key=services.audit_key):
            session.commit()
    with db.reader() as session:  # a restart forgives no failed login (server/core/ratelimit.py)
        services.limiter.restore(
            recent_login_events(session=session, within_s=settings.login_forget_after_s)
        )
    if monitor:
        # Only the one server of a data directory runs trials, and so only it may close the
        # trials a dead predecessor left running (a CLI command beside it must not).
        services.server_lock = _take_server_lock(settings.data_dir)
        # And one server per station: a second one would beat, command and adopt the
        # controller of a server that is alive (server/station/monitor.py, take_station_lock).
        station_lock = take_station_lock(settings.station, settings.data_dir)
        _recover_trials(services)
        services.monitor = StationMonitor(settings.station, station_lock=station_lock)
        services.trials = TrialManager(services)
    if controller_command is not None:
        services.supervisor = ControllerSupervisor(
            list(controller_command),
            monitor=services.monitor,
            log_path=settings.data_dir / "controller.log",
            on_event=lambda action, detail: _record_controller_event(services, action, detail),
            station=settings.station,
        )
    return services
