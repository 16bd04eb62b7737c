"""The server's one settings class, read from ``LIMPACT_*`` environment variables.

Everything the server needs to know about where it runs comes from :class:`Settings`: the data
directory (``LIMPACT_DATA_DIR``, default ``./var``), the database (``LIMPACT_DATABASE_URL``,
default a SQLite file in the data directory), the listening address and TLS, session timeouts
and the login throttle. Command-line options override the environment.

There is no built-in secret. The secret that keys session tokens and the audit chain is the
installation's key (docs/installation.md): ``LIMPACT_SECRET_KEY``, else
``<data dir>/secret_key``; :func:`load_or_create_secret` generates that file (32 random
bytes, mode 0600) where a key may be made (the first start of an installation,
server/domain/installation.py) and refuses a file that is too short, a known placeholder, or
readable by group or others (as full-stack-fastapi-template refuses ``changethis``).

The audit chain's anchor (server/domain/anchor.py) is a file of signed head hashes kept apart
from the database: ``LIMPACT_AUDIT_ANCHOR`` (default ``<data dir>/audit_anchor.jsonl``; a path on
another disk or host is better), signed with a key derived from the secret, or from the file
``LIMPACT_AUDIT_ANCHOR_KEY_FILE`` so that the anchor's key can live apart from the data. That
file is never created here (a key file that appears by itself on a verifying host would make
every anchor look forged): :func:`read_key_file` refuses one that is missing, too short, a
placeholder or readable by group or others.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from server.db.read_cache import DEFAULT_ROWS

__all__ = [
    "ANCHOR_FILE_NAME",
    "DEFAULT_DATA_DIR",
    "PLACEHOLDER_SECRETS",
    "SECRET_FILE_NAME",
    "InsecureSecretError",
    "Settings",
    "load_or_create_secret",
    "read_key_file",
]

DEFAULT_DATA_DIR = Path("var")
SECRET_FILE_NAME = "secret_key"
ANCHOR_FILE_NAME = "audit_anchor.jsonl"
#: Values that are never accepted as a secret (the usual template defaults).
PLACEHOLDER_SECRETS = frozenset({"changethis", "secret", "changeme", "password", "default"})
_MIN_SECRET_CHARS = 32


class InsecureSecretError(RuntimeError):
    """The secret is missing, a placeholder, too short, or readable by others."""


class Settings(BaseSettings):
    """Configuration of one server process (environment prefix ``LIMPACT_``).

    Attributes
    ----------
    data_dir : directory of the SQLite database, the secret and recordings (``LIMPACT_DATA_DIR``)
    database_url : SQLAlchemy URL; default ``sqlite:///<data_dir>/limpact.db``
        (``LIMPACT_DATABASE_URL``; ``postgresql://`` URLs go through psycopg 3)
    host, port : listening address (default 127.0.0.1:8000, loopback only)
    station : shared-memory station name of the controller this server supervises
    backend : controller backend, ``sim`` or ``daq``
    controller_command : spawn command of the controller, with ``{station}``, ``{backend}`` and
        ``{python}`` placeholders (default: ``python -m controller.cli controller ...``)
    session_idle_timeout_s, session_absolute_timeout_s : browser session timeouts, s
    token_lifetime_s : lifetime of a bearer token from ``POST /api/v1/auth/token``, s
    cookie_secure : mark the session and device cookies ``Secure`` (behind an HTTPS reverse
        proxy; forced on by ``tls_cert``)
    tls_cert, tls_key : PEM certificate (chain) and private key: serve HTTPS (both or neither)
    allowed_origins : browser origins accepted besides the server's own (``scheme://host[:port]``,
        for a reverse proxy that rewrites ``Host``; server/api/security_headers.py)
    viewer : start the 3D view (a viser child process on loopback, proxied at ``/viewer/``;
        ``LIMPACT_VIEWER``, ``limpact serve --no-viewer``)
    csp_frame_src : origins the console may frame besides its own (a viser server's page)
    web_dir : the console's build (``npm run build`` in ``web/``), served at ``/``; default
        ``web/dist`` of the source tree (``LIMPACT_WEB_DIR``)
    login_free_failures, login_delay_base_s, login_delay_max_s, login_forget_after_s,
    login_failures_per_source, login_failures_per_account, login_window_s : login throttling
        (server/core/ratelimit.py)
    login_device_lifetime_s : lifetime of the known-client (device) cookie, s
    argon2_time_cost, argon2_memory_kib, argon2_parallelism : password hashing cost
    read_cache_rows : rows of light reads' results kept between commits (SQLite only; 0: no
        cache; server/db/read_cache.py)
    audit_anchor : the audit chain's anchor file (``LIMPACT_AUDIT_ANCHOR``; default
        ``<data_dir>/audit_anchor.jsonl``)
    audit_anchor_key_file : file of the anchor's signing key (``LIMPACT_AUDIT_ANCHOR_KEY_FILE``;
        default: a key derived from the secret)
    audit_anchor_interval_s : a running server anchors the chain this often besides at start,
        stop and each session close, s (default one day)
    """

    model_config = SettingsConfigDict(env_prefix="LIMPACT_", extra="ignore")

    data_dir: Path = DEFAULT_DATA_DIR
    database_url: str | None = None
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    station: str = "default"
    backend: Literal["sim", "daq"] = "sim"
    controller_command: str | None = None
    session_idle_timeout_s: float = Field(default=30 * 60.0, gt=0, le=24 * 3600.0)
    session_absolute_timeout_s: float = Field(default=12 * 3600.0, gt=0, le=7 * 24 * 3600.0)
    token_lifetime_s: float = Field(default=8 * 3600.0, gt=0, le=30 * 24 * 3600.0)
    cookie_secure: bool = False
    tls_cert: Path | None = None
    tls_key: Path | None = None
    allowed_origins: list[str] = Field(default_factory=list)
    csp_frame_src: list[str] = Field(default_factory=list)
    viewer: bool = True
    web_dir: Path | None = None
    login_free_failures: int = Field(default=3, ge=0, le=1000)
    login_delay_base_s: float = Field(default=1.0, gt=0, le=3600.0)
    login_delay_max_s: float = Field(default=900.0, gt=0, le=24 * 3600.0)
    login_forget_after_s: float = Field(default=24 * 3600.0, gt=0, le=30 * 24 * 3600.0)
    login_failures_per_source: int = Field(default=30, ge=1, le=100_000)
    login_failures_per_account: int = Field(default=100, ge=1, le=100_000)
    login_window_s: float = Field(default=900.0, gt=0, le=24 * 3600.0)
    login_device_lifetime_s: float = Field(default=180 * 24 * 3600.0, gt=0, le=400 * 24 * 3600.0)
    argon2_time_cost: int = Field(default=3, ge=1, le=20)
    argon2_memory_kib: int = Field(default=65536, ge=8, le=4 * 1024 * 1024)
    argon2_parallelism: int = Field(default=4, ge=1, le=16)
    read_cache_rows: int = Field(default=DEFAULT_ROWS, ge=0, le=1_000_000)
    secret_key: SecretStr | None = Field(default=None, exclude=True)
    audit_anchor: Path | None = None
    audit_anchor_key_file: Path | None = None
    audit_anchor_interval_s: float = Field(default=24 * 3600.0, ge=1.0, le=7 * 24 * 3600.0)

    @field_validator("secret_key")
    @classmethod
    def _enforce_non_default_secret(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None:
            _check_secret(value.get_secret_value(), "LIMPACT_SECRET_KEY")
        return value

    @model_validator(mode="after")
    def _argon2_memory_fits(self) -> Settings:
        if self.argon2_memory_kib < 8 * self.argon2_parallelism:
            raise ValueError(
                f"argon2_memory_kib {self.argon2_memory_kib} is too small; allowed >= 8 x "
                f"argon2_parallelism = {8 * self.argon2_parallelism}"
            )
        return self

    @model_validator(mode="after")
    def _tls_pair(self) -> Settings:
        if (self.tls_cert is None) != (self.tls_key is None):
            given, missing = ("cert", "key") if self.tls_cert is not None else ("key", "cert")
            raise ValueError(
                f"--tls-{given} (LIMPACT_TLS_{given.upper()}) is given without --tls-{missing} "
                f"(LIMPACT_TLS_{missing.upper()}); allowed: both or neither"
            )
        if self.tls_cert is not None:
            self.cookie_secure = True  # a cookie set over HTTPS is never sent back over HTTP
        return self

    @property
    def sqlalchemy_url(self) -> str:
        """The database URL, with ``postgresql://`` mapped to the psycopg 3 driver."""
        url = self.database_url or f"sqlite:///{(self.data_dir / 'limpact.db').resolve()}"
        for prefix in ("postgresql://", "postgres://"):
            if url.startswith(prefix):
                return "postgresql+psycopg://" + url[len(prefix) :]
        return url

    @property
    def own_database(self) -> bool:
        """True when the database is the data directory's own SQLite file (the default): a
        key made here cannot disagree with another station's. False for any other URL (a
        PostgreSQL database several stations share)."""
        own = f"sqlite:///{(self.data_dir / 'limpact.db').resolve()}"
        return self.database_url is None or self.sqlalchemy_url == own

    @property
    def secret_file(self) -> Path:
        """Where the key is looked for without ``LIMPACT_SECRET_KEY``: ``<data_dir>/secret_key``."""
        return self.data_dir / SECRET_FILE_NAME

    def secret_source(self) -> str:
        """Where :meth:`secret` takes the key from, for messages (never the key itself)."""
        if self.secret_key is not None:
            return "LIMPACT_SECRET_KEY"
        return str(self.secret_file)

    def secret_exists(self) -> bool:
        """Whether there is a key (``LIMPACT_SECRET_KEY`` or the file) to read, unmade."""
        return self.secret_key is not None or self.secret_file.exists()

    def secret(self, *, create: bool = True) -> str:
        """The secret: ``LIMPACT_SECRET_KEY`` if set, else the data directory's file, which is
        generated when missing only with ``create`` (docs/installation.md says who may).

        Raises
        ------
        InsecureSecretError
            The key is insecure, or missing and ``create`` is False.
        """
        if self.secret_key is not None:
            return self.secret_key.get_secret_value()
        if not create and not self.secret_file.exists():
            raise InsecureSecretError(
                f"no installation key: LIMPACT_SECRET_KEY is not set and {self.secret_file} "
                "does not exist; give this station the installation's key (see "
                "docs/installation.md)"
            )
        return load_or_create_secret(self.data_dir)

    @property
    def audit_anchor_path(self) -> Path:
        """The anchor file: ``audit_anchor`` if set, else ``<data_dir>/audit_anchor.jsonl``."""
        return self.audit_anchor or self.data_dir / ANCHOR_FILE_NAME

    def anchor_secret(self) -> str:
        """What the anchor's key is derived from: the key file if set, else the secret."""
        if self.audit_anchor_key_file is not None:
            return read_key_file(self.audit_anchor_key_file, "LIMPACT_AUDIT_ANCHOR_KEY_FILE")
        return self.secret()


def _check_secret(value: str, where: str) -> str:
    if value.strip().lower() in PLACEHOLDER_SECRETS:
        raise InsecureSecretError(f"{where} is a placeholder value; use a random secret")
    if len(value) < _MIN_SECRET_CHARS:
        raise InsecureSecretError(
            f"{where} has {len(value)} characters; allowed: at least {_MIN_SECRET_CHARS}"
        )
    return value


def load_or_create_secret(data_dir: Path) -> str:
    """Return the secret stored in ``data_dir``, generating it (mode 0600) on first start.

    Raises
    ------
    InsecureSecretError
        The file is readable or writable by group or others, too short, or a placeholder.
    """
    data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    path = data_dir / SECRET_FILE_NAME
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_urlsafe(48) + "\n")
    return _read_private(path, str(path))


def _read_private(path: Path, where: str) -> str:
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise InsecureSecretError(
            f"{where} has mode {mode:o}; allowed: 600 (readable by its owner only); "
            f"run: chmod 600 {path}"
        )
    return _check_secret(path.read_text().strip(), where)


def read_key_file(path: Path, setting: str) -> str:
    """The key in ``path`` (named ``setting`` in messages), which must already exist.

    Raises
    ------
    InsecureSecretError
        The file is missing or unreadable, readable or writable by group or others, too short,
        or a placeholder.
    """
    where = f"{path} ({setting})"
    try:
        return _read_private(path, where)
    except FileNotFoundError:
        raise InsecureSecretError(
            f"{where} does not exist; make one with: (umask 077; python3 -c 'import secrets; "
            f"print(secrets.token_urlsafe(48))' > {path})"
        ) from None
    except OSError as exc:
        raise InsecureSecretError(f"{where} cannot be read: {exc.strerror}") from None
