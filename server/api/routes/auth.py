"""Login (browser cookie), token (OAuth2 password flow for scripts), logout, me, password."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import Form, HTTPException, Request, Response
from sqlalchemy.orm import Session

from server.api.deps import SESSION_COOKIE, CurrentPrincipal, CurrentUser, ServicesDep, SessionDep
from server.api.responses import AUTH, FOREIGN_ORIGIN, RATE_LIMITED, UNAVAILABLE, responses
from server.api.routing import api_router
from server.api.security_headers import foreign_origin
from server.core.ratelimit import ThrottledError
from server.schemas.user import (
    LoginRequest,
    LoginResponse,
    PasswordChange,
    Token,
    TokenForm,
    UserPublic,
)
from server.services import AppServices, LoginGrant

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
) -> LoginGrant:
    """The granted login, or 401/403/429: the origin rule, the throttle (server/core/ratelimit.py),
    then the password (:meth:`AppServices.check_login`). A success sets (or renews) the
    account's known-client cookie."""
    refused = foreign_origin(
        request.headers, request.scope["scheme"], services.settings.allowed_origins
    )
    if refused is not None:  # before counting: a foreign page cannot spend the user's attempts
        raise HTTPException(status_code=403, detail=refused)
    try:
        grant = services.check_login(
            session,
            username=username,
            password=password,
            source=_client(request),
            cookies=request.cookies,
        )
    except ThrottledError as exc:
        raise _throttled(exc) from None
    if grant is None:
        raise HTTPException(
            status_code=401,
            detail="wrong user name or password",
            headers={"WWW-Authenticate": "Bearer"},
        )
    response.set_cookie(
        grant.cookie_name,
        grant.cookie_value,
        max_age=int(services.settings.login_device_lifetime_s),
        path=_DEVICE_PATH,
        httponly=True,
        samesite="strict",
        secure=services.settings.cookie_secure,
    )
    return grant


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
    grant = _check_login(request, response, services, session, body.username, body.password)
    s = services.settings
    token, auth = services.open_login(session, grant=grant, via="cookie", source=_client(request))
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
        user=UserPublic.model_validate(grant.user),
        csrf_token=services.keys.csrf_token(auth.token_hash),
        expires_at=auth.expires_at,
        idle_timeout_s=s.session_idle_timeout_s,
        must_change_password=grant.user.must_change_password,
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
    grant = _check_login(request, response, services, session, form.username, form.password)
    raw, _ = services.open_login(session, grant=grant, via="bearer", source=_client(request))
    return Token(access_token=raw, expires_in=int(services.settings.token_lifetime_s))


@router.post(
    "/logout",
    status_code=204,
    responses=responses(AUTH, UNAVAILABLE),
    summary="End this session or token",
)
def logout(
    principal: CurrentPrincipal, services: ServicesDep, session: SessionDep, response: Response
) -> Response:
    services.log_out(session, user=principal.user, auth_id=principal.auth_id)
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
    services.change_password(
        session, user_id=user.id, current=body.current_password, new=body.new_password
    )
    return Response(status_code=204)
