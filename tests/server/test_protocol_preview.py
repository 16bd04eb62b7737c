"""The protocol preview: the reference a protocol would play, decimated for a plot, with the
device's limits; nothing stored, open to viewers, every problem a 422 at its field."""

from __future__ import annotations

import copy
from typing import Any

from sqlalchemy import func, select

from server.db.models import Protocol
from tests.server.conftest import Api

PRBS: dict[str, Any] = {
    "name": "preview prbs",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q4"],
            "amplitude_nm": 3.0,
            "prbs_bits": 10,
            "bit_period_s": 0.01,
            "periods": 2,
            "repetitions": 2,
            "rest_after_s": 1.0,
        }
    ],
}
STRETCH: dict[str, Any] = {
    "name": "preview stretch",
    "blocks": [
        {
            "kind": "ramp_and_hold",
            "joints": ["q4"],
            "amplitude_deg": 20.0,
            "velocity_deg_s": 100.0,
            "hold_s": 0.5,
        }
    ],
    "start_pose_deg": [20.0, 20.0, 0.0, 80.0],
}


def _count(api: Api) -> int:
    with api.services.db.reader() as s:
        return int(s.execute(select(func.count()).select_from(Protocol)).scalar_one())


def _preview(api: Api, body: dict[str, Any], role: str = "viewer") -> Any:
    return api.client.post("/api/v1/protocols/preview", json=body, headers=api.as_role(role))


def test_a_long_torque_protocol_is_decimated_and_keeps_its_peaks(api: Api) -> None:
    before = _count(api)
    r = _preview(api, PRBS)
    assert r.status_code == 200, r.text
    p = r.json()
    assert p["kind"] == "torque"
    # 2 repetitions x 2 periods x 1023 bits x 10 ms plus rests: far more than 2000 samples
    assert p["duration_s"] > 2 * 2 * 1023 * 0.01
    assert p["duration_s"] * p["sample_rate_hz"] > 2000
    assert 1000 <= p["points"] <= 2000
    assert len(p["t_s"]) == p["points"]
    assert p["t_s"] == sorted(p["t_s"]) and p["t_s"][-1] <= p["duration_s"]
    q4 = next(j for j in p["joints"] if j["joint"] == "q4")
    assert len(q4["torque_nm"]) == len(q4["angle_deg"]) == p["points"]
    # the PRBS levels +/- 3 N m survive the decimation exactly
    assert max(q4["torque_nm"]) == 3.0 and min(q4["torque_nm"]) == -3.0
    q1 = next(j for j in p["joints"] if j["joint"] == "q1")
    assert set(q1["torque_nm"]) == {0.0}  # only the elbow is perturbed
    assert q4["torque_limit_nm"] == 36.0
    assert (q4["rom_min_deg"], q4["rom_max_deg"]) == (0.0, 135.0)
    assert _count(api) == before  # nothing stored


def test_a_position_protocol_previews_its_angles_in_degrees(api: Api) -> None:
    r = _preview(api, STRETCH)
    assert r.status_code == 200, r.text
    p = r.json()
    assert p["kind"] == "position"
    assert p["points"] <= 2000
    q4 = next(j for j in p["joints"] if j["joint"] == "q4")
    # starts at the start pose (80 deg) and stretches by 20 deg
    assert abs(q4["angle_deg"][0] - 80.0) < 1e-6
    assert abs(max(q4["angle_deg"]) - 100.0) < 1e-3
    q2 = next(j for j in p["joints"] if j["joint"] == "q2")
    assert max(q2["angle_deg"]) - min(q2["angle_deg"]) < 1e-9  # held where it starts


def test_a_bad_amplitude_is_a_422_at_its_field(api: Api) -> None:
    body = copy.deepcopy(PRBS)
    body["blocks"][0]["amplitude_nm"] = 50.0
    r = _preview(api, body)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert [d["loc"] for d in detail] == [["body", "blocks", 0, "amplitude_nm"]]
    assert "N m" in detail[0]["ctx"]["allowed"]


def test_the_preview_needs_a_login(api: Api) -> None:
    r = api.client.post("/api/v1/protocols/preview", json=PRBS)
    assert r.status_code == 401
