"""The 3D view's scene: replay a trial's recording, or go back to the live station.

``POST /api/v1/trials/{trial_id}/replay`` and ``POST /api/v1/viewer/live`` (any logged-in
role: they change only what the 3D view shows, for everyone who watches it), and
``GET /api/v1/viewer`` (what it shows now). The view itself is ``/viewer/``
(server/console/viewer.py, docs/viewer.md).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import Request
from pydantic import BaseModel, Field

from server.api.deps import ViewerUser
from server.api.responses import AUTH, NOT_FOUND, UNAVAILABLE, responses
from server.api.routing import api_router
from server.core.errors import NotFoundError, UnavailableError

if TYPE_CHECKING:  # the app puts it there (server/app.py): no import of the console layer
    from server.console.viewer import ViewerProcess

__all__ = ["ViewerScenePublic", "router"]

router = api_router(tags=["viewer"])


class ViewerScenePublic(BaseModel):
    """What the 3D view shows."""

    mode: str = Field(description="live or replay", examples=["replay"])
    title: str = Field(description="the caption of the view", examples=["replay: trial run 2"])
    upper_arm_m: float = Field(description="upper-arm segment length (m)", examples=[0.3])
    forearm_m: float = Field(description="forearm segment length (m)", examples=[0.22])
    patient_rom_rad: list[list[float]] = Field(
        description="the patient's limits, [min, max] per joint q1..q4 (rad)"
    )
    viewer_pid: int | None = Field(description="pid of the viewer process", examples=[4242])


def _viewer(request: Request) -> ViewerProcess:
    viewer: ViewerProcess | None = getattr(request.app.state, "viewer", None)
    if viewer is None:
        raise UnavailableError("the 3D view is off on this server (limpact serve --no-viewer)")
    return viewer


def _public(viewer: ViewerProcess) -> ViewerScenePublic:
    s = viewer.scene
    return ViewerScenePublic(
        mode=s.mode,
        title=s.title,
        upper_arm_m=s.upper_arm_m,
        forearm_m=s.forearm_m,
        patient_rom_rad=[list(r) for r in s.patient_rom_rad],
        viewer_pid=viewer.pid,
    )


@router.get(
    "/viewer",
    response_model=ViewerScenePublic,
    responses=responses(AUTH, UNAVAILABLE),
    summary="What the 3D view shows (any role)",
)
def viewer_scene(request: Request, user: ViewerUser) -> ViewerScenePublic:
    return _public(_viewer(request))


@router.post(
    "/trials/{trial_id}/replay",
    response_model=ViewerScenePublic,
    responses=responses(AUTH, NOT_FOUND, UNAVAILABLE),
    summary="Replay a trial's recording in the 3D view (any role)",
)
def replay_trial(trial_id: str, request: Request, user: ViewerUser) -> ViewerScenePublic:
    """Switch the 3D view to the recording of ``trial_id`` (404 if it has none)."""
    viewer = _viewer(request)
    try:
        viewer.replay(trial_id)
    except LookupError as exc:
        raise NotFoundError(str(exc)) from None
    return _public(viewer)


@router.post(
    "/viewer/live",
    response_model=ViewerScenePublic,
    responses=responses(AUTH, UNAVAILABLE),
    summary="Show the live station in the 3D view (any role)",
)
def viewer_live(request: Request, user: ViewerUser) -> ViewerScenePublic:
    viewer = _viewer(request)
    viewer.live()
    return _public(viewer)
