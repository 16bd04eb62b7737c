"""Stations of the installation on the wire: the overview (``GET /stations``)."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel

__all__ = ["StationPublic", "StationsPublic"]


class StationPublic(BaseModel):
    """One station as its server last reported it, and whether that server is online.

    ``state`` is ``online`` while the server refreshed the row within ``fresh_within_s``,
    else ``offline`` (``stopped_at`` set: it stopped cleanly). The controller fields are that
    server's view; ``session_id``/``patient_code`` name the session whose trial runs there
    (``trial_id``), else the newest session open at the station."""

    name: str
    state: Literal["online", "offline"]
    this_server: bool
    server_id: str
    host: str
    pid: int
    backend: str
    started_at: dt.datetime
    last_seen_at: dt.datetime
    last_seen_age_s: float
    stopped_at: dt.datetime | None
    controller_alive: bool
    safety_state: str | None
    mode: str | None
    latched_fault: bool
    faults: list[str]
    session_id: str | None
    patient_code: str | None
    trial_id: str | None
    operator_username: str | None


class StationsPublic(BaseModel):
    """Every station known to the database, by name; ``fresh_within_s`` is the liveness
    window (a station not seen for longer is offline)."""

    data: list[StationPublic]
    count: int
    fresh_within_s: float
