"""Shared field types and small schemas of the API."""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Final

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

__all__ = [
    "NO_CONTROL_CHARS",
    "HTTPValidationError",
    "Message",
    "Name",
    "NoNullUpdate",
    "Reason",
    "ShortText",
    "Text",
    "Username",
    "ValidationError",
    "in_words",
    "pattern_words",
]

#: What each ``pattern`` of a field allows, in words (registered by :func:`in_words`, looked
#: up by :func:`pattern_words`): a 422 says these words, not pydantic's "String should match
#: pattern '^...$'", and the OpenAPI document keeps the pattern itself.
_PATTERN_WORDS: Final[dict[str, str]] = {}


def in_words(pattern: str, words: str) -> str:
    """``pattern`` as it is, with ``words`` (what it allows, for a person: "3-32 characters:
    letters A-Z or a-z, ...") kept as its description in the 422's message. Written where the
    pattern is declared: ``StringConstraints(pattern=in_words(r"^[a-z_]{1,40}$", "..."))``.
    One pattern has one description: the same pattern with other words is an error."""
    known = _PATTERN_WORDS.setdefault(pattern, words)
    if known != words:
        raise ValueError(f"pattern {pattern!r} is already described as {known!r}, not {words!r}")
    return pattern


def pattern_words(pattern: object) -> str | None:
    """What ``pattern`` allows in words, or None if it has no description (or is no string)."""
    return _PATTERN_WORDS.get(pattern) if isinstance(pattern, str) else None


#: Text without control characters other than tab, newline and carriage return (a NUL byte
#: cannot be stored in PostgreSQL text, and no person types the others).
NO_CONTROL_CHARS = in_words(
    r"^[^\x00-\x08\x0b\x0c\x0e-\x1f\x7f]*$",
    "text without control characters other than tab, new line and carriage return",
)
#: Text without control characters at all (one line, no tab), not only white space.
_ONE_LINE = in_words(
    r"^[^\x00-\x1f\x7f]*\S[^\x00-\x1f\x7f]*$",
    "one line of text, not only spaces, without a tab or other control character",
)

ShortText = Annotated[str, StringConstraints(max_length=200, pattern=NO_CONTROL_CHARS)]
Text = Annotated[str, StringConstraints(max_length=4000, pattern=NO_CONTROL_CHARS)]
Reason = Annotated[str, StringConstraints(min_length=3, max_length=1000, pattern=_ONE_LINE)]
Name = Annotated[
    str,
    StringConstraints(
        pattern=in_words(
            r"^[A-Za-z0-9][A-Za-z0-9_.-]{2,31}$",
            "3-32 characters: letters A-Z or a-z, digits, '.', '_' or '-', "
            "starting with a letter or digit",
        )
    ),
]
Username = Annotated[
    str,
    StringConstraints(
        pattern=in_words(
            r"^[a-z0-9][a-z0-9_.-]{1,63}$",
            "2-64 characters: lower-case letters a-z, digits, '.', '_' or '-', "
            "starting with a letter or digit",
        )
    ),
]


class Message(BaseModel):
    """An error or a plain answer: ``{"detail": "..."}``."""

    detail: str


def _no_default(schema: dict[str, Any]) -> None:
    schema.pop("default", None)  # a key left out of the answer, not a null in it


# A response schema only: the 422 handlers (server/api/errors.py) write the items as dicts, and
# schemathesis checks them against this. Named as FastAPI names its own, so that the OpenAPI
# document keeps the component names ``ValidationError`` and ``HTTPValidationError``.
class ValidationError(BaseModel):
    """One problem of a 422: FastAPI's item (``loc``, ``msg``, ``type``, ``input``, ``ctx``)
    plus ``field``, the dotted path."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "loc": ["body", "body_mass_kg"],
                    "field": "body.body_mass_kg",
                    "msg": "Input should be less than or equal to 200",
                    "type": "less_than_equal",
                    "input": 500,
                    "ctx": {"le": 200.0},
                }
            ]
        }
    )

    loc: list[str | int] = Field(title="Location", description="where: the path of the value")
    msg: str = Field(title="Message")
    type: str = Field(title="Error Type")
    field: str = Field(description="``loc`` as a dotted path: body.blocks.0.amplitude_deg")
    input: Any = Field(
        default=None,
        description="the rejected value, echoed bounded (2 levels, 10 items, 200 characters); "
        "absent where there is none",
        json_schema_extra=_no_default,
    )
    ctx: dict[str, Any] = Field(
        default_factory=dict,
        title="Context",
        description="the bound that was broken ({'le': 200.0}; a protocol's {'allowed': ...}); "
        "absent where there is none",
    )


class HTTPValidationError(BaseModel):
    """The body of every 422: one item per problem, at most 100 (a last item says how many
    more were left out)."""

    detail: list[ValidationError]


class NoNullUpdate(BaseModel):
    """Base of the ``XUpdate`` schemas: every field optional, but ``null`` only where the
    field itself may be empty (listed in ``nullable_fields``)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    nullable_fields: ClassVar[frozenset[str]] = frozenset()

    @model_validator(mode="before")
    @classmethod
    def _no_null(cls, data: Any) -> Any:
        # Before field validation: a bound (ge/le) must never see None.
        if isinstance(data, dict):
            for name, value in data.items():
                if value is None and name in cls.model_fields and name not in cls.nullable_fields:
                    raise ValueError(f"{name} may not be null; leave it out to keep the value")
        return data
