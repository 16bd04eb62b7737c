"""Browser-facing protections: security headers on every answer, and the same-origin rule for
requests that carry the session cookie.

:class:`SecurityHeadersMiddleware` adds to every HTTP answer (docs/server.md, "Security
headers"):

* ``Content-Security-Policy`` for the coming web console: scripts, styles, fonts and fetches
  from the server's own origin only (no inline script or style: a console build ships them as
  files, or lists their hashes), images also from ``data:`` and ``blob:``, workers from
  ``blob:`` (three.js loaders and viser's sorter make their workers that way), the WebSocket of
  the same host (``ws://`` and ``wss://`` of the request's ``Host`` written out, since Safari
  does not count them as ``'self'``), frames from the own origin plus
  ``LIMPACT_CSP_FRAME_SRC`` (a viser server's page, embedded with an ``<iframe>``: it is its
  own document under viser's headers), nothing may frame the server (``frame-ancestors
  'none'``, and ``X-Frame-Options: DENY`` for old browsers), no plugins, no ``<base>``;
* ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``,
  ``Cross-Origin-Opener-Policy`` and ``Cross-Origin-Resource-Policy: same-origin``, a
  ``Permissions-Policy`` that turns off camera, microphone and geolocation;
* a route may set its own ``Content-Security-Policy`` (and then its own ``X-Frame-Options``):
  the 3D view's proxied page (server/console/viewer.py) does, nothing else;
* ``Cache-Control: no-store`` unless the route set its own (every API answer may carry patient
  data, and a shared station's browser cache must not keep it);
* ``Strict-Transport-Security`` when the request came over HTTPS (``limpact serve --tls-cert``,
  or a proxy that says so in ``X-Forwarded-Proto``).

:func:`foreign_origin` is the second line behind the CSRF token (OWASP CSRF cheat sheet,
"Verifying origin with standard headers", and Fetch Metadata): a browser request that says it
comes from another site (``Sec-Fetch-Site: cross-site`` or ``same-site``), or whose ``Origin``
is not the server's own (scheme, host and port as the request reached it, or one of
``LIMPACT_ALLOWED_ORIGINS``), may not use the cookie. A request without either header (a
script, curl) is not refused by it: it needs the cookie and the CSRF token all the same.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["SecurityHeadersMiddleware", "content_security_policy", "foreign_origin"]

_HOST = re.compile(r"^(?:[A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\])(?::[0-9]{1,5})?$")
_DEFAULT_PORT = {"http": "80", "https": "443"}


def content_security_policy(host: str | None, frame_src: Iterable[str] = ()) -> str:
    """The policy for answers to a request with ``Host: host`` (None or odd: without the
    explicit WebSocket sources, leaving ``'self'``)."""
    ws = f" ws://{host} wss://{host}" if host and _HOST.match(host) else ""
    frames = "".join(f" {f}" for f in frame_src)
    return (
        "default-src 'self'; script-src 'self'; style-src 'self'; font-src 'self' data:; "
        f"img-src 'self' data: blob:; connect-src 'self'{ws}; worker-src 'self' blob:; "
        f"frame-src 'self'{frames}; object-src 'none'; base-uri 'none'; form-action 'self'; "
        "frame-ancestors 'none'"
    )


_STATIC: tuple[tuple[bytes, bytes], ...] = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-opener-policy", b"same-origin"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"permissions-policy", b"camera=(), microphone=(), geolocation=()"),
)
_NO_STORE = (b"cache-control", b"no-store")
_HSTS = (b"strict-transport-security", b"max-age=31536000")
_MAX_HOSTS = 64


class SecurityHeadersMiddleware:
    """Adds the headers of the module docstring to every HTTP answer (precomputed: a few
    microseconds a request)."""

    def __init__(self, app: ASGIApp, *, frame_src: Iterable[str] = ()) -> None:
        self.app = app
        self._frame_src = tuple(frame_src)
        self._csp: dict[bytes, tuple[bytes, bytes]] = {}  # Host header -> CSP header

    def _csp_for(self, host: bytes) -> tuple[bytes, bytes]:
        header = self._csp.get(host)
        if header is None:
            text = content_security_policy(host.decode("latin-1") or None, self._frame_src)
            header = (b"content-security-policy", text.encode("latin-1"))
            if len(self._csp) >= _MAX_HOSTS:
                self._csp.clear()
            self._csp[host] = header
        return header

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))  # never the response's own list
                host = b""
                for name, value in scope["headers"]:
                    if name == b"host":
                        host = value
                        break
                own = {name.lower() for name, _ in headers}
                if b"content-security-policy" in own:  # a route with its own (the 3D view's)
                    headers.extend(h for h in _STATIC if h[0] not in own)
                else:
                    headers.extend(_STATIC)
                    headers.append(self._csp_for(host))
                if not any(name.lower() == b"cache-control" for name, _ in headers):
                    headers.append(_NO_STORE)
                if scope.get("scheme") == "https":
                    headers.append(_HSTS)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


def _origin_of(scheme: str, host: str) -> str:
    scheme = {"ws": "http", "wss": "https"}.get(scheme, scheme).lower()
    host = host.strip().lower()
    port = _DEFAULT_PORT.get(scheme)
    if port and host.endswith(f":{port}"):
        host = host[: -len(port) - 1]
    return f"{scheme}://{host}"


def _normalized(origin: str) -> str:
    scheme, sep, rest = origin.strip().rstrip("/").partition("://")
    return _origin_of(scheme, rest) if sep else origin.strip().lower()


def foreign_origin(
    headers: Mapping[str, str], scheme: str, allowed: Iterable[str] = ()
) -> str | None:
    """Why a request with these headers, reaching the server over ``scheme`` (``http``,
    ``https``, ``ws``, ``wss``), may not use the session cookie; None if it may.

    ``Sec-Fetch-Site`` (set by the browser, never by a page's script) decides when present:
    ``same-origin`` passes, ``cross-site`` and ``same-site`` are refused. Otherwise ``Origin``,
    when present, must be the server's own origin (from ``Host``) or one of ``allowed``;
    ``Origin: null`` (a sandboxed frame, a file) is refused. Neither header: not a browser's
    cross-site request; passes."""
    site = headers.get("sec-fetch-site")
    if site is not None:
        site = site.strip().lower()
        if site == "same-origin":
            return None
        if site in ("cross-site", "same-site"):
            return (
                f"cross-origin request refused: the browser says it comes from another site "
                f"(Sec-Fetch-Site: {site}); the session cookie works only from this server's "
                "own pages (scripts: use a bearer token)"
            )
    origin = headers.get("origin")
    if origin is None:
        return None
    own = _origin_of(scheme, headers.get("host", ""))
    if _normalized(origin) == own or _normalized(origin) in {_normalized(a) for a in allowed}:
        return None
    return (
        f"cross-origin request refused: it comes from Origin {origin[:100]!r}, not from this "
        f"server ({own}); the session cookie works only from this server's own pages "
        "(scripts: use a bearer token; a reverse proxy that changes Host: list its origin in "
        "LIMPACT_ALLOWED_ORIGINS)"
    )
