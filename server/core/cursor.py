"""Opaque cursors for keyset pagination.

A list sorted by a unique key (``code``; ``created_at, id``; ``seq``) pages by "the rows after
this key" instead of an offset: the next page costs one index range scan however deep it is,
and a row inserted while a client walks the list never shifts the rows it has yet to see. The
cursor is the sort key of a page's last row, with the list's name, as URL-safe base64 of a small
JSON array (``["patients", "P-0001"]``). It is opaque to clients (they pass back the
``next_cursor`` they got) and not a secret: it names only what the page already showed.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

from server.core.errors import InvalidError

__all__ = ["MAX_LIMIT", "decode_cursor", "encode_cursor"]

MAX_LIMIT = 200  # the most rows one page returns


def encode_cursor(kind: str, *key: Any) -> str:
    """The cursor of ``key`` (JSON values: str, int) in the list ``kind``."""
    raw = json.dumps([kind, *key], separators=(",", ":"), ensure_ascii=False).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(value: str, kind: str, types: tuple[type, ...]) -> list[Any]:
    """The key of ``value``, a cursor of the list ``kind`` whose key has ``types``.

    Raises
    ------
    InvalidError
        ``value`` is not such a cursor (422 naming the value and what is allowed).
    """
    why = (
        f"cursor {value[:80]!r} is not a cursor of this list; allowed: the next_cursor of a "
        f"previous page of the {kind} list, or no cursor for the first page"
    )
    try:
        padded = value + "=" * (-len(value) % 4)
        decoded: Any = json.loads(base64.urlsafe_b64decode(padded.encode("ascii")))
    except (ValueError, binascii.Error, UnicodeError):
        raise InvalidError(("query", "cursor"), why) from None
    if (
        not isinstance(decoded, list)
        or len(decoded) != len(types) + 1
        or decoded[0] != kind
        or not all(
            isinstance(v, t) and not isinstance(v, bool)
            for v, t in zip(decoded[1:], types, strict=True)
        )
    ):
        raise InvalidError(("query", "cursor"), why)
    return decoded[1:]
