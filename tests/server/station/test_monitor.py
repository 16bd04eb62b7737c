"""The station monitor's reading of the controller's channels and timing figures."""

from __future__ import annotations

import json
import os
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from controller.rt.link import LinkClient
from server.station.monitor import (
    MODES,
    StationLockError,
    _Columns,
    fault_names,
    release_station_lock,
    station_lock_holder,
    station_lock_path,
    take_station_lock,
    timing_of,
)
from tests.server.fake_controller import FakeController


def test_the_real_controllers_channels_are_understood() -> None:
    station = pytest.importorskip("controller.control.station")
    from controller.control.tick import Mode

    names = tuple(name for name, _ in station.CHANNELS)
    cols = _Columns(names)
    assert names[cols.state] == "safety_state" and names[cols.mode] == "mode"
    assert names[cols.faults] == "faults_latched"
    assert names[cols.late_us] == "lateness_us" and names[cols.compute_us] == "compute_us"
    assert tuple(m.name.lower() for m in sorted(Mode)) == MODES


def test_missed_deadlines_are_ticks_more_than_a_period_late() -> None:
    names = ("q1", "lateness_us", "compute_us")
    vals = np.array([[0, 0, 50], [0, 500, 60], [0, 1500, 70], [0, 3000, 80]], dtype=float)
    t = timing_of(names, vals, lost=2, since="test")
    assert (t.samples, t.missed, t.missed_rate, t.lost_samples) == (4, 2, 0.5, 2)
    assert t.late_max_us == 3000 and t.late_p50_us == pytest.approx(1000)
    assert t.compute_max_us == 80
    # A per-tick flag wins over lateness; without either, nothing is claimed.
    flagged = timing_of(("tick_missed",), np.array([[1.0], [0.0], [0.0], [0.0]]), 0, "test")
    assert flagged.missed == 1
    none = timing_of(("q1",), vals[:, :1], 0, "test")
    assert none.missed is None and none.missed_rate is None and none.late_p99_us is None


def test_fault_bits_are_named() -> None:
    from controller.control.safety import Fault

    assert fault_names(int(Fault.ESTOP | Fault.JAM)) == ["ESTOP", "JAM"]
    assert fault_names(0) == []


def _station() -> str:
    return f"lock{uuid.uuid4().hex[:10]}"


def test_the_station_lock_refuses_a_second_server_and_names_the_first(tmp_path: Path) -> None:
    station = _station()
    fd = take_station_lock(station, tmp_path / "first")
    try:
        assert station_lock_holder(station) == os.getpid()
        with pytest.raises(StationLockError) as refused:
            take_station_lock(station, tmp_path / "second")  # another open file: refused too
        text = str(refused.value)
        assert f"station {station!r} is served by another server (pid {os.getpid()}" in text
        assert str((tmp_path / "first").resolve()) in text and "one server per station" in text
    finally:
        release_station_lock(station, fd)
    assert not station_lock_path(station).exists() and station_lock_holder(station) is None
    release_station_lock(station, take_station_lock(station, tmp_path / "second"))


def test_the_station_is_taken_only_from_a_server_that_is_provably_gone(tmp_path: Path) -> None:
    station = _station()
    path = station_lock_path(station)
    # a killed server's record (its lock went with it), naming a process that still runs
    path.write_text(json.dumps({"pid": os.getpid(), "process_start": None, "data_dir": "old"}))
    try:
        with pytest.raises(StationLockError, match=r"previous server .* still runs"):
            take_station_lock(station, tmp_path, exit_wait_s=0.1)
        # the same pid number, but another process (its start time differs): gone
        path.write_text(json.dumps({"pid": os.getpid(), "process_start": -1, "data_dir": "old"}))
        fake = FakeController(station).start()
        try:
            # something without the lock still beats the live controller's heartbeat
            beating = threading.Event()

            def beat() -> None:
                with LinkClient.attach(station) as c:
                    while not beating.is_set():
                        c.beat()
                        time.sleep(0.01)

            t = threading.Thread(target=beat, daemon=True)
            t.start()
            try:
                with pytest.raises(StationLockError, match=r"still beats .* controller \(pid"):
                    take_station_lock(station, tmp_path, exit_wait_s=0.1)
            finally:
                beating.set()
                t.join(timeout=2.0)
            fd = take_station_lock(station, tmp_path, exit_wait_s=0.1)  # now provably gone
            release_station_lock(station, fd)
        finally:
            fake.stop()
    finally:
        path.unlink(missing_ok=True)
