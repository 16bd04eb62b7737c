"""Users and authentication on the wire."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints
from pydantic.json_schema import SkipJsonSchema

from server.core.security import MAX_PASSWORD_CHARS, MIN_PASSWORD_CHARS
from server.schemas.common import NoNullUpdate, Username, in_words

__all__ = [
    "LoginRequest",
    "LoginResponse",
    "Password",
    "PasswordChange",
    "RoleName",
    "Token",
    "TokenForm",
    "UserCreate",
    "UserPublic",
    "UserUpdate",
    "UsersPublic",
]

RoleName = Literal["viewer", "operator", "clinician", "admin"]
Password = Annotated[
    str,
    StringConstraints(
        min_length=MIN_PASSWORD_CHARS,
        max_length=MAX_PASSWORD_CHARS,
        pattern=in_words(r"^[^\x00]*$", "any characters but the NUL character (\\x00)"),
    ),
]
# What a login form accepts: anything a person may type (checked against the hash, not a policy).
LoginPassword = Annotated[str, StringConstraints(min_length=1, max_length=MAX_PASSWORD_CHARS)]
LoginName = Annotated[
    str,
    StringConstraints(
        min_length=1,
        max_length=64,
        pattern=in_words(
            r"^[^\x00-\x1f\x7f]*$", "text without a tab, new line or other control character"
        ),
    ),
]


class UserCreate(BaseModel):
    """A new account."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"username": "o.jansen", "role": "operator", "password": "correct-horse-42"}
            ]
        },
    )
    username: Username = Field(description="2-64 characters: a-z 0-9 _ . -")
    role: RoleName
    password: Password = Field(description=f"{MIN_PASSWORD_CHARS}-{MAX_PASSWORD_CHARS} characters")


class UserUpdate(NoNullUpdate):
    """A change of role, activity or password (admin only)."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"role": "clinician", "is_active": True}]},
    )
    role: RoleName | SkipJsonSchema[None] = None
    is_active: bool | SkipJsonSchema[None] = None
    password: Password | SkipJsonSchema[None] = None


class UserPublic(BaseModel):
    """An account as the API shows it (never the password hash)."""

    model_config = ConfigDict(from_attributes=True)
    id: str
    username: str
    role: RoleName
    is_active: bool
    must_change_password: bool = Field(
        description="the password is a one-time one: every route but POST "
        "/api/v1/auth/me/password (and me, logout) answers 403 until it is changed"
    )
    created_at: dt.datetime
    updated_at: dt.datetime


class UsersPublic(BaseModel):
    """A page of users."""

    data: list[UserPublic]
    count: int


class PasswordChange(BaseModel):
    """Change one's own password."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={
            "examples": [
                {"current_password": "correct-horse-42", "new_password": "battery-staple-77"}
            ]
        },
    )
    current_password: LoginPassword
    new_password: Password


class LoginRequest(BaseModel):
    """Browser login."""

    model_config = ConfigDict(
        extra="forbid",
        strict=True,
        json_schema_extra={"examples": [{"username": "admin", "password": "one-time-password"}]},
    )
    username: LoginName
    password: LoginPassword


class LoginResponse(BaseModel):
    """The logged-in user and the CSRF token to send as ``X-CSRF-Token``."""

    user: UserPublic
    csrf_token: str
    expires_at: dt.datetime
    idle_timeout_s: float
    must_change_password: bool = Field(
        description="the user's password is a one-time one: change it first "
        "(POST /api/v1/auth/me/password); other routes answer 403 until then"
    )


class TokenForm(BaseModel):
    """OAuth2 password grant (form-encoded)."""

    model_config = ConfigDict(
        extra="ignore",
        json_schema_extra={
            "examples": [
                {"grant_type": "password", "username": "admin", "password": "secret-pw-123"}
            ]
        },
    )
    grant_type: Literal["password"] | SkipJsonSchema[None] = None
    username: LoginName
    password: LoginPassword
    scope: Annotated[str, StringConstraints(max_length=200)] = ""


class Token(BaseModel):
    """A bearer token for scripts."""

    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_in: int = Field(description="seconds")
