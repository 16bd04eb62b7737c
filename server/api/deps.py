"""Dependencies of the routes, as named aliases (``SessionDep``, ``CurrentUser``, role users).

Authentication: a bearer token (``Authorization: Bearer ...``, from ``POST /api/v1/auth/token``)
or the browser session cookie (``limpact_session``, from ``POST /api/v1/auth/login``). Cookie
sessions have an idle and an absolute timeout; state-changing requests authenticated by the
cookie must carry the session's CSRF token in ``X-CSRF-Token`` and must not come from another
origin (``Origin``/``Sec-Fetch-Site``, :func:`server.api.security_headers.foreign_origin`;
403 otherwise). The token is
looked up with a read-only session, so authentication never waits on a writer; the idle clock
is advanced (at most once a minute per login, :meth:`AuthCache.claim_touch`) after the response,
in the background.

Roles: ``ViewerUser``, ``OperatorUser``, ``ClinicianUser`` and ``AdminUser`` answer 401 without
a valid login and 403 below the role. The lowest role of each route is found from these
dependencies and written into the OpenAPI document as ``x-required-role``
(:func:`annotate_roles`).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import BackgroundTasks, Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.dependencies.models import Dependant
from fastapi.routing import APIRoute
from fastapi.security import APIKeyCookie, OAuth2PasswordBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Receive, Scope, Send

from server.api.security_headers import foreign_origin
from server.core.roles import Role
from server.crud import auth as auth_crud
from server.db.models import AuthSession, User, utcnow
from server.services import AppServices

__all__ = [
    "CSRF_HEADER",
    "DB_SESSIONS",
    "SESSION_COOKIE",
    "WRITE_METHODS",
    "AdminUser",
    "ClinicianUser",
    "CloseSessionsMiddleware",
    "CurrentPrincipal",
    "CurrentPrincipalNow",
    "CurrentUser",
    "OperatorUser",
    "Principal",
    "ServicesDep",
    "SessionDep",
    "ViewerUser",
    "WebSocketRefusedError",
    "annotate_roles",
    "authenticate_before_body",
    "required_role",
    "websocket_principal",
]

SESSION_COOKIE = "limpact_session"
CSRF_HEADER = "X-CSRF-Token"
WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_TOUCH_EVERY_S = 60.0
#: What an account whose password must be changed may still reach (its login passes): me,
#: the change, the logout, and the e-stop, which is never refused to a logged-in user.
PASSWORD_CHANGE_PATHS = frozenset(
    {
        "/api/v1/auth/me",
        "/api/v1/auth/me/password",
        "/api/v1/auth/logout",
        "/api/v1/status/estop",
    }
)
PASSWORD_CHANGE_REQUIRED = "password change required: POST /api/v1/auth/me/password first"

_bearer = OAuth2PasswordBearer(tokenUrl="/api/v1/auth/token", auto_error=False)
# Only documented (annotate_roles): the login dependencies read the cookie from the request.
_cookie = APIKeyCookie(name=SESSION_COOKIE, auto_error=False, description="browser session")


async def get_services(request: Request) -> AppServices:
    """The process's shared services (async: resolved without a worker thread)."""
    services: AppServices = request.app.state.services
    return services


ServicesDep = Annotated[AppServices, Depends(get_services)]


DB_SESSIONS = "limpact.db_sessions"  # scope key: the sessions a request opened


async def get_db(request: Request) -> Session:
    """A database session for the request: a writer (``BEGIN IMMEDIATE`` on SQLite) for
    state-changing methods, a reader otherwise. Routes commit; anything else rolls back.

    A plain coroutine, so that it costs no worker-thread hop (making a Session does no I/O: the
    connection is taken at the first query, on the route's thread) and no exit stack (a
    generator dependency cost ~5 % of a light read): :class:`CloseSessionsMiddleware` closes
    the session once the request is done with it."""
    opened: list[Session] | None = request.scope.get(DB_SESSIONS)
    if opened is None:
        raise RuntimeError("get_db needs CloseSessionsMiddleware around the app (create_app)")
    services: AppServices = request.app.state.services
    maker = services.db.writer if request.method in WRITE_METHODS else services.db.reader
    session = maker()
    opened.append(session)
    return session


class CloseSessionsMiddleware:
    """Closes the database sessions of a request (rolling back what was not committed) when the
    app is done with it: after the response and its background tasks, or an error."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        opened: list[Session] = []
        scope[DB_SESSIONS] = opened
        try:
            await self.app(scope, receive, send)
        finally:
            for session in opened:
                session.close()


SessionDep = Annotated[Session, Depends(get_db)]


@dataclass(frozen=True)
class Principal:
    """Who is calling, and through which login."""

    user: User
    auth_id: str
    via: str  # "bearer" or "cookie"
    token_hash: str


def _unauthorized(message: str) -> HTTPException:
    return HTTPException(status_code=401, detail=message, headers={"WWW-Authenticate": "Bearer"})


def _touch(services: AppServices, auth_id: str) -> None:
    with services.db.writer() as session:
        auth_crud.touch(session=session, auth_id=auth_id)
        session.commit()


def _token(bearer: str | None, cookie: str | None) -> tuple[str, str]:
    """The presented token and how it came (``bearer`` or ``cookie``); 401 without one."""
    token, via = (bearer, "bearer") if bearer else (cookie, "cookie")
    if not token or len(token) > 200:
        raise _unauthorized("not logged in: send a bearer token or log in")
    return token, via


def _look_up(services: AppServices, token: str, key: str) -> tuple[AuthSession, User] | None:
    """The token's login and user from the database, remembered under ``key`` (its hash)."""
    with services.db.reader() as session:
        found = auth_crud.find_auth_session(session=session, keys=services.keys, token=token)
    if found is not None:
        services.auth_cache.put(key, found)
    return found


def _valid_login(
    services: AppServices, found: tuple[AuthSession, User] | None, via: str
) -> tuple[AuthSession, User]:
    """The login and its user if they are valid now; 401 (as :class:`HTTPException`) if not:
    unknown, of the other kind, ended, expired, idle too long, or of a disabled account."""
    if found is None:
        raise _unauthorized("the token is not valid; log in again")
    auth, user = found
    now = utcnow()
    if auth.kind != via:
        raise _unauthorized(f"a {auth.kind} token cannot be used as a {via}")
    if auth.revoked_at is not None:
        raise _unauthorized("the session has ended (logged out); log in again")
    if now >= auth.expires_at:
        raise _unauthorized("the session has expired; log in again")
    if not user.is_active:
        raise _unauthorized("the account is disabled")
    idle = services.settings.session_idle_timeout_s
    if via == "cookie" and (now - auth.last_seen_at).total_seconds() > idle:
        raise _unauthorized(f"the session was idle for more than {idle:g} s; log in again")
    return auth, user


def _admit(
    request: Request,
    services: AppServices,
    found: tuple[AuthSession, User] | None,
    via: str,
    *,
    check_origin: bool = True,
) -> tuple[Principal, bool]:
    """The caller and whether its idle clock should be advanced; 401/403 if not admitted.

    ``check_origin=False`` (the e-stop only) skips the Origin / Sec-Fetch-Site rule but not the
    CSRF token: a page of another site cannot press it without the token, and a press must not
    be refused because a reverse proxy rewrote ``Host`` for a browser that sends no
    ``Sec-Fetch-Site``."""
    auth, user = _valid_login(services, found, via)
    now = utcnow()
    if user.must_change_password and request.url.path not in PASSWORD_CHANGE_PATHS:
        raise HTTPException(status_code=403, detail=PASSWORD_CHANGE_REQUIRED)
    if via == "cookie" and request.method in WRITE_METHODS:
        refused = (
            foreign_origin(
                request.headers, request.scope["scheme"], services.settings.allowed_origins
            )
            if check_origin
            else None
        )
        if refused is not None:
            raise HTTPException(status_code=403, detail=refused)
        if not services.keys.csrf_ok(auth.token_hash, request.headers.get(CSRF_HEADER)):
            raise HTTPException(status_code=403, detail=f"missing or wrong {CSRF_HEADER} header")
    stale = (now - auth.last_seen_at) > dt.timedelta(seconds=_TOUCH_EVERY_S)
    return Principal(user=user, auth_id=auth.id, via=via, token_hash=auth.token_hash), stale


Bearer = Annotated[str | None, Depends(_bearer)]


def _presented(request: Request, bearer: str | None) -> tuple[AppServices, str, str, str]:
    """The services, the token the request presents, how (bearer or cookie), and its hash."""
    services: AppServices = request.app.state.services
    token, via = _token(bearer, request.cookies.get(SESSION_COOKIE))
    return services, token, via, services.keys.token_hash(token)


def _principal(
    request: Request,
    background: BackgroundTasks,
    services: AppServices,
    found: tuple[AuthSession, User] | None,
    via: str,
    *,
    check_origin: bool = True,
) -> Principal:
    principal, stale = _admit(request, services, found, via, check_origin=check_origin)
    if stale and services.auth_cache.claim_touch(principal.auth_id, _TOUCH_EVERY_S):
        background.add_task(_touch, services, principal.auth_id)
    return principal


async def get_principal(request: Request, background: BackgroundTasks, bearer: Bearer) -> Principal:
    """The logged-in caller; 401 without a valid login, 403 for a cookie request without CSRF.

    On the event loop when the login is in the auth cache (nearly always: no thread hop for
    it); the database is read on a worker thread when it is not. The cookie is read from the
    request, not through a dependency of its own: each dependency FastAPI solves costs ~50 us
    (the cookie scheme is still in the OpenAPI document, :func:`annotate_roles`)."""
    services, token, via, key = _presented(request, bearer)
    found = services.auth_cache.get(key)
    if found is None:
        found = await run_in_threadpool(_look_up, services, token, key)
    return _principal(request, background, services, found, via)


async def get_principal_now(
    request: Request, background: BackgroundTasks, bearer: Bearer
) -> Principal:
    """As :func:`get_principal`, but never on a worker thread, even to read the database: for
    the e-stop, which must not queue behind other requests, nor be refused by the origin rule
    (its CSRF token is still checked; see :func:`_admit`)."""
    services, token, via, key = _presented(request, bearer)
    found = services.auth_cache.get(key)
    if found is None:
        found = _look_up(services, token, key)
    return _principal(request, background, services, found, via, check_origin=False)


async def authenticate_before_body(request: Request, role: Role | None, *, now: bool) -> None:
    """401/403 for a request that would not be admitted to a route needing ``role`` (None: any
    login), before its body is read (server/api/routing.py): a body is parsed on the event
    loop, holding the interpreter lock, and a client without a valid login must not get that
    far. The route's own login dependency then finds the login in the auth cache. ``now``: as
    :func:`get_principal_now`, never wait for a worker thread, and no origin rule."""
    services, token, via, key = _presented(request, await _bearer(request))
    found = services.auth_cache.get(key)
    if found is None:
        found = (
            _look_up(services, token, key)
            if now
            else await run_in_threadpool(_look_up, services, token, key)
        )
    principal, _ = _admit(request, services, found, via, check_origin=not now)
    if role is not None and Role.parse(principal.user.role) < role:
        raise HTTPException(status_code=403, detail=f"this needs the {role.label} role or higher")


class WebSocketRefusedError(Exception):
    """A WebSocket login refused: close with ``code`` (4401 no or expired login, 4403 a
    foreign origin or a password that must be changed first) and ``reason``."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


async def websocket_principal(websocket: WebSocket) -> Principal:
    """The caller of a WebSocket (``/api/v1/stream``): a bearer token in ``Authorization``, or
    the session cookie with an ``Origin`` that is the server's own (or allowed). Raises
    :class:`WebSocketRefusedError`. Called before the accept and again while connected."""
    services: AppServices = websocket.app.state.services
    header = websocket.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    bearer = value.strip() if scheme.lower() == "bearer" and value.strip() else None
    cookie = websocket.cookies.get(SESSION_COOKIE)
    if bearer is None and cookie:
        if websocket.headers.get("origin") is None:
            raise WebSocketRefusedError(
                4403,
                "the session cookie needs an Origin header (this server's own); scripts: use "
                "a bearer token",
            )
        refused = foreign_origin(
            websocket.headers,
            websocket.scope.get("scheme", "ws"),
            services.settings.allowed_origins,
        )
        if refused is not None:
            raise WebSocketRefusedError(4403, refused[:120])
    try:
        token, via = _token(bearer, cookie)
        key = services.keys.token_hash(token)
        found = services.auth_cache.get(key)
        if found is None:
            found = await run_in_threadpool(_look_up, services, token, key)
        auth, user = _valid_login(services, found, via)
    except HTTPException as exc:
        raise WebSocketRefusedError(4401, str(exc.detail)[:120]) from None
    if user.must_change_password:
        raise WebSocketRefusedError(4403, PASSWORD_CHANGE_REQUIRED)
    return Principal(user=user, auth_id=auth.id, via=via, token_hash=auth.token_hash)


CurrentPrincipal = Annotated[Principal, Depends(get_principal)]
CurrentPrincipalNow = Annotated[Principal, Depends(get_principal_now)]


def _require(role: Role) -> Callable[..., Awaitable[User]]:
    """The dependency of a role: the caller's user, 403 below ``role``. It authenticates by
    itself (one dependency to solve, not one for the role and one for the login)."""

    async def dependency(request: Request, background: BackgroundTasks, bearer: Bearer) -> User:
        principal = await get_principal(request, background, bearer)
        if Role.parse(principal.user.role) < role:
            raise HTTPException(
                status_code=403, detail=f"this needs the {role.label} role or higher"
            )
        return principal.user

    dependency.__name__ = f"require_{role.label}"
    dependency.min_role = role  # type: ignore[attr-defined]
    return dependency


_viewer = _require(Role.VIEWER)
CurrentUser = Annotated[User, Depends(_viewer)]
ViewerUser = Annotated[User, Depends(_viewer)]
OperatorUser = Annotated[User, Depends(_require(Role.OPERATOR))]
ClinicianUser = Annotated[User, Depends(_require(Role.CLINICIAN))]
AdminUser = Annotated[User, Depends(_require(Role.ADMIN))]


def _roles_in(dependant: Dependant) -> list[Role]:
    found: list[Role] = []
    call: Any = dependant.call
    role = getattr(call, "min_role", None)
    if isinstance(role, Role):
        found.append(role)
    if call in (get_principal, get_principal_now):
        found.append(Role.VIEWER)
    for sub in dependant.dependencies:
        found.extend(_roles_in(sub))
    return found


def required_role(route: APIRoute) -> Role | None:
    """The lowest role ``route`` allows (None: no login needed)."""
    roles = _roles_in(route.dependant)
    return max(roles) if roles else None


def _api_routes(routes: Any) -> Iterator[APIRoute]:
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        original = getattr(route, "original_router", None)  # an included router (FastAPI 0.16x)
        if original is not None:
            yield from _api_routes(original.routes)
        elif hasattr(route, "routes") and not isinstance(route, APIRoute):
            yield from _api_routes(route.routes)


def annotate_roles(app: FastAPI) -> None:
    """Write each route's role into its OpenAPI operation as ``x-required-role``, and the
    browser's session cookie as the other way to log in to it (the cookie is read by the login
    dependency itself, so FastAPI does not see it as a security scheme).

    Call it before the app serves or builds its OpenAPI document (routes are composed lazily).
    """
    cookie = _cookie.scheme_name
    for route in _api_routes(app.router.routes):
        role = required_role(route)
        extra = dict(route.openapi_extra or {})
        extra["x-required-role"] = role.label if role is not None else "none"
        if role is not None:
            extra["security"] = [{cookie: []}]  # FastAPI appends it to the bearer's
        route.openapi_extra = extra
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = build()
            schemes = doc.setdefault("components", {}).setdefault("securitySchemes", {})
            schemes[cookie] = _cookie.model.model_dump(
                mode="json", by_alias=True, exclude_none=True
            )
        return app.openapi_schema or build()

    app.openapi = openapi  # type: ignore[method-assign]
