"""The stream's frame encoding, subscriptions and fault sentences, without a server."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from controller.control.safety import Fault, SafetyLimits, SafetyState
from controller.control.station import CHANNELS
from controller.rt.link import TripSnapshot
from server.station.stream import (
    FLAG_DECIMATED,
    HEADER,
    StationView,
    StreamClient,
    TrialContext,
    decode_frame,
    encode_body,
    explain_faults,
    parse_subscribe,
)

NAMES = tuple(n for n, _ in CHANNELS)


def _frame(body: bytes, n: int, c: int, flags: int) -> bytes:
    return HEADER.pack(b"LMS1", 1, flags, 7, 2, n, c, 0, 1.7e9) + body


def test_a_frame_round_trips_with_aligned_blocks() -> None:
    ticks = np.arange(1000, 1017, dtype=np.int64)
    vals = np.random.default_rng(1).normal(size=(17, 3))
    body, n, c, flags = encode_body((5, 0, 9), ticks, vals, 1000.0, None)
    assert (n, c, flags) == (17, 3, 0)
    assert len(body) == 8 + 8 * 17 + 4 * 3 * 17  # index block padded to 8 bytes
    got = decode_frame(_frame(body, n, c, flags))
    assert got["seq"] == 7 and got["dropped"] == 2 and got["epoch_unix_s"] == 1.7e9
    assert got["channels"].tolist() == [5, 0, 9]
    assert np.allclose(got["t_s"], ticks / 1000.0)
    assert np.allclose(got["values"], vals.T.astype(np.float32))


def test_decimation_keeps_min_and_max_per_bucket() -> None:
    ticks = np.arange(100, dtype=np.int64)
    vals = np.stack([np.sin(ticks / 7.0), ticks.astype(float)], axis=1)
    body, n, c, flags = encode_body((0, 1), ticks, vals, 1000.0, 10)
    assert n == 10 and flags & FLAG_DECIMATED
    got = decode_frame(_frame(body, n, c, flags))
    lo, hi = got["values"][:, 0::2], got["values"][:, 1::2]
    assert np.all(lo <= hi)
    assert lo[1].tolist() == [0, 20, 40, 60, 80] and hi[1].tolist() == [19, 39, 59, 79, 99]
    assert got["t_s"][0] == 0.0 and got["t_s"][-1] == pytest.approx(0.099)
    # fewer rows than the limit: no decimation
    _, n2, _, flags2 = encode_body((0,), ticks[:8], vals[:8, :1], 1000.0, 10)
    assert n2 == 8 and flags2 == 0


@pytest.mark.parametrize(
    ("msg", "needle"),
    [
        ({"channels": ["q_q1", "bogus"]}, "channel 'bogus' is unknown"),
        ({"channels": ["q_q1", "q_q1"]}, "'q_q1' is listed twice"),
        ({"channels": []}, "channels []"),
        ({"max_fps": True}, "max_fps True"),
        ({"max_fps": 100}, "max_fps 100 is out of range; allowed: an integer 1..60"),
        ({"max_rows": 1}, "max_rows 1 is out of range"),
        ({"max_rows": 2.5}, "max_rows 2.5"),
    ],
)
def test_bad_subscriptions_name_the_value(msg: dict[str, object], needle: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_subscribe(msg, NAMES)
    assert needle in str(err.value)


def test_a_good_subscription() -> None:
    sub = parse_subscribe({"channels": ["q_q4", "q_q1"], "max_fps": 5, "max_rows": 4}, NAMES)
    assert sub.channels == (NAMES.index("q_q4"), 0) and sub.max_fps == 5 and sub.max_rows == 4
    assert parse_subscribe({}, NAMES).channels is None


def test_a_full_queue_drops_and_counts_then_says_so() -> None:
    asyncio.run(_full_queue())


async def _full_queue() -> None:
    client = StreamClient()
    for _ in range(12):
        client.put_frame(1, 1, 0, 0.0, b"x" * 24)
    assert len(client.frames) == 8 and client.dropped_total == 4
    client.put_state('{"type":"state","seq":1}')
    client.put_state('{"type":"state","seq":2}')  # coalesced: only the newest is kept
    first = await client.next_message()
    assert first == '{"type": "dropped", "frames": 4, "total": 4}'
    assert await client.next_message() == '{"type":"state","seq":2}'
    frame = await client.next_message()
    assert isinstance(frame, bytes) and HEADER.unpack_from(frame)[3] == 1


def test_a_torque_trip_is_explained_with_value_threshold_joint_time_and_block() -> None:
    n = len(NAMES)
    rows = np.zeros((3, n))
    i = NAMES.index
    rows[:, i("safety_state")] = float(SafetyState.RUNNING)
    rows[2, i("safety_state")] = float(SafetyState.FAULT)
    rows[:, i("faults_latched")] = [0, 0, float(Fault.TORQUE_LIMIT)]
    rows[:, i("program_index")] = [12398, 12399, 12400]
    rows[2, i("tau_meas_q4")] = -21.3
    rows[2, i("tau_meas_q1")] = 5.0
    bb = TripSnapshot(trip_tick=50_002, ticks=np.arange(50_000, 50_003), samples=rows)
    view = StationView(
        station="s", connected=True, alive=True, rate_hz=1000.0, names=NAMES,
        newest=rows[2], blackbox=bb,
    )  # fmt: skip
    events = ({"onset_s": 10.0, "duration_s": 5.0, "block_index": 2, "label": "prbs"},)
    trial = TrialContext("t1", SafetyLimits(), events)
    (f,) = explain_faults(view, trial)
    assert f["name"] == "TORQUE_LIMIT" and f["joint"] == "elbow flexion"
    assert f["value"] == pytest.approx(21.3) and f["threshold"] == 20.0 and f["unit"] == "N m"
    assert (
        f["text"] == "elbow flexion torque 21.3 N m > 20 N m limit at 12.4 s of the trial, block 3"
    )
    # Without the trial: the controller's time and the default limits.
    (g,) = explain_faults(view, None)
    assert g["text"] == "elbow flexion torque 21.3 N m > 20 N m limit at 50.0 s controller time"
    assert g["t_s"] == pytest.approx(50.002)
    assert explain_faults(StationView(station="s", connected=True, alive=True), None) == []
