"""Passwords, session tokens and CSRF tokens.

* Passwords are hashed with argon2id (argon2-cffi); the cost comes from the settings so that
  tests can use a cheap one. A hash made with other parameters is re-hashed at the next login.
* A session token (browser cookie or bearer token) is 32 random bytes, URL-safe. The database
  keeps only ``HMAC-SHA256(secret, token)``, so a copy of the database does not give working
  tokens.
* The CSRF token of a browser session is derived from its token:
  ``HMAC-SHA256(secret, "csrf:" + token hash)``; state-changing requests authenticated by the
  cookie must send it back in the ``X-CSRF-Token`` header (a header a cross-site form cannot
  set).
* A known-client (device) cookie, set at a successful login, vouches that this browser has
  logged in to that account before (OWASP's device cookies): ``nonce.HMAC(secret, "device:" +
  account + ":" + nonce)``, one per account, named from an HMAC of the account. The login
  throttle counts such a client's failures on their own (server/core/ratelimit.py).
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

__all__ = [
    "MAX_PASSWORD_CHARS",
    "MIN_PASSWORD_CHARS",
    "Passwords",
    "TokenKeys",
    "check_password_policy",
    "new_token",
]

MIN_PASSWORD_CHARS = 10
MAX_PASSWORD_CHARS = 256


def check_password_policy(password: str, name: str = "password") -> str:
    """Return ``password`` if it is acceptable, else raise ``ValueError`` saying why."""
    if not isinstance(password, str):
        raise ValueError(f"{name} is not a string")
    if not MIN_PASSWORD_CHARS <= len(password) <= MAX_PASSWORD_CHARS:
        raise ValueError(
            f"{name} has {len(password)} characters; allowed {MIN_PASSWORD_CHARS}-"
            f"{MAX_PASSWORD_CHARS}"
        )
    if "\x00" in password:
        raise ValueError(f"{name} contains a NUL character; allowed: printable text")
    return password


class Passwords:
    """argon2id hashing with the configured cost."""

    def __init__(self, *, time_cost: int, memory_kib: int, parallelism: int) -> None:
        self._hasher = PasswordHasher(
            time_cost=time_cost, memory_cost=memory_kib, parallelism=parallelism
        )
        # A fixed hash to verify against when the user does not exist, so that the answer
        # takes as long for an unknown name as for a wrong password.
        self._dummy = self._hasher.hash(secrets.token_urlsafe(16))

    def hash(self, password: str) -> str:
        """Hash a password (argon2id, random salt)."""
        return self._hasher.hash(password)

    def verify(self, password_hash: str | None, password: str) -> bool:
        """True if ``password`` matches ``password_hash`` (None: spend the time, answer False)."""
        try:
            return self._hasher.verify(password_hash or self._dummy, password) and (
                password_hash is not None
            )
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return False

    def needs_rehash(self, password_hash: str) -> bool:
        """True if the hash was made with other parameters than the configured ones."""
        return self._hasher.check_needs_rehash(password_hash)


def new_token() -> str:
    """A new random session token (43 URL-safe characters, 256 bits)."""
    return secrets.token_urlsafe(32)


@dataclass(frozen=True)
class TokenKeys:
    """Keyed hashes of tokens, with the server secret."""

    secret: bytes

    def token_hash(self, token: str) -> str:
        """The hash the database stores for ``token`` (hex)."""
        return hmac.new(self.secret, b"token:" + token.encode(), hashlib.sha256).hexdigest()

    def csrf_token(self, token_hash: str) -> str:
        """The CSRF token of the browser session whose token hash is ``token_hash``."""
        return hmac.new(self.secret, b"csrf:" + token_hash.encode(), hashlib.sha256).hexdigest()

    def csrf_ok(self, token_hash: str, presented: str | None) -> bool:
        """True if ``presented`` is the session's CSRF token (constant-time comparison)."""
        if not presented:
            return False
        return hmac.compare_digest(self.csrf_token(token_hash), presented)

    def device_cookie_name(self, account: str) -> str:
        """The name of the known-client cookie of ``account`` (the name is not shown)."""
        digest = hmac.new(self.secret, b"device-name:" + account.encode(), hashlib.sha256)
        return "limpact_device_" + digest.hexdigest()[:16]

    def device_cookie(self, account: str, nonce: str) -> str:
        """The known-client cookie value of ``account`` on the device ``nonce``."""
        sig = hmac.new(self.secret, f"device:{account}:{nonce}".encode(), hashlib.sha256)
        return f"{nonce}.{sig.hexdigest()[:32]}"

    def device_nonce(self, account: str, presented: str | None) -> str | None:
        """The device nonce of a valid known-client cookie of ``account``, else None."""
        if not presented or len(presented) > 100 or "." not in presented:
            return None
        nonce = presented.split(".", 1)[0]
        ok = hmac.compare_digest(self.device_cookie(account, nonce), presented)
        return nonce if ok else None
