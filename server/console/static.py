"""Serve the console's build (``web/dist``, made by ``npm run build``) at ``/``.

``GET /`` answers ``index.html``; ``/assets/...`` the hashed files Vite writes, cached for a
year (their names change with their content). Without a build, ``/`` answers 503 with a page
that says how to build one, so a person who opens the server's address is never left with a
bare 404. None of these routes is in the OpenAPI document: they are not the API.
"""

from __future__ import annotations

import html
import logging
from pathlib import Path

from fastapi import FastAPI, Request
from starlette.responses import FileResponse, HTMLResponse, Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

__all__ = ["DEFAULT_WEB_DIR", "install_console"]

logger = logging.getLogger(__name__)

DEFAULT_WEB_DIR = Path(__file__).resolve().parents[2] / "web" / "dist"
_IMMUTABLE = "public, max-age=31536000, immutable"

_MISSING = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>LIMPACT console: not built</title></head>
<body><main>
<h1>The LIMPACT console is not built</h1>
<p>This server answers its API under <code>/api/v1</code>, but it found no build of the
browser console in <code>{where}</code>.</p>
<p>Build it from the source tree (Node 20 and npm):</p>
<pre>cd web &amp;&amp; npm ci &amp;&amp; npm run build</pre>
<p>or run the README's first command, which does it for you, then reload this page. A build
kept elsewhere is named with <code>LIMPACT_WEB_DIR</code>.</p>
</main></body></html>
"""


class _Assets(StaticFiles):
    """Vite's hashed assets, with a long cache lifetime."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        if response.status_code == 200:
            response.headers["Cache-Control"] = _IMMUTABLE
        return response


def install_console(app: FastAPI, web_dir: Path | None) -> None:
    """Add ``/`` and ``/assets`` for the build in ``web_dir`` (default :data:`DEFAULT_WEB_DIR`)."""
    root = (web_dir or DEFAULT_WEB_DIR).resolve()
    index = root / "index.html"
    if not index.is_file():
        logger.warning("no console build in %s: / explains how to build it", root)

    async def console_index(request: Request) -> Response:
        if index.is_file():  # looked up per request: a build made while the server runs is seen
            return FileResponse(index, media_type="text/html")
        return HTMLResponse(_MISSING.format(where=html.escape(str(root))), status_code=503)

    async def favicon(request: Request) -> Response:
        icon = root / "favicon.svg"
        if icon.is_file():
            return FileResponse(
                icon, media_type="image/svg+xml", headers={"Cache-Control": "public, max-age=86400"}
            )
        return Response(status_code=404)

    app.add_api_route("/", console_index, methods=["GET"], include_in_schema=False)
    app.add_api_route("/favicon.svg", favicon, methods=["GET"], include_in_schema=False)
    app.mount("/assets", _Assets(directory=root / "assets", check_dir=False), name="assets")
