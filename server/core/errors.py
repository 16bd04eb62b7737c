"""Errors the data functions raise; the API maps them to HTTP answers (server/api/errors.py).

* :class:`NotFoundError` -> 404, :class:`ConflictError` -> 409 (a state conflict: the object exists,
  is closed, a step is out of order), :class:`InvalidError` -> 422 with the field path,
  :class:`UnavailableError` -> 503 (no controller, database busy),
  :class:`InsufficientStorageError` -> 507 (a disk is full, or too full for what is asked).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # a type of the wire, for the annotations only
    from server.schemas.protocol import ProtocolProblem

__all__ = [
    "ConflictError",
    "InsufficientStorageError",
    "InvalidError",
    "NotFoundError",
    "ProblemsError",
    "ServerError",
    "UnavailableError",
]


class ServerError(Exception):
    """Base of the errors below; ``message`` is one line for the user."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFoundError(ServerError):
    """The object does not exist (or is not reachable through this path)."""


class ConflictError(ServerError):
    """The request conflicts with the current state."""


class UnavailableError(ServerError):
    """A service the request needs is not there (controller, database)."""


class InsufficientStorageError(ServerError):
    """A disk has not the room the request needs (the message names it, free and needed)."""


class InvalidError(ServerError):
    """A value that passed the schema but not the rules; ``loc`` is the field path."""

    def __init__(self, loc: Sequence[str | int], message: str, kind: str = "value_error") -> None:
        super().__init__(message)
        self.loc = tuple(loc)
        self.kind = kind


class ProblemsError(InvalidError):
    """Several values that break the rules at once (a protocol): every one is reported.

    ``problems`` are :class:`~server.schemas.protocol.ProtocolProblem`; the location of one is
    ``prefix`` and then its dotted ``field`` (:meth:`loc_of`); the first one's is ``loc``.
    """

    def __init__(
        self, problems: Sequence[ProtocolProblem], kind: str, prefix: Sequence[str | int]
    ) -> None:
        self.problems = list(problems)
        self.prefix = tuple(prefix)
        first = self.problems[0]
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        super().__init__(self.loc_of(first), f"{first.message}{more}", kind)

    def loc_of(self, problem: ProtocolProblem) -> tuple[str | int, ...]:
        """Where ``problem`` is in the request: ``prefix`` + its field (``blocks.0.x`` ->
        ``"blocks", 0, "x"``)."""
        parts = (int(x) if x.isdigit() else x for x in problem.field.split("."))
        return (*self.prefix, *parts)
