"""Login throttling: growing delays per (account, source), a known-client exemption, and caps
per source and per account. Kept in memory, rebuilt from the audit trail at start-up.

The rules (docs/server.md, "Login throttling"), after OWASP's "Blocking Brute Force Attacks"
and device cookies, and NIST SP 800-63B 5.2.2 (rate limiting, no lock-out of the real user):

* **Per (account, source)**: the failures of one account name from one client address. The
  first :attr:`ThrottlePolicy.free_failures` cost nothing; each further one makes the pair wait
  ``delay_base_s * 2**k`` (1, 2, 4, ... s, at most ``delay_max_s``) before its next attempt.
  A success from the pair clears it; so does ``forget_after_s`` without a failure. Other
  sources, and other accounts from the same source, are not slowed by it.
* **Known client**: a browser (or a script keeping cookies) that has logged in to the account
  before shows a device cookie signed for that account (server/api/routes/auth.py). Its
  attempts are counted per (account, device) instead, with the same delays, and are not held by
  the source or account caps below: an attacker's guesses, from anywhere, do not keep the real
  user out of their own account on their own browser.
* **Per source**: at most ``failures_per_source`` failures from one address over all accounts
  in ``window_s`` (sliding), against spraying one password over many accounts.
* **Per account**: at most ``failures_per_account`` failures of one account from unknown
  clients in ``window_s`` (NIST's 100), against guessing from many addresses at once.

Successful logins count against nothing. An attempt counts as a failure from the moment it is
admitted (:meth:`LoginThrottle.begin`) until :meth:`LoginThrottle.succeeded` says otherwise, so
that a burst of parallel guesses cannot all pass before the first failure is recorded. A refused
attempt is answered at once (429 and ``Retry-After``); nothing ever sleeps.

The tables live in memory (one server process per data directory). Every failure and every
login is in the audit trail, so :meth:`LoginThrottle.restore` replays the recent ones at
start-up and a restart forgives nothing. Memory is bounded: beyond ``max_entries`` keys per
table the least recently failed are forgotten first.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

__all__ = ["Attempt", "LoginEvent", "LoginThrottle", "ThrottlePolicy", "ThrottledError"]


@dataclass(frozen=True)
class ThrottlePolicy:
    """The limits (defaults: docs/server.md; the settings ``LIMPACT_LOGIN_*``)."""

    free_failures: int = 3
    delay_base_s: float = 1.0
    delay_max_s: float = 900.0
    forget_after_s: float = 24 * 3600.0
    failures_per_source: int = 30
    failures_per_account: int = 100
    window_s: float = 900.0
    max_entries: int = 100_000

    def delay_s(self, failures: int) -> float:
        """The wait after the ``failures``-th failure of a pair (0 while still free)."""
        extra = failures - self.free_failures
        if extra <= 0:
            return 0.0
        return min(self.delay_max_s, self.delay_base_s * 2.0 ** min(extra - 1, 60))


class ThrottledError(Exception):
    """An attempt refused for now; ``retry_after_s`` (whole seconds, >= 1) and which limit."""

    def __init__(self, wait_s: float, limit: str) -> None:
        self.retry_after_s = max(1, math.ceil(wait_s - 1e-9))
        self.limit = limit  # "pair", "device", "source" or "account"
        super().__init__(f"login refused by the {limit} limit for {self.retry_after_s} s")


@dataclass(frozen=True)
class Attempt:
    """An admitted attempt (counted as failed until :meth:`LoginThrottle.succeeded`)."""

    account: str
    source: str
    device: str | None
    at: float


@dataclass(frozen=True)
class LoginEvent:
    """A past login or failure, for :meth:`LoginThrottle.restore` (``age_s`` ago)."""

    age_s: float
    ok: bool
    account: str
    source: str
    device: str | None = None


@dataclass
class _Pair:
    failures: int = 0
    last_failure: float = 0.0
    next_allowed: float = 0.0


def _key(account: str, source: str, device: str | None) -> tuple[str, str, str]:
    return ("device", account, device) if device else ("source", account, source)


class LoginThrottle:
    """The login throttle of one server process (see the module docstring)."""

    def __init__(
        self, policy: ThrottlePolicy | None = None, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.policy = policy or ThrottlePolicy()
        self._clock = clock
        self._pairs: dict[tuple[str, str, str], _Pair] = {}
        self._source: dict[str, deque[float]] = {}
        self._account: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    # ---- the two calls of a login ----------------------------------------------------------
    def begin(self, *, account: str, source: str, device: str | None = None) -> Attempt:
        """Admit an attempt of ``account`` from ``source`` (``device``: the nonce of a valid
        device cookie for the account, else None), counting it as a failure; raise
        :class:`ThrottledError` if a limit holds it back."""
        now = self._clock()
        p = self.policy
        with self._lock:
            pair = self._live_pair(_key(account, source, device), now)
            if pair is not None and now < pair.next_allowed:
                raise ThrottledError(pair.next_allowed - now, "device" if device else "pair")
            if device is None:
                for table, name, cap in (
                    (self._source, source, p.failures_per_source),
                    (self._account, account, p.failures_per_account),
                ):
                    window = self._window(table, name, now)
                    if window is not None and len(window) >= cap:
                        raise ThrottledError(
                            window[0] + p.window_s - now,
                            "source" if table is self._source else "account",
                        )
            self._count(account, source, device, now)
        return Attempt(account=account, source=source, device=device, at=now)

    def succeeded(self, attempt: Attempt) -> None:
        """The attempt's password was right: it was no failure, and its pair starts afresh."""
        with self._lock:
            self._pairs.pop(_key(attempt.account, attempt.source, attempt.device), None)
            self._pairs.pop(_key(attempt.account, attempt.source, None), None)
            if attempt.device is None:
                for table, name in (
                    (self._source, attempt.source),
                    (self._account, attempt.account),
                ):
                    window = table.get(name)
                    if window is not None:
                        with contextlib.suppress(ValueError):  # already out of the window
                            window.remove(attempt.at)
                        if not window:
                            del table[name]

    # ---- restart ---------------------------------------------------------------------------
    def restore(self, events: Iterable[LoginEvent]) -> int:
        """Replay past logins and failures, oldest first; returns how many were replayed."""
        now = self._clock()
        n = 0
        with self._lock:
            for e in events:
                at = now - e.age_s
                if e.ok:
                    self._pairs.pop(_key(e.account, e.source, e.device), None)
                    self._pairs.pop(_key(e.account, e.source, None), None)
                elif e.age_s <= self.policy.forget_after_s:
                    self._count(e.account, e.source, e.device, at)
                n += 1
        return n

    # ---- inside ----------------------------------------------------------------------------
    def _live_pair(self, key: tuple[str, str, str], now: float) -> _Pair | None:
        pair = self._pairs.get(key)
        if pair is not None and now - pair.last_failure > self.policy.forget_after_s:
            del self._pairs[key]
            return None
        return pair

    def _window(self, table: dict[str, deque[float]], name: str, now: float) -> deque[float] | None:
        window = table.get(name)
        if window is None:
            return None
        while window and window[0] <= now - self.policy.window_s:
            window.popleft()
        if not window:
            del table[name]
            return None
        return window

    def _count(self, account: str, source: str, device: str | None, at: float) -> None:
        p = self.policy
        key = _key(account, source, device)
        pair = self._pairs.pop(key, None) or _Pair()  # re-inserted last: newest in the order
        pair.failures += 1
        pair.last_failure = at
        pair.next_allowed = at + p.delay_s(pair.failures)
        self._pairs[key] = pair
        _bound(self._pairs, p.max_entries)
        if device is None:
            for table, name in ((self._source, source), (self._account, account)):
                window = table.pop(name, None) or deque()
                window.append(at)
                table[name] = window
                _bound(table, p.max_entries)


def _bound(table: dict[Any, Any], max_entries: int) -> None:
    """Forget the least recently failed keys beyond ``max_entries`` (dicts keep their order)."""
    while len(table) > max_entries:
        del table[next(iter(table))]
