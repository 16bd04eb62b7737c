"""The stations of the installation: the overview for every role (read-only).

Each station's server writes its own row (server/station/registry.py); this route reads them
all: online or offline (from the row's liveness), the controller's state as its own server
sees it, who is on it and the session it runs. Nothing here acts on a station: the console of
one station never controls another (docs/stations.md).
"""

from __future__ import annotations

from server.api.deps import ServicesDep, SessionDep, ViewerUser
from server.api.responses import AUTH, UNAVAILABLE, responses
from server.api.routing import api_router
from server.crud import stations as crud
from server.schemas.station import StationsPublic

__all__ = ["router"]

router = api_router(prefix="/stations", tags=["stations"], responses=responses(AUTH, UNAVAILABLE))


@router.get(
    "",
    response_model=StationsPublic,
    summary="Every station of the installation: online or offline, its controller, its session",
)
def list_stations(session: SessionDep, services: ServicesDep, _: ViewerUser) -> StationsPublic:
    rows = crud.station_publics(session=session, this_station=services.station)
    return StationsPublic(data=rows, count=len(rows), fresh_within_s=crud.FRESH_WITHIN_S)
