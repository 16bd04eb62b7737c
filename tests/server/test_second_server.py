"""Two real ``limpact serve`` on different data directories and the same station: the second
is refused (exit 2, naming the server that holds the station) while the first lives, and the
first's trial and controller carry on untouched, its SIGTERM included. Once the first is
provably gone (kill -9: its lock, its process and its heartbeat go), the second adopts the
controller it left."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.rt.link import pid_alive
from tests.server.live import LiveServer, ServerExitedError, prbs_protocol, wait_for


def _server(work: Path, station: str | None = None) -> LiveServer:
    # the VM steals ~20 ms from a core now and then: these tests are about who owns the
    # station, not the loop's timing (as in test_server_kill.py)
    work.mkdir(parents=True, exist_ok=True)
    return LiveServer(work, station=station, overrun_streak=1000, heartbeat_timeout_s=0.3)


def test_a_second_server_on_another_data_directory_is_refused_the_station(
    tmp_path: Path,
) -> None:
    first = _server(tmp_path / "first").start()
    second = _server(tmp_path / "second", station=first.station)
    try:
        assert first.proc is not None
        controller_pid = first.status()["pid"]
        sid = first.ready_session("TWO-1")
        protocol = first.post("/protocols", json=prbs_protocol("two servers", 8.0))
        r = first.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
        if r.status_code == 409 and "return_to_range" in r.json()["detail"]:
            # the shoulder sank out of the patient's range while the start-up kept the power
            # off (docs/plant.md): bring it back first, as an operator would
            first.return_to_range()
            r = first.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
        assert r.status_code == 201, r.text
        trial = r.json()
        with pytest.raises(ServerExitedError) as refused:
            second.start(timeout_s=90.0)
        assert refused.value.code == 2, refused.value.log[-2000:]
        log = refused.value.log
        assert f"station {first.station!r} is served by another server (pid {first.proc.pid}" in log
        assert str(first.data.resolve()) in log and "one server per station" in log
        assert "adopting" not in log
        second.stop()  # its SIGTERM (it is gone already) must not reach the first's controller
        assert pid_alive(controller_pid)
        done = wait_for(
            lambda: (
                (t := first.api().get(f"/trials/{trial['id']}").json())["status"] != "running" and t
            ),
            60.0,
            "the first server's trial",
        )
        assert done["status"] == "completed" and done["lost_samples"] == 0, done
        st = first.status()
        assert st["alive"] and st["pid"] == controller_pid and st["faults"] == [], st
        assert st["supervisor"]["running"] and st["supervisor"]["pid"] == controller_pid
    finally:
        second.stop()
        first.stop()


def test_once_the_first_server_is_gone_the_second_adopts_its_controller(tmp_path: Path) -> None:
    first = _server(tmp_path / "first").start()
    second = _server(tmp_path / "second", station=first.station)
    try:
        controller_pid = first.status()["pid"]
        first.kill()  # kill -9: the station's lock goes with the process
        second.start()
        st = second.status()
        assert st["pid"] == controller_pid and st["supervisor"]["running"], st
        log = (second.work / "server.log").read_text(errors="replace")
        assert "is gone: lock free, process gone, no heartbeat" in log
        assert "adopting it" in log
        # the adopter stops the controller with itself (SIGTERM, as its own child)
        second.stop()
        wait_for(lambda: not pid_alive(controller_pid), 10.0, "the adopted controller to stop")
    finally:
        second.stop()
        first.stop()
