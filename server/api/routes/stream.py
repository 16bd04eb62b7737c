"""The telemetry WebSocket ``/api/v1/stream`` (format: docs/stream.md, version 1).

The login is checked before anything is sent (:func:`server.api.deps.websocket_principal`):
a bearer token, or the session cookie with the server's own ``Origin``. A refused login is
accepted and closed at once with 4401 (no or expired login) or 4403 (a foreign or missing
origin with the cookie, or a password that must be changed first), so that a browser sees the
code (a refused upgrade would only show it 1006). While connected the login is checked again
every :data:`RECHECK_S`; a login that has ended closes the stream with 4401 "login expired".

One :class:`server.station.stream.StreamHub` per server reads the ring for every client; this
module gives it the ``state`` message's fields that only the services know (the running trial
and its limits, the supervisor, the station monitor's timing window).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import socket
import threading
import time
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect
from sqlalchemy import select

from controller.control.safety import SafetyLimits, SafetyState
from server.api.deps import WebSocketRefusedError, websocket_principal
from server.api.routing import api_router
from server.db.models import Trial
from server.services import AppServices
from server.station.monitor import MODES
from server.station.stream import (
    StationView,
    StreamClient,
    StreamHub,
    TrialContext,
    explain_faults,
    parse_subscribe,
)

__all__ = ["RECHECK_S", "SEND_BUFFER_BYTES", "hub_of", "router", "station_state"]

logger = logging.getLogger(__name__)

router = api_router(tags=["stream"])

#: How often a connected stream's login is checked again, s.
RECHECK_S = 1.0
#: The kernel's send buffer of a stream's socket (Linux doubles it), bytes. Left to itself it
#: grows to 4 MiB: a slow client would be fed seconds-old samples, and the frames would be
#: dropped there, uncounted, instead of in the client's queue. With it (and asyncio's own
#: 64 KiB before a send waits) a client that stops reading holds at most ~0.7 s of every
#: channel at 60 frames per second; then its frames are dropped and counted.
SEND_BUFFER_BYTES = 64 * 1024
_HUB_LOCK = threading.Lock()


def _bound_send_buffer(websocket: WebSocket) -> bool:
    """Set :data:`SEND_BUFFER_BYTES` on the connection's socket, found through the ASGI
    server's send callable (uvicorn's protocol holds the transport); False where the server
    does not show it (then the kernel's default stands)."""
    send: Any = getattr(websocket, "_send", None)
    for _ in range(6):
        owner = getattr(send, "__self__", None)
        transport = getattr(owner, "transport", None)
        if transport is not None:
            sock = transport.get_extra_info("socket")
            if sock is None:
                return False
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            except OSError as exc:
                logger.debug("stream: could not bound the send buffer: %s", exc)
                return False
            return True
        cells = [c.cell_contents for c in (getattr(send, "__closure__", None) or ())]
        send = next((c for c in cells if callable(c)), None)
        if send is None:
            return False
    return False


def _limits_of(row: dict[str, Any] | None) -> SafetyLimits | None:
    """The safety limits a trial row recorded (what its SET_LIMITS sent), or None."""
    if not row:
        return None
    try:
        return SafetyLimits(
            torque_limit_nm=tuple(row["torque_limit_nm"]),
            power_limit_w=float(row["power_limit_w"]),
            rom_min_rad=tuple(row["rom_min_rad"]),
            rom_max_rad=tuple(row["rom_max_rad"]),
        )
    except (KeyError, TypeError, ValueError):
        return None


class _Trials:
    """The trial rows the state needs, read once per trial (the hub's thread only)."""

    def __init__(self, services: AppServices) -> None:
        self.services = services
        self._by_id: dict[str, TrialContext] = {}
        self._by_trip: dict[tuple[int | None, int], TrialContext | None] = {}

    def context(self, trial_id: str) -> TrialContext | None:
        got = self._by_id.get(trial_id)
        if got is None:
            with self.services.db.reader() as s:
                t = s.get(Trial, trial_id)
                if t is None:
                    return None
                got = TrialContext(t.id, _limits_of(t.limits), tuple(t.events or ()))
            if len(self._by_id) > 100:
                self._by_id.clear()
            self._by_id[trial_id] = got
        return got

    def of_trip(self, pid: int | None, trip_tick: int) -> TrialContext | None:
        """The newest trial this controller ran that started before the trip."""
        key = (pid, trip_tick)
        if key not in self._by_trip:
            with self.services.db.reader() as s:
                q = select(Trial).where(Trial.controller_pid == pid)
                q = q.where(Trial.started_tick <= trip_tick).order_by(Trial.started_at.desc())
                t = s.execute(q.limit(1)).scalar_one_or_none()
                ctx = None
                if t is not None and (t.ended_tick is None or t.ended_tick >= trip_tick):
                    ctx = TrialContext(t.id, _limits_of(t.limits), tuple(t.events or ()))
            if len(self._by_trip) > 100:
                self._by_trip.clear()
            self._by_trip[key] = ctx
        return self._by_trip[key]


def _r(x: float | None, nd: int = 6) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def station_state(services: AppServices, view: StationView, trials: _Trials) -> dict[str, Any]:
    """The fields of a ``state`` message (docs/stream.md) from the hub's view of the station,
    the station monitor's snapshot and the services."""
    snap = services.station_snapshot()
    state = mode = None
    sv, mv = view.value("safety_state"), view.value("mode")
    if sv is not None:
        v = int(sv)
        state = SafetyState(v).name if v in SafetyState._value2member_map_ else f"state {v}"
    if mv is not None:
        v = int(mv)
        mode = MODES[v] if 0 <= v < len(MODES) else f"mode {v}"
    bits_v = view.value("faults_latched")
    bits = int(bits_v) if bits_v is not None else 0
    estop_in = view.value("estop_input")

    trial: dict[str, Any] | None = None
    running: TrialContext | None = None
    mgr = services.trials
    active = mgr.active_trial_id() if mgr is not None else None
    if mgr is not None and active is not None:
        running = trials.context(active)
        with services.db.reader() as s:
            p = mgr.progress(session=s, trial_id=active)
        block = None
        if running is not None and view.rate_hz > 0:
            block = running.block_at(p.samples_played / view.rate_hz)
        trial = {
            "id": active,
            "progress_pct": round(float(p.percent), 2),
            "block": block,
            "time_left_s": _r(p.time_left_s, 3),
        }
    context = running
    bb = view.blackbox
    if context is None and bits and bb is not None:
        context = trials.of_trip(view.controller_pid, int(bb.trip_tick))
    faults = explain_faults(view, context) if view.connected else []

    limits = None
    if running is not None and running.limits is not None:
        lim = running.limits
        limits = {
            "q_min_deg": [round(math.degrees(x), 2) for x in lim.rom_min_rad],
            "q_max_deg": [round(math.degrees(x), 2) for x in lim.rom_max_rad],
            "tau_max_nm": [round(x, 3) for x in lim.torque_limit_nm],
        }
    timing: dict[str, float | int | None] = {
        "missed_10s": 0,
        "p99_lateness_us_10s": None,
        "max_lateness_us_10s": None,
    }
    w = snap.last_10s
    if w is not None:
        timing = {
            "missed_10s": int(w.missed or 0),
            "p99_lateness_us_10s": _r(w.late_p99_us, 1),
            "max_lateness_us_10s": _r(w.late_max_us, 1),
        }
    supervisor = None
    if services.supervisor is not None:
        sup = services.supervisor.status()
        name = (
            "running"
            if sup.running
            else (
                "blocked" if sup.auto_restart_blocked else ("exited" if sup.died_at else "stopped")
            )
        )
        supervisor = {"state": name, "restarts": sup.restarts}
    return {
        "connected": view.connected,
        "alive": view.alive,
        "controller_heartbeat_age_s": _r(view.controller_heartbeat_age_s),
        "server_heartbeat_age_s": _r(view.server_heartbeat_age_s),
        "state": state,
        "mode": mode,
        "estop_active": state == "ESTOP"
        or (estop_in is not None and estop_in >= 0.5)
        or snap.estop_latched_at is not None,
        "latched_fault": state in ("FAULT", "ESTOP") or bool(bits),
        "faults": faults,
        "timing": timing,
        "supply_pressure_pa": _r(view.value("supply_pressure"), 1),
        "limits": limits,
        "trial": trial,
        "supervisor": supervisor,
    }


def hub_of(websocket: WebSocket) -> StreamHub:
    """The server's one hub (made at the first connection)."""
    state = websocket.app.state
    with _HUB_LOCK:
        hub: StreamHub | None = getattr(state, "stream_hub", None)
        if hub is None:
            services: AppServices = state.services
            trials = _Trials(services)
            hub = StreamHub(
                services.settings.station,
                lambda view: station_state(services, view, trials),
            )
            state.stream_hub = hub
    return hub


async def _refuse(websocket: WebSocket, exc: WebSocketRefusedError) -> None:
    await websocket.accept()
    await websocket.close(code=exc.code, reason=exc.reason)


@router.websocket("/stream")
async def stream(websocket: WebSocket) -> None:
    """Telemetry frames and the station's state (docs/stream.md); any role."""
    try:
        principal = await websocket_principal(websocket)
    except WebSocketRefusedError as exc:
        await _refuse(websocket, exc)
        return
    await websocket.accept()
    _bound_send_buffer(websocket)
    hub = hub_of(websocket)
    client = StreamClient()
    hub.add(client)
    closing: list[tuple[int, str]] = []

    async def send() -> None:
        while True:
            msg = await client.next_message()
            if isinstance(msg, bytes):
                await websocket.send_bytes(msg)
            else:
                await websocket.send_text(msg)

    async def receive() -> None:
        while True:
            got = await websocket.receive()
            if got["type"] == "websocket.disconnect":
                return
            text = got.get("text")
            if text is None:
                client.reply({"type": "error", "detail": "binary messages are not allowed"})
                continue
            try:
                msg = json.loads(text)
            except ValueError:
                client.reply({"type": "error", "detail": "the message is not JSON"})
                continue
            kind = msg.get("type") if isinstance(msg, dict) else None
            if kind == "subscribe":
                try:
                    client.sub = parse_subscribe(msg, [c["name"] for c in hub.hello()["channels"]])
                except ValueError as exc:
                    client.reply({"type": "error", "detail": str(exc)})
            elif kind == "ping":
                client.reply({"type": "pong", "t": msg.get("t"), "server_time_unix_s": time.time()})
            else:
                client.reply(
                    {
                        "type": "error",
                        "detail": f"type {kind!r} is unknown; allowed: subscribe, ping",
                    }
                )

    async def recheck() -> None:
        while True:
            await asyncio.sleep(RECHECK_S)
            try:
                again = await websocket_principal(websocket)
            except WebSocketRefusedError as exc:
                closing.append(
                    (4401, "login expired") if exc.code == 4401 else (exc.code, exc.reason)
                )
                return
            if again.auth_id != principal.auth_id:
                closing.append((4401, "login expired"))
                return

    tasks = [asyncio.create_task(f()) for f in (send, receive, recheck)]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        hub.remove(client)
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, Exception):
                await t
    if closing:
        code, reason = closing[0]
        with contextlib.suppress(Exception):
            await websocket.close(code=code, reason=reason)
