"""Login (browser cookie), token (OAuth2 password flow for scripts), logout, me, password."""

from __future__ import annotations

import datetime as dt
import secrets
from typing import Annotated

from fastapi import Form, HTTPException, Request, Response
from sqlalchemy.orm import Session

from server.api.deps import SESSION_COOKIE, CurrentPrincipal, CurrentUser, ServicesDep, SessionDep
from server.api.responses import AUTH, FOREIGN_ORIGIN, RATE_LIMITED, UNAVAILABLE, responses
from server.api.routing import api_router
from server.api.security_headers import foreign_origin
from server.core.errors import InvalidError
from server.core.ratelimit import ThrottledError
from server.crud import auth as auth_crud
from server.crud import users as users_crud
from server.db.models import User
from server.domain import audit
from server.schemas.user import (
    LoginRequest,
    LoginResponse,
    PasswordChange,
    Token,
    TokenForm,
    UserPublic,
)
from server.services import AppServices

__all__ = ["router"]

router = api_router(prefix="/auth", tags=["auth"])


def _client(request: Request) -> str:
    return request.client.host if request.client else "unknown"


_DEVICE_PATH = "/api/v1/auth"  # the device cookie goes to the login routes only


def _throttled(exc: ThrottledError) -> HTTPException:
    where = {
        "pair": "for this account from this address",
        "device": "for this account from this browser",
        "source": "from this address",
        "account": "for this account from browsers that have not logged in to it before",
    }[exc.limit]
    at = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=exc.retry_after_s)
    return HTTPException(
        status_code=429,
        detail=(
            f"too many failed logins {where}; try again in {exc.retry_after_s} s "
            f"(at {at:%H:%M:%S} UTC)"
        ),
        headers={"Retry-After": str(exc.retry_after_s)},
    )


def _check_login(
    request: Request,
    response: Response,
    services: AppServices,
    session: Session,
    username: str,
    password: str,
) -> User:
    """The user, or 401/403/429: the origin rule, the throttle (server/core/ratelimit.py),
    then the password. A success sets (or renews) the account's known-client cookie."""
    refused = foreign_origin(
        request.headers, request.scope["scheme"], services.settings.allowed_origins
    )
    if refused is not None:  # before counting: a foreign page cannot spend the user's attempts
        raise HTTPException(status_code=403, detail=refused)
    account = username.strip().lower()
    cookie_name = services.keys.device_cookie_name(account)
    device = services.keys.device_nonce(account, request.cookies.get(cookie_name))
    source = _client(request)
    try:
        attempt = services.limiter.begin(account=account, source=source, device=device)
    except ThrottledError as exc:
        raise _throttled(exc) from None
    user = auth_crud.authenticate(
        session=session, passwords=services.passwords, username=username, password=password
    )
    seen: dict[str, str] = {"client": source} | ({"device": device} if device else {})
    if user is None:
        audit.append(
            session=session,
            key=services.audit_key,
            user=None,
            action="auth.login_failed",
            target_type="user",
            target_id=username[:64],
            after=seen,
        )
        session.commit()
        raise HTTPException(
            status_code=401,
            detail="wrong user name or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    services.limiter.succeeded(attempt)
    nonce = device or secrets.token_urlsafe(16)
    request.state.login_device = nonce  # audited with the login
    response.set_cookie(
        cookie_name,
        services.keys.device_cookie(account, nonce),
        max_age=int(services.settings.login_device_lifetime_s),
        path=_DEVICE_PATH,
        httponly=True,
        samesite="strict",
        secure=services.settings.cookie_secure,
    )
    return user


@router.post(
    "/login",
    response_model=LoginResponse,
    responses=responses({401: AUTH[401]}, FOREIGN_ORIGIN, RATE_LIMITED, UNAVAILABLE),
    summary="Browser login: sets the HttpOnly session cookie and returns the CSRF token",
)
def login(
    body: LoginRequest,
    request: Request,
    response: Response,
    services: ServicesDep,
    session: SessionDep,
) -> LoginResponse:
    user = _check_login(request, response, services, session, body.username, body.password)
    s = services.settings
    token, auth = auth_crud.open_auth_session(
        session=session,
        keys=services.keys,
        user=user,
        kind="cookie",
        lifetime_s=s.session_absolute_timeout_s,
    )
    audit.append(
        session=session,
        key=services.audit_key,
        user=user,
        action="auth.login",
        target_type="user",
        target_id=user.id,
        after={"via": "cookie", "client": _client(request), "device": request.state.login_device},
    )
    session.commit()
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=int(s.session_absolute_timeout_s),
        path="/",
        httponly=True,
        samesite="strict",
        secure=s.cookie_secure,
    )
    return LoginResponse(
        user=UserPublic.model_validate(user),
        csrf_token=services.keys.csrf_token(auth.token_hash),
        expires_at=auth.expires_at,
        idle_timeout_s=s.session_idle_timeout_s,
    )


@router.post(
    "/token",
    response_model=Token,
    responses=responses({401: AUTH[401]}, FOREIGN_ORIGIN, RATE_LIMITED, UNAVAILABLE),
    summary="OAuth2 password flow: a bearer token for scripts",
)
def token(
    form: Annotated[TokenForm, Form()],
    request: Request,
    response: Response,
    services: ServicesDep,
    session: SessionDep,
) -> Token:
    user = _check_login(request, response, services, session, form.username, form.password)
    lifetime = services.settings.token_lifetime_s
    raw, _ = auth_crud.open_auth_session(
        session=session, keys=services.keys, user=user, kind="bearer", lifetime_s=lifetime
    )
    audit.append(
        session=session,
        key=services.audit_key,
        user=user,
        action="auth.login",
        target_type="user",
        target_id=user.id,
        after={"via": "bearer", "client": _client(request), "device": request.state.login_device},
    )
    session.commit()
    return Token(access_token=raw, expires_in=int(lifetime))


@router.post(
    "/logout",
    status_code=204,
    responses=responses(AUTH, UNAVAILABLE),
    summary="End this session or token",
)
def logout(
    principal: CurrentPrincipal, services: ServicesDep, session: SessionDep, response: Response
) -> Response:
    auth_crud.revoke(session=session, auth_id=principal.auth_id)
    audit.append(
        session=session,
        key=services.audit_key,
        user=principal.user,
        action="auth.logout",
        target_type="user",
        target_id=principal.user.id,
    )
    session.commit()
    services.auth_cache.clear()
    out = Response(status_code=204)
    out.delete_cookie(SESSION_COOKIE, path="/")
    return out


@router.get(
    "/me",
    response_model=UserPublic,
    responses=responses(AUTH, UNAVAILABLE),
    summary="The logged-in user",
)
async def me(user: CurrentUser) -> UserPublic:
    # On the loop: the user is the login's, already in memory (no database read).
    return UserPublic.model_validate(user)


@router.post(
    "/me/password",
    status_code=204,
    responses=responses(AUTH, UNAVAILABLE),
    summary="Change one's own password (ends every session of the user)",
)
def change_password(
    body: PasswordChange, user: CurrentUser, services: ServicesDep, session: SessionDep
) -> Response:
    me_ = users_crud.get_user(session=session, user_id=user.id)
    if not services.passwords.verify(me_.password_hash, body.current_password):
        raise InvalidError(("body", "current_password"), "current_password is wrong")
    users_crud.set_password(
        session=session,
        passwords=services.passwords,
        key=services.audit_key,
        actor=me_,
        user=me_,
        password=body.new_password,
    )
    session.commit()
    services.auth_cache.clear()
    return Response(status_code=204)
