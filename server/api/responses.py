"""Documented error answers, so that the OpenAPI document lists every status a route returns."""

from __future__ import annotations

from typing import Any

from server.schemas.common import HTTPValidationError, Message

__all__ = [
    "AUTH",
    "BINARY",
    "CONFLICT",
    "FOREIGN_ORIGIN",
    "INVALID",
    "NOT_FOUND",
    "RATE_LIMITED",
    "UNAVAILABLE",
    "invalid",
    "responses",
    "zip_file",
]

#: The schema of a response body that is a file (a zip): bytes, not JSON.
BINARY: dict[str, Any] = {"type": "string", "format": "binary"}


def _msg(description: str) -> dict[str, Any]:
    return {"model": Message, "description": description}


AUTH: dict[int | str, dict[str, Any]] = {
    401: _msg("Not logged in, or the session or token has expired"),
    403: _msg(
        "The role is too low, or a cookie request lacks the CSRF token or comes from another origin"
    ),
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: _msg("No such object (or not reachable this way)")
}
CONFLICT: dict[int | str, dict[str, Any]] = {
    409: _msg("The request conflicts with the current state")
}
UNAVAILABLE: dict[int | str, dict[str, Any]] = {
    503: _msg("The database is busy, or the controller is not connected"),
    507: _msg("A disk is full (the data or the recordings disk): nothing was stored"),
}
RATE_LIMITED: dict[int | str, dict[str, Any]] = {
    429: _msg("Too many failed logins from this client; Retry-After says when to try again")
}
FOREIGN_ORIGIN: dict[int | str, dict[str, Any]] = {
    403: _msg("Refused: a browser request from another origin (Origin, Sec-Fetch-Site)")
}


def invalid(description: str) -> dict[int | str, dict[str, Any]]:
    """A 422 with the app's error body (:class:`~server.schemas.common.HTTPValidationError`:
    every item has ``field``), described for the route."""
    return {422: {"model": HTTPValidationError, "description": description}}


#: The 422 of a route that says nothing more about it (server/api/routing.py adds it to every
#: route that takes parameters or a body, as FastAPI would, but with the app's error body).
INVALID = invalid("Validation Error: every problem, with its field path")


def zip_file(description: str) -> dict[int | str, dict[str, Any]]:
    """A 200 whose body is a zip file (a download)."""
    return {200: {"description": description, "content": {"application/zip": {"schema": BINARY}}}}


def responses(*parts: dict[int | str, dict[str, Any]]) -> dict[int | str, dict[str, Any]]:
    """Merge response tables."""
    out: dict[int | str, dict[str, Any]] = {}
    for part in parts:
        out.update(part)
    return out
