"""The server's command line: ``limpact serve``, ``user ...``, ``audit verify``, ``export``,
``import``.

Each command registers itself with the ``limpact`` dispatcher (:mod:`controller.cli`) as an
entry point in the group ``limpact.commands`` (``pyproject.toml``), whose object is one of the
:class:`~controller.cli.Command` below; ``python -m server`` runs them through :func:`main`.
This module imports the standard library only: ``limpact --help`` imports it to list the
commands, and what a command needs (FastAPI, SQLAlchemy, pydantic) is imported when it runs.

    limpact serve [--data-dir DIR] [--host H] [--port N] [--backend sim|daq] [--station NAME]
                  [--no-controller] [--no-viewer] [--controller-command CMD]
                  [--tls-cert FILE --tls-key FILE]
    limpact user add NAME --role ROLE [--password-file FILE]   (else the password from stdin)
    limpact user passwd NAME [--password-file FILE]
    limpact user list
    limpact audit verify [--anchor FILE] [--anchor-key-file FILE] [--anchor-from FILE.zip ...]
                         [--require-anchor]
    limpact export --out FILE.zip [--patient CODE ...]   (server/exports/portable/,
    docs/export.md)
    limpact import FILE.zip                               (into an empty installation)

Every command honours ``--data-dir`` and ``LIMPACT_DATA_DIR`` (default ``./var``);
``--database-url`` or ``LIMPACT_DATABASE_URL`` overrides where the database is. Every command
checks its key against the installation's (docs/installation.md): a key that differs, or a
missing key for a database that has one, is refused in one line (``limpact: refused: ...``,
exit 2) before anything is written, and only ``serve`` (on an empty database) or a command on
the data directory's own SQLite file makes a key. Bad arguments give one line naming the
value and what is allowed, and exit code 2; so does ``serve`` on a port in use, before anything
starts. Any other start error is one line too (exit 1; ``LIMPACT_TRACEBACK=1`` shows the
traceback). ``serve`` prints one line on stdout once the console is ready (the readiness of
``GET /api/v1/health/ready``), with the URL to open. ``audit verify`` exits 1 when the chain is
broken, its tail was cut or rewritten behind an anchor, or an anchor line does not verify; with
no anchor it warns on stderr (exit 0, or 1 with ``--require-anchor``).
``export`` and ``import`` print their progress on stderr and the result on stdout; a refused
or failed one exits 2 with one line saying why (an import refused before its commit has
changed nothing; one cut short while it stores the recordings in the database is finished by
running it again: docs/export.md).
"""

from __future__ import annotations

import argparse
import contextlib
import getpass
import logging
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from controller.cli import Command, Parser, run

if TYPE_CHECKING:
    from server.db.engine import Database
    from server.domain.anchor import Anchor
    from server.exports.portable import Progress
    from server.schemas.status import ReadinessPublic
    from server.services import AppServices

__all__ = ["AUDIT", "COMMANDS", "EXPORT", "IMPORT", "SERVE", "USER", "main"]


def _add_data_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help="database, secret and recordings (default $LIMPACT_DATA_DIR or ./var)",
    )
    p.add_argument(
        "--database-url",
        default=None,
        metavar="URL",
        help="the database (default $LIMPACT_DATABASE_URL, else the data directory's SQLite "
        "file); a shared database needs the installation's key (docs/installation.md)",
    )


def _add_serve_arguments(p: argparse.ArgumentParser) -> None:
    _add_data_dir(p)
    p.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    p.add_argument(
        "--backend", choices=["sim", "daq"], default=None, help="controller backend (default sim)"
    )
    p.add_argument(
        "--station", default=None, help="station name of the controller (default 'default')"
    )
    p.add_argument("--no-controller", action="store_true", help="do not start a controller process")
    p.add_argument("--no-viewer", action="store_true", help="do not start the 3D view (/viewer/)")
    p.add_argument(
        "--controller-command",
        default=None,
        help="spawn command of the controller, with {station} {backend} {python} placeholders",
    )
    p.add_argument(
        "--tls-cert", type=Path, default=None, help="PEM certificate (chain): serve HTTPS"
    )
    p.add_argument("--tls-key", type=Path, default=None, help="PEM private key of --tls-cert")


def _add_user_arguments(user: argparse.ArgumentParser) -> None:
    usub = user.add_subparsers(dest="user_command", required=True, parser_class=Parser)
    p = usub.add_parser("add", help="create a user (password from stdin or --password-file)")
    p.add_argument("name")
    p.add_argument("--role", required=True, help="viewer, operator, clinician or admin")
    p.add_argument("--password-file", type=Path, default=None)
    _add_data_dir(p)
    p = usub.add_parser("passwd", help="set a user's password (stdin or --password-file)")
    p.add_argument("name")
    p.add_argument("--password-file", type=Path, default=None)
    _add_data_dir(p)
    p = usub.add_parser("list", help="list the users")
    _add_data_dir(p)


def _add_audit_arguments(audit: argparse.ArgumentParser) -> None:
    asub = audit.add_subparsers(dest="audit_command", required=True, parser_class=Parser)
    p = asub.add_parser(
        "verify",
        help="check the hash chain against its anchors; names every changed/removed/inserted "
        "row and a cut tail",
    )
    _add_data_dir(p)
    p.add_argument(
        "--anchor",
        type=Path,
        default=None,
        metavar="FILE",
        help="the anchor file (default $LIMPACT_AUDIT_ANCHOR or <data dir>/audit_anchor.jsonl)",
    )
    p.add_argument(
        "--anchor-key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="the anchor's key (default $LIMPACT_AUDIT_ANCHOR_KEY_FILE, else from the secret)",
    )
    p.add_argument(
        "--anchor-from",
        type=Path,
        action="append",
        default=[],
        metavar="FILE.zip",
        help="also check the audit head named by this limpact export archive or session "
        "bundle (repeatable)",
    )
    p.add_argument(
        "--require-anchor",
        action="store_true",
        help="exit 1 when there is no anchor file to check against",
    )
    p.add_argument(
        "--since-anchor",
        action="store_true",
        help="start at the newest anchor whose signature holds (rows before it were verified "
        "when it was written); default: the whole chain",
    )
    p.add_argument(
        "--progress-every",
        type=float,
        default=2.0,
        metavar="SECONDS",
        help="print the progress on stderr at most this often (default 2; 0: every batch)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def _add_export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="the archive to write (a new file)")
    p.add_argument(
        "--patient",
        action="append",
        dest="patients",
        metavar="CODE",
        default=None,
        help="export only this patient and what hangs off it (repeatable)",
    )
    _add_data_dir(p)


def _add_import_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("archive", type=Path, help="a zip file written by limpact export")
    _add_data_dir(p)


def _settings(args: argparse.Namespace) -> object:
    from server.core.config import Settings

    overrides: dict[str, object] = {}
    if getattr(args, "data_dir", None) is not None:
        overrides["data_dir"] = args.data_dir
    if getattr(args, "no_viewer", False):
        overrides["viewer"] = False
    for name in (
        "host",
        "port",
        "backend",
        "station",
        "controller_command",
        "tls_cert",
        "tls_key",
        "database_url",
    ):
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    from pydantic import ValidationError

    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        err = exc.errors()[0]
        if not err["loc"]:  # a rule across settings (--tls-cert without --tls-key)
            raise ValueError(str(err["msg"]).removeprefix("Value error, ")) from None
        field = ".".join(str(x) for x in err["loc"])
        raise ValueError(f"{field} {err.get('input')!r} is not allowed: {err['msg']}") from None


def _read_password(args: argparse.Namespace) -> str:
    if args.password_file is not None:
        try:
            text: str = args.password_file.read_text()
        except OSError as exc:
            raise ValueError(
                f"--password-file {str(args.password_file)!r} cannot be read: {exc.strerror}"
            ) from None
        return text.rstrip("\r\n")
    if sys.stdin.isatty():
        first = getpass.getpass("password: ")
        if getpass.getpass("again: ") != first:
            raise ValueError("the two passwords differ")
        return first
    return sys.stdin.readline().rstrip("\r\n")


#: The open-file limit `limpact serve` asks for (at most the hard limit).
OPEN_FILES_WANTED = 65536


def _raise_open_file_limit() -> int:
    """Raise this process's soft open-file limit towards :data:`OPEN_FILES_WANTED` (never above
    the hard limit, never lower than it was); return the limit in force. At the usual soft
    limit of 1024, a burst of connections (each one file descriptor) could leave the server
    none for the operator's requests, the e-stop included."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    wanted = OPEN_FILES_WANTED if hard == resource.RLIM_INFINITY else min(OPEN_FILES_WANTED, hard)
    if soft != resource.RLIM_INFINITY and soft < wanted:
        resource.setrlimit(resource.RLIMIT_NOFILE, (wanted, hard))
        soft = wanted
    return int(soft)


def _check_address_free(host: str, port: int) -> None:
    """Refuse a listening address that cannot be bound, before anything starts: uvicorn finds
    it only after the migrations, the station lock and the controller's start, then exits 3.
    The test bind sets SO_REUSEADDR as uvicorn does, so a port left in TIME_WAIT passes; the
    address is free again at once (another program may still take it before uvicorn does)."""
    import errno
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError as exc:
            why = exc.strerror or str(exc)
            if exc.errno == errno.EADDRINUSE:
                raise ValueError(
                    f"port {port} on {host} is in use ({why}); choose another with --port"
                ) from None
            raise ValueError(
                f"cannot listen on {host} port {port} ({why}); allowed: an address of this "
                "machine (--host) and a port you may bind (--port)"
            ) from None


def _ready_line(url: str, ready: ReadinessPublic) -> str:
    """The line ``limpact serve`` prints once the console is ready."""
    if ready.controller_pid is not None:
        controller = f"controller pid {ready.controller_pid}"
    else:
        controller = "no controller configured"
    return f"LIMPACT console ready: {url} (station {ready.station}, {controller})"


def _serve(args: argparse.Namespace) -> int:
    from controller.rt.link import check_station
    from server.core.config import Settings

    settings = _settings(args)
    assert isinstance(settings, Settings)
    check_station(settings.station)
    # Before the app's imports (a few seconds), the migrations and the controller's start.
    _check_address_free(settings.host, settings.port)

    import uvicorn

    from server.api.http_protocol import CoalescingHttpToolsProtocol
    from server.api.routes.health import readiness
    from server.app import build_services, create_app, default_controller_command
    from server.crud.users import bootstrap_admin
    from server.db.migrate import installation_lock
    from server.domain.installation import SHOWN_DIGITS, key_fingerprint

    _raise_open_file_limit()
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    (settings.data_dir / "recordings").mkdir(exist_ok=True)
    for tls_file in (settings.tls_cert, settings.tls_key):
        if tls_file is not None and not tls_file.is_file():
            raise ValueError(f"TLS file {str(tls_file)!r} does not exist; allowed: a PEM file")
    command = None if args.no_controller else default_controller_command(settings)
    had_key = settings.secret_exists()
    # The first server of an empty installation may make its key (docs/installation.md).
    services = build_services(settings, controller_command=command, create_key=True)
    app = create_app(settings, services=services)
    if not had_key and not settings.own_database:
        shown = key_fingerprint(settings.secret(create=False))[:SHOWN_DIGITS]
        print(
            f"First start of this installation: made its key {settings.secret_file} "
            f"(fingerprint {shown}); give every other station this key (docs/installation.md)",
            flush=True,
        )
    # Under the start-up lock, re-checked: servers starting at once make one first admin.
    with installation_lock(services.db.engine), services.db.writer() as session:
        password = bootstrap_admin(
            session=session, passwords=services.passwords, key=services.audit_key
        )
        session.commit()
    if password is not None:
        print(
            f"First start: created user 'admin' with the one-time password {password}\n"
            "It is shown only now. Log in with it and set your own (limpact user passwd admin).",
            flush=True,
        )
    if command is None:
        logging.getLogger("server").info(
            "no controller started (--no-controller); attaching if one appears"
        )
    scheme = "https" if settings.tls_cert else "http"
    host = f"[{settings.host}]" if ":" in settings.host else settings.host
    url = f"{scheme}://{host}:{settings.port}/"

    class _Server(uvicorn.Server):
        """uvicorn's server, printing the ready line once: at the first tick (every 0.1 s, on
        the event loop, once it listens) at which the console is ready."""

        announced = False

        async def on_tick(self, counter: int) -> bool:
            if not self.announced:
                ready = readiness(services)
                if ready.status == "ready":
                    self.announced = True
                    # A closed stdout (`limpact serve | head -1` gone) must not stop the server.
                    with contextlib.suppress(OSError):
                        print(_ready_line(url, ready), flush=True)
            return await super().on_tick(counter)

    # No access log: a line per request costs CPU at the load the API is built for; state
    # changes are in the audit trail.
    # Each response in one socket write (server/api/http_protocol.py).
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        workers=1,
        log_level="info",
        access_log=False,
        http=CoalescingHttpToolsProtocol,
        # The telemetry stream (/api/v1/stream): the websockets library's sans-I/O protocol
        # (its legacy one is deprecated); it waits for the socket to drain before each send.
        ws="websockets-sansio",
        # HTTPS, and the session cookie Secure with it (Settings: tls_cert forces cookie_secure).
        ssl_certfile=str(settings.tls_cert) if settings.tls_cert else None,
        ssl_keyfile=str(settings.tls_key) if settings.tls_key else None,
    )
    server = _Server(config)
    # What uvicorn.run does with one worker, with this server.
    with contextlib.suppress(KeyboardInterrupt):
        server.run()
    return 0 if server.started else 3


def _open(args: argparse.Namespace) -> AppServices:
    from server.app import build_services
    from server.core.config import Settings

    settings = _settings(args)
    assert isinstance(settings, Settings)
    return build_services(settings, monitor=False)


def _user(args: argparse.Namespace) -> int:
    from server.core.errors import ConflictError, InvalidError
    from server.core.roles import Role
    from server.crud import users as crud

    if args.user_command == "add":
        Role.parse(args.role)
    services = _open(args)
    try:
        with services.db.writer() as session:
            if args.user_command == "list":
                users, _ = crud.list_users(session=session, limit=10_000)
                for u in users:
                    print(f"{u.username}\t{u.role}\t{'active' if u.is_active else 'disabled'}")
                return 0
            password = _read_password(args)
            if args.user_command == "add":
                try:
                    crud.create_user(
                        session=session,
                        passwords=services.passwords,
                        key=services.audit_key,
                        actor=None,
                        username=args.name,
                        role=args.role,
                        password=password,
                    )
                except InvalidError as exc:
                    raise ValueError(exc.message) from None
                except ConflictError as exc:
                    raise ValueError(exc.message) from None
                session.commit()
                print(f"created user {args.name.strip().lower()!r} ({Role.parse(args.role).label})")
                return 0
            user = crud.get_user_by_username(session=session, username=args.name)
            if user is None:
                raise ValueError(
                    f"user {args.name!r} does not exist; allowed: an existing user name"
                )
            try:
                crud.set_password(
                    session=session,
                    passwords=services.passwords,
                    key=services.audit_key,
                    actor=None,
                    user=user,
                    password=password,
                )
            except InvalidError as exc:
                raise ValueError(exc.message) from None
            session.commit()
            print(f"password of {user.username!r} changed; its sessions were ended")
            return 0
    finally:
        services.db.close()


def _archive_anchor(path: Path) -> Anchor:
    """The audit head that an export archive (``manifest.json``) or a session bundle
    (``sourcedata/session.json``; ``session.json`` in bundles before issue 14) recorded, as an
    anchor."""
    import json
    import zipfile

    from server.domain.anchor import Anchor
    from server.exports.bids import SESSION_JSON
    from server.exports.portable import MANIFEST_NAME, PortableError, read_manifest

    where = f"--anchor-from {str(path)!r}"
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if MANIFEST_NAME in names:
                manifest = read_manifest(zf)
                return Anchor(
                    manifest.audit.source_head_seq,
                    manifest.audit.source_head_hash,
                    manifest.created_at.isoformat(),
                    "limpact export",
                    str(path),
                )
            record = next((n for n in (SESSION_JSON, "session.json") if n in names), None)
            if record is not None:
                head = json.loads(zf.read(record)).get("audit")
                if (
                    isinstance(head, dict)
                    and isinstance(head.get("head_seq"), int)
                    and isinstance(head.get("head_hash"), str)
                    and isinstance(head.get("at"), str)
                ):
                    return Anchor(
                        head["head_seq"], head["head_hash"], head["at"], "session export", str(path)
                    )
                raise ValueError(f"{where}: its {record} names no audit head (an older bundle)")
    except (OSError, zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{where} cannot be read: {exc}") from None
    except PortableError as exc:
        raise ValueError(f"{where}: {exc}") from None
    raise ValueError(
        f"{where} has neither {MANIFEST_NAME} nor {SESSION_JSON}; allowed: an archive of limpact "
        "export or a session bundle"
    )


def _audit(args: argparse.Namespace) -> int:
    from server.core.config import read_key_file
    from server.domain.anchor import anchor_key, verify_anchored

    extra = [_archive_anchor(path) for path in args.anchor_from]
    key_file = args.anchor_key_file
    akey = None if key_file is None else anchor_key(read_key_file(key_file, "--anchor-key-file"))
    services = _open(args)
    try:
        with services.db.reader() as session:
            report = verify_anchored(
                session=session,
                key=services.audit_key,
                anchor_path=args.anchor or services.anchor.path,
                anchor_key=akey or services.anchor.key,
                extra=extra,
                since_anchor=args.since_anchor,
                progress=None if args.quiet else _verify_progress(args.progress_every),
            )
    finally:
        services.db.close()
    for warning in report.warnings:
        sys.stderr.write(f"limpact: warning: {warning}\n")
    if report.ok:
        line = (
            f"audit trail ok: {report.rows} rows, head seq {report.head_seq}, "
            f"hash {report.head_hash}"
        )
        if report.rows_skipped:
            line += f" (from the anchor at seq {report.rows_skipped})"
        if report.newest_anchor is not None:
            newest = report.newest_anchor.describe()
            line += f"; {report.anchors} anchor(s) agree, the newest {newest}"
        print(line)
        if args.require_anchor and report.warnings:
            print("audit trail NOT ANCHORED: --require-anchor and no anchor to check against")
            return 1
        return 0
    for p in report.problems:
        print(f"audit {p.kind}: {p.message}")
    print(f"audit trail BROKEN: {len(report.problems)} problem(s) in {report.rows} rows")
    return 1


def _verify_progress(interval_s: float = 2.0) -> Callable[[int, int], None]:
    """A verify progress callback printing ``verified N of M rows (P %)`` on stderr every
    ``interval_s`` (and once at the end of a run that printed)."""
    last = [time.monotonic(), 0.0]

    def report(done: int, total: int) -> None:
        now = time.monotonic()
        final = done >= total
        if now - last[0] < interval_s and not (final and last[1]):
            return
        last[0], last[1] = now, 1.0
        pct = 100.0 * done / total if total else 100.0
        sys.stderr.write(f"limpact: verified {done} of {total} rows ({pct:.1f} %)\n")
        sys.stderr.flush()

    return report


class _ProgressPrinter:
    """Prints :class:`server.exports.portable.Progress` reports on stderr, at most a few a second
    (each step's first and last report always)."""

    def __init__(self, min_interval_s: float = 0.5) -> None:
        self._min_interval_s = min_interval_s
        self._last: tuple[str, str] | None = None
        self._last_t = 0.0

    def __call__(self, p: Progress) -> None:
        now = time.monotonic()
        step = (p.action, p.item)
        if step == self._last and p.done < p.total and now - self._last_t < self._min_interval_s:
            return
        self._last, self._last_t = step, now
        if p.unit == "bytes":
            amount = f"{p.done / 1e6:.1f}/{p.total / 1e6:.1f} MB"
        else:
            amount = f"{p.done}/{p.total}"
        sys.stderr.write(f"{p.action} {p.item} {amount}\n")
        sys.stderr.flush()


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {name}" for name, n in counts.items())


def _open_data(args: argparse.Namespace) -> tuple[Path, Database, bytes]:
    """The data directory, the (migrated) database and the audit key, without the rest of
    the services: no built-in protocols stored and no trial recovery, so that an export can
    run beside a live server (whose running trial the recovery would close). The key is
    checked against the installation's (server/domain/installation.py)."""
    from server.core.config import Settings
    from server.db.engine import Database
    from server.domain.audit import audit_key
    from server.domain.installation import open_installation

    settings = _settings(args)
    assert isinstance(settings, Settings)
    settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    db = Database.open(settings.sqlalchemy_url)
    try:
        installation = open_installation(db, settings, what="command")
    except BaseException:
        db.close()
        raise
    return settings.data_dir, db, audit_key(installation.secret)


def _export(args: argparse.Namespace) -> int:
    from server.exports.portable import export_archive

    data_dir, db, key = _open_data(args)
    try:
        result = export_archive(
            db=db,
            key=key,
            data_dir=data_dir,
            out=args.out,
            patient_codes=args.patients,
            progress=_ProgressPrinter(),
        )
    finally:
        db.close()
    for m in result.missing_recordings:
        sys.stderr.write(
            f"limpact: warning: the recording of trial {m.trial_id} ({m.recording_path}) is "
            "not in the data directory and not complete in the database; its trial is exported "
            "without it (the archive is incomplete: its manifest lists it as missing)\n"
        )
    if not result.source_chain_ok:
        sys.stderr.write(
            "limpact: warning: this installation's audit trail does not verify (limpact audit "
            "verify names the rows); the archive says so\n"
        )
    print(
        f"exported {_counts(result.counts)}, {result.recordings} recordings to {result.path} "
        f"({result.bytes} bytes, sha256 {result.sha256})"
    )
    print(
        f"audit head at export: seq {result.source_head_seq}, hash {result.source_head_hash} "
        f"(limpact audit verify --anchor-from {result.path} checks the chain still has it)"
    )
    return 0


def _import(args: argparse.Namespace) -> int:
    from server.exports.portable import import_archive

    data_dir, db, key = _open_data(args)
    try:
        result = import_archive(
            db=db, key=key, data_dir=data_dir, archive=args.archive, progress=_ProgressPrinter()
        )
    finally:
        db.close()
    if result.resumed:
        print(
            f"{args.archive} (sha256 {result.archive_sha256}) was imported here before: "
            f"nothing imported again; stored {result.recordings_stored} of its "
            f"{result.recordings} recordings in the database (the others were there)"
        )
        return 0
    print(
        f"imported {_counts(result.counts)}, {result.recordings} recordings from "
        f"{args.archive} (sha256 {result.archive_sha256}); {result.recordings_stored} "
        "recordings stored in the database for every station"
    )
    if result.users_mapped:
        print(f"mapped to the existing accounts: {', '.join(result.users_mapped)}")
    if result.users_created:
        print(
            f"imported accounts without passwords: {', '.join(result.users_created)}; "
            "set them with: limpact user passwd NAME"
        )
    return 0


def _main(args: argparse.Namespace) -> int:
    """Run a parsed server command; its refusals and start errors are one line on stderr (the
    traceback of an unexpected error too, with ``LIMPACT_TRACEBACK=1``)."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.core.config import InsecureSecretError
    from server.db.migrate import InstallationLockTimeoutError
    from server.domain.installation import InstallationRefusedError

    try:
        if args.command == "serve":
            return _serve(args)
        if args.command == "user":
            return _user(args)
        if args.command == "export":
            return _export(args)
        if args.command == "import":
            return _import(args)
        return _audit(args)
    except InstallationRefusedError as exc:
        sys.stderr.write(f"limpact: refused: {exc}\n")
        return 2
    except (InsecureSecretError, InstallationLockTimeoutError) as exc:
        sys.stderr.write(f"limpact: error: {exc}\n")
        return 2
    except ValueError as exc:
        sys.stderr.write(f"limpact: error: {_first_line(exc)}\n")
        return 2
    except KeyboardInterrupt:
        return 130
    except SQLAlchemyError as exc:  # the database unreachable, refusing, or of another schema
        if os.environ.get("LIMPACT_TRACEBACK") == "1":
            raise
        cause = getattr(exc, "orig", None) or exc
        sys.stderr.write(f"limpact: error: the database: {_first_line(cause)}\n")
        return 1
    except Exception as exc:
        if os.environ.get("LIMPACT_TRACEBACK") == "1":
            raise
        sys.stderr.write(
            f"limpact: error: {type(exc).__name__}: {_first_line(exc)} (LIMPACT_TRACEBACK=1 "
            "shows where)\n"
        )
        return 1


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


SERVE = Command("serve", "run the server and supervise the controller", _add_serve_arguments, _main)
USER = Command("user", "user accounts: add, passwd, list", _add_user_arguments, _main)
AUDIT = Command(
    "audit", "the audit trail: verify its hash chain and anchors", _add_audit_arguments, _main
)
EXPORT = Command(
    "export",
    "write the database (or chosen patients) and recordings to a zip file",
    _add_export_arguments,
    _main,
)
IMPORT = Command(
    "import", "load an export archive into an empty installation", _add_import_arguments, _main
)
COMMANDS = (SERVE, USER, AUDIT, EXPORT, IMPORT)


def main(argv: Sequence[str] | None = None) -> int:
    """Run a server command (``python -m server``); returns the exit code."""
    return run(COMMANDS, argv, "LIMPACT clinical server")


if __name__ == "__main__":
    raise SystemExit(main())
