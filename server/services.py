"""The objects one server process shares between requests, and how they are built: the
database (migrated, the built-in protocols stored, unfinished trials of a dead server closed,
the station's row registered and kept fresh: docs/stations.md), hashing, keys, the rate
limit, the token cache, the controller's station monitor and supervisor, and the trial
manager.

:class:`AppServices` also holds the rules the routes call, each in one place: the controller's
view (status, readiness), its audited commands (e-stop, reset, return to range, restart), the
login's throttle and audit, and the dry run of a protocol. The routes parse, authorize, call
one of these and answer; they map an outcome to its HTTP status themselves.

The e-stop (:meth:`AppServices.estop`) never waits on a lock of the server: its command goes out
on a thread kept for e-stops alone, and its audit row (``controller.estop``) is written on a
thread of its own, the press waiting for it at most :data:`ESTOP_AUDIT_WAIT_S`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import fcntl
import logging
import os
import secrets
import shlex
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from controller.commands import CommandKind
from controller.protocols.dryrun import DryRunReport
from controller.rt.link import LinkClient, LinkError
from server.core.config import Settings
from server.core.errors import InvalidError
from server.core.ratelimit import LoginThrottle, ThrottlePolicy
from server.core.security import Passwords, TokenKeys
from server.crud import auth as auth_crud
from server.crud import fits as fits_crud
from server.crud import protocols as protocols_crud
from server.crud import sessions as sessions_crud
from server.crud import stations as stations_crud
from server.crud import users as users_crud
from server.crud.protocols import seed_builtins
from server.crud.sessions import ControllerView
from server.db.engine import Database
from server.db.models import (
    AuditHead,
    AuthSession,
    ClinicalSession,
    Patient,
    SessionEvent,
    SessionStatus,
    Trial,
    User,
    new_id,
    utcnow,
)
from server.domain import audit
from server.domain.anchor import Anchor, AnchorWriter, anchor_key
from server.domain.audit import audit_key
from server.domain.installation import open_installation
from server.station.monitor import (
    EstopLatchedError,
    EstopResult,
    StationMonitor,
    StationSnapshot,
    take_station_lock,
)
from server.station.registry import StationRegistry
from server.station.supervisor import ControllerSupervisor, RestartRefusedError
from server.trials.chunks import catch_up
from server.trials.dryruns import DryRunCache, DryRunner, dry_run_for
from server.trials.manager import TrialManager
from server.trials.recovery import recover

__all__ = [
    "ESTOP_AUDIT_WAIT_S",
    "AppServices",
    "AuthCache",
    "CommandOutcome",
    "EstopOutcome",
    "LoginGrant",
    "ServerLockError",
    "build_services",
    "default_controller_command",
]

logger = logging.getLogger(__name__)

_ESTOP_EXECUTOR = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="estop")
# The e-stop's audit rows wait for the database writer: on a thread of their own, so that a
# slow write never holds up the next press's command.
_ESTOP_AUDIT_EXECUTOR = concurrent.futures.ThreadPoolExecutor(
    max_workers=1, thread_name_prefix="estop-audit"
)
#: How long the e-stop's answer waits for its audit row, s (the row is written anyway).
ESTOP_AUDIT_WAIT_S = 0.5

_NO_CONTROLLER = "no controller is configured on this server"


@dataclass(frozen=True)
class CommandOutcome:
    """What a controller command came to.

    ``accepted``: done; ``reason`` is then the controller's (and what the server did besides),
    else the refusal in words. ``unanswered``: refused because the controller did not answer in
    time (the API's 503; any other refusal is a conflict, 409)."""

    accepted: bool
    reason: str
    unanswered: bool = False


@dataclass(frozen=True)
class EstopOutcome:
    """What an e-stop press did: the monitor's result, whether its audit row was committed
    within :data:`ESTOP_AUDIT_WAIT_S`, and whether there is a station monitor at all."""

    result: EstopResult
    recorded: bool
    configured: bool


@dataclass(frozen=True)
class LoginGrant:
    """A user whose name and password were right, and the account's known-client cookie to
    set (or renew) on the answer; ``device`` is its nonce, audited with the login."""

    user: User
    device: str
    cookie_name: str
    cookie_value: str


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
    #: This start of the server (``stations.server_id``, ``trials.server_id``).
    server_id: str = field(default_factory=new_id)
    registry: StationRegistry | None = None  # the station's row (docs/stations.md)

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

    # ------------------------------------------------------------------ the controller's view
    def station_snapshot(self) -> StationSnapshot:
        """The station monitor's newest figures (never waits); without a monitor, a station
        neither attached nor alive."""
        if self.monitor is None:
            return StationSnapshot(station=self.settings.station, attached=False, alive=False)
        return self.monitor.snapshot()

    def controller_view(self) -> ControllerView:
        """The controller's connection and fault state, as a session's readiness reads it."""
        if self.monitor is None:
            return ControllerView(connected=False, latched_fault=False, station=self.station)
        snap = self.monitor.snapshot()
        return ControllerView(
            connected=snap.attached and snap.alive,
            latched_fault=snap.latched_fault,
            station=self.station,
        )

    @property
    def station(self) -> str:
        """This server's station (its shared-memory name)."""
        return self.settings.station

    def controller_views(self, session: Session) -> Callable[[str], ControllerView]:
        """The controller view of a station by name, for the readiness of its sessions: this
        server's live view for its own station, the station's row (written by its own
        server; "cannot be known" when that server is offline) for another. Each station is
        read once per call of this."""
        own = self.controller_view()
        seen: dict[str, ControllerView] = {}

        def view(station: str) -> ControllerView:
            if station == self.station:
                return own
            if station not in seen:
                seen[station] = stations_crud.controller_view_of(session=session, station=station)
            return seen[station]

        return view

    def station_report(self) -> stations_crud.StationReport:
        """What this server reports of its station in the row's refresh (the registry's
        thread): the monitor's snapshot (never waits), the trial it runs and its session,
        else the newest session open at the station, and that session's operator."""
        snap = self.station_snapshot()
        trial_id = self.trials.active_trial_id() if self.trials is not None else None
        session_id = operator = None
        with self.db.reader() as s:
            if trial_id is not None:
                got = s.execute(
                    select(Trial.session_id, User.username)
                    .join(User, User.id == Trial.started_by)
                    .where(Trial.id == trial_id)
                ).first()
                if got is not None:
                    session_id, operator = str(got[0]), str(got[1])
            if session_id is None:
                newest = stations_crud.newest_open_session(session=s, station=self.station)
                if newest is not None:
                    session_id, operator = newest
        return stations_crud.StationReport(
            controller_alive=snap.attached and snap.alive,
            safety_state=snap.safety_state,
            mode=snap.mode,
            latched_fault=snap.latched_fault,
            faults=snap.faults,
            session_id=session_id,
            trial_id=trial_id,
            operator_username=operator,
        )

    # ------------------------------------------------------------------ controller commands
    def _audit_controller(
        self,
        session: Session,
        *,
        user: User | None,
        action: str,
        before: Any = None,
        after: Any = None,
        reason: str | None = None,
    ) -> None:
        """Append a ``controller.*`` row (the station's controller) to the caller's
        transaction; the caller commits."""
        audit.append(
            session=session,
            key=self.audit_key,
            user=user,
            action=action,
            target_type="controller",
            target_id=self.settings.station,
            before=before,
            after=after,
            reason=reason,
        )

    def controller_command(
        self,
        session: Session,
        *,
        user: User,
        kind: CommandKind,
        reason: str,
        action: str,
        what: str,
        estop_released: bool = False,
    ) -> CommandOutcome:
        """Send a payload-less safety command, audit it (``action``) with the state before and
        the answer, and say what it came to.

        Refused without a controller, while it is not connected, while the server's e-stop is
        latched (nothing sent, nothing audited), or by the controller (``what`` names the
        request in the refusal; audited); unanswered when it does not answer in 0.5 s.
        ``estop_released``: the server's e-stop latch was released just before (audited, and
        said in the outcome)."""
        snap = self.station_snapshot()
        if self.monitor is None:
            return CommandOutcome(accepted=False, reason=_NO_CONTROLLER)
        if not (snap.attached and snap.alive):
            return CommandOutcome(accepted=False, reason="the controller is not connected")
        before = {"state": snap.safety_state, "faults": list(snap.faults)}
        try:
            ack = self.monitor.send(kind, (), timeout_s=0.5)
        except EstopLatchedError as exc:
            return CommandOutcome(accepted=False, reason=str(exc))
        except (LinkError, TimeoutError) as exc:
            return CommandOutcome(
                accepted=False, reason=f"the controller did not answer: {exc}", unanswered=True
            )
        after: dict[str, Any] = {"accepted": ack.accepted, "reason": ack.reason}
        released = ""
        if estop_released:
            after["estop_latch_released"] = True
            released = "; the server's e-stop latch was released (heartbeat resumed)"
        self._audit_controller(
            session, user=user, action=action, before=before, after=after, reason=reason
        )
        session.commit()
        if not ack.accepted:
            return CommandOutcome(
                accepted=False, reason=f"the controller refused {what}: {ack.reason}{released}"
            )
        return CommandOutcome(accepted=True, reason=ack.reason + released)

    def reset_fault(self, session: Session, *, user: User, reason: str) -> CommandOutcome:
        """Release the server's e-stop latch if one is set (refused while the controller is
        not connected or has not acknowledged the ESTOP), then reset the controller's latched
        faults (``controller.reset_fault``)."""
        released = False
        if self.monitor is not None:
            try:
                released = self.monitor.release_estop()
            except EstopLatchedError as exc:
                return CommandOutcome(accepted=False, reason=str(exc))
        return self.controller_command(
            session, user=user, kind=CommandKind.RESET_FAULT, reason=reason,
            action="controller.reset_fault", what="the reset", estop_released=released,
        )  # fmt: skip

    def return_to_range(self, session: Session, *, user: User, reason: str) -> CommandOutcome:
        """Ask the controller to bring the joints outside the patient's range back inside
        (``controller.return_to_range``)."""
        return self.controller_command(
            session, user=user, kind=CommandKind.RETURN_TO_RANGE, reason=reason,
            action="controller.return_to_range", what="the return to range",
        )  # fmt: skip

    def restart_controller(self, session: Session, *, user: User, reason: str) -> CommandOutcome:
        """Restart the supervised controller process (``controller.restart``, with its new
        pid); refused without a supervisor or while the station is armed or running."""
        sup = self.supervisor
        if sup is None:
            return CommandOutcome(
                accepted=False,
                reason="this server does not supervise a controller (--no-controller)",
            )
        try:
            sup.restart()
        except RestartRefusedError as exc:
            return CommandOutcome(accepted=False, reason=str(exc))
        self._audit_controller(
            session,
            user=user,
            action="controller.restart",
            after={"pid": sup.status().pid},
            reason=reason,
        )
        session.commit()
        return CommandOutcome(accepted=True, reason="restarted")

    def _audit_estop(self, user: User, after: dict[str, Any]) -> bool:
        """Write the ``controller.estop`` row in a transaction of its own; True once
        committed (a failure is logged: the press is done anyway)."""
        try:
            with self.db.writer() as session:
                self._audit_controller(session, user=user, action="controller.estop", after=after)
                session.commit()
            return True
        except Exception:
            logger.exception("could not audit the e-stop %s", after)
            return False

    async def estop(self, user: User) -> EstopOutcome:
        """Press the e-stop (:meth:`server.station.monitor.StationMonitor.estop`: latch,
        heartbeat withheld, ESTOP into the mailbox) on the e-stop thread, and audit the press
        (``controller.estop``) whatever it did; without a monitor only the row is written."""
        monitor = self.monitor
        loop = asyncio.get_running_loop()
        if monitor is None:
            result = EstopResult(
                written=False,
                acknowledged=False,
                accepted=False,
                reason=_NO_CONTROLLER,
                heartbeat_withheld=False,
            )
        else:
            result = await loop.run_in_executor(_ESTOP_EXECUTOR, monitor.estop)
        after = {
            "delivered": result.acknowledged,
            "accepted": result.accepted,
            "reason": result.reason,
            "estop_written": result.written,
            "heartbeat_withheld": result.heartbeat_withheld,
            "controller_pid": result.controller_pid,
            "controller_alive": result.controller_alive,
        }
        write = loop.run_in_executor(_ESTOP_AUDIT_EXECUTOR, self._audit_estop, user, after)
        try:
            recorded = await asyncio.wait_for(asyncio.shield(write), ESTOP_AUDIT_WAIT_S)
        except TimeoutError:
            recorded = False  # the row is still written; the answer does not wait longer
        return EstopOutcome(result=result, recorded=recorded, configured=monitor is not None)

    # ------------------------------------------------------------------ logins
    def check_login(
        self,
        session: Session,
        *,
        username: str,
        password: str,
        source: str,
        cookies: Mapping[str, str],
    ) -> LoginGrant | None:
        """The user if the name and password are right, else None (``auth.login_failed``
        audited and committed). The throttle (server/core/ratelimit.py) comes first and raises
        :class:`server.core.ratelimit.ThrottledError`; ``source`` is the client's address,
        ``cookies`` the request's (the account's known-client cookie among them)."""
        account = username.strip().lower()
        cookie_name = self.keys.device_cookie_name(account)
        device = self.keys.device_nonce(account, cookies.get(cookie_name))
        attempt = self.limiter.begin(account=account, source=source, device=device)
        user = auth_crud.authenticate(
            session=session, passwords=self.passwords, username=username, password=password
        )
        seen: dict[str, str] = {"client": source} | ({"device": device} if device else {})
        if user is None:
            audit.append(
                session=session,
                key=self.audit_key,
                user=None,
                action="auth.login_failed",
                target_type="user",
                target_id=username[:64],
                after=seen,
            )
            session.commit()
            return None
        self.limiter.succeeded(attempt)
        nonce = device or secrets.token_urlsafe(16)
        return LoginGrant(
            user=user,
            device=nonce,
            cookie_name=cookie_name,
            cookie_value=self.keys.device_cookie(account, nonce),
        )

    def open_login(
        self,
        session: Session,
        *,
        grant: LoginGrant,
        via: Literal["cookie", "bearer"],
        source: str,
    ) -> tuple[str, AuthSession]:
        """Open the login of ``grant`` (a cookie session of ``session_absolute_timeout_s``, or
        a bearer token of ``token_lifetime_s``), audit it (``auth.login``) and commit; the raw
        token and its row."""
        lifetime = (
            self.settings.session_absolute_timeout_s
            if via == "cookie"
            else self.settings.token_lifetime_s
        )
        raw, auth = auth_crud.open_auth_session(
            session=session, keys=self.keys, user=grant.user, kind=via, lifetime_s=lifetime
        )
        audit.append(
            session=session,
            key=self.audit_key,
            user=grant.user,
            action="auth.login",
            target_type="user",
            target_id=grant.user.id,
            after={"via": via, "client": source, "device": grant.device},
        )
        session.commit()
        return raw, auth

    def log_out(self, session: Session, *, user: User, auth_id: str) -> None:
        """End the login ``auth_id`` of ``user`` (``auth.logout``) and forget cached logins."""
        auth_crud.revoke(session=session, auth_id=auth_id)
        audit.append(
            session=session,
            key=self.audit_key,
            user=user,
            action="auth.logout",
            target_type="user",
            target_id=user.id,
        )
        session.commit()
        self.auth_cache.clear()

    def change_password(self, session: Session, *, user_id: str, current: str, new: str) -> None:
        """Change one's own password (audited by :func:`server.crud.users.set_password`),
        which ends every session of the user; 422 if ``current`` is wrong."""
        me = users_crud.get_user(session=session, user_id=user_id)
        if not self.passwords.verify(me.password_hash, current):
            raise InvalidError(("body", "current_password"), "current_password is wrong")
        users_crud.set_password(
            session=session,
            passwords=self.passwords,
            key=self.audit_key,
            actor=me,
            user=me,
            password=new,
        )
        session.commit()
        self.auth_cache.clear()

    # ------------------------------------------------------------------ protocols
    def dry_run(
        self, session: Session, *, protocol_id: str, session_id: str, seed: int
    ) -> DryRunReport:
        """Play protocol ``protocol_id`` in the simulator with session ``session_id``'s patient
        arm, newest fit and limits (404 without either, 409 without a fit), and keep the report
        for the trial start to find (by protocol, fit and seed)."""
        p = protocols_crud.get_protocol(session=session, protocol_id=protocol_id)
        clinical = sessions_crud.get_session(session=session, session_id=session_id)
        fit = fits_crud.fit_to_check_against(session=session, clinical=clinical)
        patient = session.get(Patient, clinical.patient_id)
        report = dry_run_for(p, fit, patient, seed=seed, runner=self.dry_runner)
        self.dry_runs.put((p.id, fit.id, seed), report)
        return report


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
        services._audit_controller(session, user=None, action=action, after=detail)
        open_sessions = session.execute(
            select(ClinicalSession.id).where(
                ClinicalSession.station == services.settings.station,
                ClinicalSession.status == SessionStatus.OPEN,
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
    """Close the trials a server that died left running (:func:`server.trials.recovery.recover`).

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
    create_key: bool = False,
) -> AppServices:
    """Open (and migrate) the database and make the services; threads are not started yet.

    With ``migrate``, the migrations, the check of the installation's key and the seeding run
    under the installation's start-up lock (server/domain/installation.py; ``create_key``: this
    is ``limpact serve``, which may make the key of an empty installation). Raises
    :class:`~server.domain.installation.InstallationRefusedError` for a key that is not the
    installation's."""
    settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    db = Database.open(settings.sqlalchemy_url, read_cache_rows=settings.read_cache_rows)
    if migrate:
        try:
            open_installation(
                db,
                settings,
                create_key=create_key,
                what="server" if monitor else "command",
                seed=lambda session, key: seed_builtins(session=session, key=key),
            )
        except BaseException:
            db.close()
            raise
    services = AppServices.build(settings, db)
    if not migrate:  # a database made ready by the caller (tests): seed here, unlocked
        with db.writer() as session:
            if seed_builtins(session=session, key=services.audit_key):
                session.commit()
    with db.reader() as session:  # a restart forgives no failed login (server/core/ratelimit.py)
        services.limiter.restore(
            auth_crud.recent_login_events(session=session, within_s=settings.login_forget_after_s)
        )
    if monitor:
        # Only the one server of a data directory runs trials, and so only it may close the
        # trials a dead predecessor left running (a CLI command beside it must not).
        services.server_lock = _take_server_lock(settings.data_dir)
        # And one server per station: a second one would beat, command and adopt the
        # controller of a server that is alive (server/station/monitor.py, take_station_lock).
        station_lock = take_station_lock(settings.station, settings.data_dir)
        # The station's row, with this start's server id, before anything of its trials; a
        # database error is logged, never fatal (server/station/registry.py).
        services.registry = StationRegistry(
            db,
            station=settings.station,
            backend=settings.backend,
            report=services.station_report,
            server_id=services.server_id,
        )
        services.registry.register()
        _recover_trials(services)
        # recordings of this disk the database lacks (server/trials/chunks.py), off the start
        threading.Thread(
            target=catch_up, args=(db, settings.data_dir), name="chunks-catch-up", daemon=True
        ).start()
        services.monitor = StationMonitor(settings.station, station_lock=station_lock)
        services.monitor.companions.append(services.registry)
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
