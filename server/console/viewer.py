"""The 3D view: the viewer child process, its scene file, and the authenticated proxy
``/viewer/``.

:class:`ViewerProcess` starts ``python -m controller.view`` (the viser server, controller/view/)
on a free port of 127.0.0.1 at the app's start, restarts it if it dies (at most every 2 s) and
stops it at the end. It writes the scene file (``<data_dir>/viewer/scene.json``, atomically)
that the viewer re-reads: in live mode a thread looks every second for the session to show (the
newest running trial's, else the newest fit of an open session at this station) and writes its
fitted lengths and limits when they change; :meth:`ViewerProcess.replay` switches to a trial's
recording, :meth:`ViewerProcess.live` back.

:func:`install_viewer` adds the proxy: ``GET /viewer/...`` (viser's page) through httpx, and
the WebSocket at ``/viewer/...`` pumped both ways through the ``websockets`` client with bounded
queues. Both need a valid session cookie (401 without one; the WebSocket is accepted and closed
with code 4401) and the WebSocket also passes the same-origin rule
(server.api.security_headers.foreign_origin; refused: close 4403). The page's answers carry
their own CSP (viser's client is one HTML file with inline scripts and styles, and makes its
workers from blobs) and may be framed by the console only (``frame-ancestors 'self'``,
``X-Frame-Options: SAMEORIGIN``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
from fastapi import FastAPI, HTTPException, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import select
from starlette.requests import HTTPConnection
from starlette.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from controller.view.config import SceneConfig, write_scene
from server.api.deps import SESSION_COOKIE, _admit, _look_up
from server.api.security_headers import foreign_origin
from server.db.models import ClinicalSession, Fit, SessionStatus, Trial, TrialStatus

if TYPE_CHECKING:
    from server.services import AppServices

__all__ = ["VIEWER_PREFIX", "ViewerProcess", "install_viewer", "viewer_csp"]

logger = logging.getLogger(__name__)

VIEWER_PREFIX = "/viewer"
_RESTART_AFTER_S = 2.0
_POLL_S = 1.0
_WS_QUEUE = 16  # messages buffered each way before the pump waits (backpressure)
_WS_MAX_BYTES = 50 * 1024 * 1024  # viser's own limit


def viewer_csp(host: str | None) -> str:
    """The policy of viser's page (not the console's): its inline scripts and styles, blob
    workers, the WebSocket of this host, framed by this origin only."""
    ws = f" ws://{host} wss://{host}" if host and all(c not in host for c in " ;'\"") else ""
    return (
        "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' blob:; "
        "style-src 'self' 'unsafe-inline'; font-src 'self' data:; img-src 'self' data: blob:; "
        f"connect-src 'self' data: blob:{ws}; worker-src 'self' blob:; object-src 'none'; "
        "base-uri 'none'; form-action 'none'; frame-ancestors 'self'"
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ViewerProcess:
    """The viewer child process and its scene file."""

    def __init__(self, services: AppServices) -> None:
        self.services = services
        self.station = services.settings.station
        self.dir = services.settings.data_dir / "viewer"
        self.scene_path = self.dir / "scene.json"
        self.port = 0
        self.scene = SceneConfig()
        self._proc: subprocess.Popen[bytes] | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    # --- the process ------------------------------------------------------------------------

    def _spawn(self) -> None:
        self.port = _free_port()
        self.dir.mkdir(parents=True, exist_ok=True)
        log = open(self.dir / "viewer.log", "ab")  # noqa: SIM115 - the child keeps it
        cmd = [
            sys.executable, "-m", "controller.view", "--station", self.station,
            "--port", str(self.port), "--scene", str(self.scene_path), "--stats",
        ]  # fmt: skip
        root = Path(__file__).resolve().parents[2]
        self._proc = subprocess.Popen(cmd, stdout=log, stderr=log, cwd=root, close_fds=True)
        log.close()
        logger.info("3D view: pid %d on 127.0.0.1:%d", self._proc.pid, self.port)

    def start(self) -> None:
        """Start the thread that writes the scene, starts the viewer and watches both (off the
        app's start-up path: the lifespan only starts a thread)."""
        self._thread = threading.Thread(target=self._watch, name="viewer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the watcher and the process (nothing to do if it never started)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def _watch(self) -> None:
        try:
            write_scene(self.scene_path, self.scene)
            self._spawn()
        except OSError:
            logger.exception("3D view: could not start the viewer")
            return
        while not self._stop.wait(_POLL_S):
            proc = self._proc
            if proc is not None and proc.poll() is not None:
                logger.warning("3D view exited with %s; restarting it", proc.returncode)
                if self._stop.wait(_RESTART_AFTER_S):
                    return
                self._spawn()
            if self.scene.mode == "live":
                try:
                    self._follow_live()
                except Exception:  # a database hiccup must not end the watcher
                    logger.exception("3D view: could not read the session to show")

    # --- the scene --------------------------------------------------------------------------

    def _write(self, scene: SceneConfig) -> None:
        with self._lock:
            if scene != self.scene:
                self.scene = scene
                write_scene(self.scene_path, scene)

    def _scene_of(
        self, fit: Fit | None, limits: dict[str, Any] | None, mode: str, recording: str | None,
        title: str,
    ) -> SceneConfig:  # fmt: skip
        base = SceneConfig()
        lu, lf, rom = base.upper_arm_m, base.forearm_m, base.patient_rom_rad
        if fit is not None:
            lu = float(fit.result.get("upper_arm_setting_m", lu))
            lf = float(fit.result.get("forearm_setting_m", lf))
            jl = fit.result.get("joint_limits_rad")
            if jl:
                rom = tuple((float(a), float(b)) for a, b in jl)
        if limits and limits.get("rom_min_rad") and limits.get("rom_max_rad"):
            rom = tuple(
                (float(a), float(b))
                for a, b in zip(limits["rom_min_rad"], limits["rom_max_rad"], strict=True)
            )
        return SceneConfig(mode, lu, lf, rom, recording, title)

    def _follow_live(self) -> None:
        with self.services.db.reader() as db:
            trial = db.scalars(
                select(Trial)
                .join(ClinicalSession, ClinicalSession.id == Trial.session_id)
                .where(ClinicalSession.station == self.station)
                .where(Trial.status.in_((TrialStatus.STARTING, TrialStatus.RUNNING)))
                .order_by(Trial.started_at.desc())
                .limit(1)
            ).first()
            session_id = trial.session_id if trial is not None else None
            if session_id is None:
                session_id = db.scalars(
                    select(ClinicalSession.id)
                    .join(Fit, Fit.session_id == ClinicalSession.id)
                    .where(ClinicalSession.station == self.station)
                    .where(ClinicalSession.status == SessionStatus.OPEN)
                    .order_by(Fit.created_at.desc())
                    .limit(1)
                ).first()
            fit = None
            if session_id is not None:
                fit = db.scalars(
                    select(Fit).where(Fit.session_id == session_id).order_by(Fit.created_at.desc())
                ).first()
            title = f"live: trial run {trial.run}" if trial is not None else "live"
            scene = self._scene_of(fit, trial.limits if trial else None, "live", None, title)
        if self.scene.mode == "live":
            self._write(scene)

    def replay(self, trial_id: str) -> SceneConfig:
        """Show the recording of ``trial_id``; LookupError if there is none to show."""
        with self.services.db.reader() as db:
            trial = db.get(Trial, trial_id)
            if trial is None:
                raise LookupError(f"trial {trial_id} does not exist")
            path = (self.services.settings.data_dir / trial.recording_path).resolve()
            if not trial.recording_path or not path.is_file():
                raise LookupError(f"trial {trial_id} has no recording file to replay")
            fit = db.scalars(
                select(Fit)
                .where(Fit.session_id == trial.session_id)
                .order_by(Fit.created_at.desc())
            ).first()
            scene = self._scene_of(
                fit, trial.limits, "replay", str(path), f"replay: trial run {trial.run}"
            )
        self._write(scene)
        return scene

    def live(self) -> SceneConfig:
        """Back to the live link (the watcher fills in the session within a second)."""
        self._write(SceneConfig(title="live"))
        return self.scene


# --- the proxy --------------------------------------------------------------------------------


def _logged_in(conn: HTTPConnection) -> bool:
    """Whether the connection carries a valid session cookie (database read: worker thread)."""
    services: AppServices = conn.app.state.services
    token = conn.cookies.get(SESSION_COOKIE)
    if not token or len(token) > 200:
        return False
    key = services.keys.token_hash(token)
    found = services.auth_cache.get(key) or _look_up(services, token, key)

    class _Get:  # _admit reads the method (a GET checks no CSRF token), headers and scope
        method = "GET"
        headers = conn.headers
        scope = conn.scope

    try:
        _admit(_Get(), services, found, "cookie")  # type: ignore[arg-type]
    except HTTPException:
        return False
    return True


def _viewer_of(conn: HTTPConnection) -> ViewerProcess | None:
    viewer: ViewerProcess | None = getattr(conn.app.state, "viewer", None)
    return viewer if viewer is not None and viewer.port else None


_PASS_HEADERS = ("content-type", "content-encoding", "content-length")


def install_viewer(app: FastAPI) -> None:
    """Add ``/viewer/`` (HTTP and WebSocket) to ``app``; the viewer is ``app.state.viewer``."""
    client = httpx.AsyncClient(timeout=10.0)

    async def page(request: Request, path: str = "") -> Response:
        if not await run_in_threadpool(_logged_in, request):
            return Response(
                "not logged in: log in to the console to see the 3D view",
                status_code=401,
                media_type="text/plain",
            )
        viewer = _viewer_of(request)
        if viewer is None:
            return Response("the 3D view is off (limpact serve --no-viewer)", status_code=503)
        url = f"http://127.0.0.1:{viewer.port}/{path}"
        accept = "gzip" if "gzip" in request.headers.get("accept-encoding", "") else "identity"
        try:  # the raw bytes: a gzip answer stays gzip, its Content-Length stays right
            req = client.build_request("GET", url, headers={"accept-encoding": accept})
            upstream = await client.send(req, stream=True)
            try:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
            finally:
                await upstream.aclose()
        except httpx.HTTPError as exc:
            return Response(f"the 3D view is not answering: {exc}", status_code=503)
        headers = {k: v for k, v in upstream.headers.items() if k.lower() in _PASS_HEADERS}
        headers["content-security-policy"] = viewer_csp(request.headers.get("host"))
        headers["x-frame-options"] = "SAMEORIGIN"
        headers["cache-control"] = "no-store"
        return Response(body, status_code=upstream.status_code, headers=headers)

    async def redirect(request: Request) -> Response:
        return RedirectResponse(f"{VIEWER_PREFIX}/", status_code=307)

    async def socket_(websocket: WebSocket, path: str = "") -> None:
        if not await run_in_threadpool(_logged_in, websocket):
            await websocket.accept()
            await websocket.close(code=4401, reason="not logged in")
            return
        services: AppServices = websocket.app.state.services
        scheme = websocket.scope.get("scheme", "ws")
        if foreign_origin(websocket.headers, scheme, services.settings.allowed_origins):
            await websocket.accept()
            await websocket.close(code=4403, reason="cross-origin WebSocket refused")
            return
        viewer = _viewer_of(websocket)
        if viewer is None:
            await websocket.accept()
            await websocket.close(code=1013, reason="the 3D view is off")
            return
        await _pump(websocket, f"ws://127.0.0.1:{viewer.port}/")

    app.add_api_route(VIEWER_PREFIX, redirect, methods=["GET"], include_in_schema=False)
    app.add_api_route(f"{VIEWER_PREFIX}/", page, methods=["GET"], include_in_schema=False)
    app.add_api_route(
        f"{VIEWER_PREFIX}/{{path:path}}", page, methods=["GET"], include_in_schema=False
    )
    # viser's client connects to its page's address without the trailing slash
    app.add_api_websocket_route(VIEWER_PREFIX, socket_)
    app.add_api_websocket_route(f"{VIEWER_PREFIX}/", socket_)
    app.add_api_websocket_route(f"{VIEWER_PREFIX}/{{path:path}}", socket_)


async def _pump(websocket: WebSocket, url: str) -> None:
    """Carry messages both ways between the browser and the viewer until one side closes."""
    import websockets.asyncio.client as ws_client
    from websockets.exceptions import ConnectionClosed
    from websockets.typing import Subprotocol

    offered = [Subprotocol(p) for p in websocket.scope.get("subprotocols", [])]
    try:
        upstream = await ws_client.connect(
            url,
            subprotocols=offered or None,
            max_size=_WS_MAX_BYTES,
            max_queue=_WS_QUEUE,
            compression=None,
            open_timeout=5,
        )
    except (OSError, TimeoutError, ConnectionClosed) as exc:
        await websocket.accept()
        await websocket.close(code=1011, reason=f"the 3D view is not answering: {exc}"[:120])
        return
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_viewer() -> None:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
            if msg.get("bytes") is not None:
                await upstream.send(msg["bytes"])
            elif msg.get("text") is not None:
                await upstream.send(msg["text"])

    async def viewer_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_viewer()), asyncio.create_task(viewer_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(
                asyncio.CancelledError, ConnectionClosed, WebSocketDisconnect, RuntimeError
            ):
                await t
        await upstream.close()
        with contextlib.suppress(RuntimeError):
            await websocket.close()
