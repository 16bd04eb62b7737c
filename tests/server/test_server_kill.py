"""kill -9 of a live ``limpact serve`` during a trial, for real: the finished trial stays
complete and checksummed, the unfinished one stays readable, loses less than a second and is
closed as interrupted by the next server, which adopts the controller that outlived the first
and runs the next trial on it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from server.trials.recording import read_recording, sha256_file
from tests.server.live import LiveServer, prbs_protocol, wait_for


@pytest.fixture
def live(tmp_path: Path) -> Iterator[LiveServer]:
    # the VM steals ~20 ms from a core now and then: this test is about recording and
    # recovery, not the loop's timing (benchmarks/bench_server_kill.py keeps the default)
    # (0.3 s of heartbeat: the kill still trips it, and 0.5 s of unflushed batch + 0.3 s
    # stays under the 1 s of loss this test allows)
    srv = LiveServer(tmp_path, overrun_streak=1000, heartbeat_timeout_s=0.3).start()
    yield srv
    srv.stop()


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append((int(d.name), cmd))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def _recording(srv: LiveServer, sid: str, tid: str) -> Path:
    return srv.data / "recordings" / sid / f"{tid}.arrows"


def test_a_killed_server_loses_under_a_second_and_the_next_one_carries_on(
    live: LiveServer,
) -> None:
    sid = live.ready_session("KILL-1")
    short = live.post("/protocols", json=prbs_protocol("kill short", 3.0))
    long = live.post("/protocols", json=prbs_protocol("kill long", 12.0))
    first = live.post(f"/sessions/{sid}/trials", json={"protocol_id": short["id"]})
    done = wait_for(
        lambda: (t := live.api().get(f"/trials/{first['id']}").json())["status"] != "running" and t,
        30.0,
        "the first trial",
    )
    assert done["status"] == "completed" and done["lost_samples"] == 0
    second = live.post(f"/sessions/{sid}/trials", json={"protocol_id": long["id"]})
    try:
        wait_for(
            lambda: live.api().get(f"/trials/{second['id']}/progress").json()["percent"] > 30,
            30.0,
            "30 % of the second trial",
        )
    except TimeoutError:
        raise AssertionError(live.api().get(f"/trials/{second['id']}").json()) from None
    controller_pid = live.status()["pid"]
    assert live.proc is not None
    workers = [pid for pid, cmd in _children(live.proc.pid) if "spawn_main" in cmd]
    assert workers, "the server runs its dry-runs in a worker process"
    live.kill()
    wait_for(lambda: not any(_alive(w) for w in workers), 5.0, "the dry-run worker to go")
    live.start()
    st = live.status()
    assert st["pid"] == controller_pid, "the new server must adopt the surviving controller"
    assert st["supervisor"]["running"]
    assert "HEARTBEAT_LOST" in st["faults"]  # it tripped when the heartbeat stopped
    # the finished trial: untouched, complete, checksum still right
    t1 = live.api().get(f"/trials/{first['id']}").json()
    assert t1["status"] == "completed" and t1["recording_complete"]
    assert sha256_file(_recording(live, sid, first["id"])) == t1["recording_sha256"]
    # the unfinished one: closed as interrupted, readable, < 1 s lost, and counted
    t2 = live.api().get(f"/trials/{second['id']}").json()
    assert t2["status"] == "interrupted" and "server stopped" in t2["reason"]
    assert t2["lost_samples"] is not None and 0 <= t2["lost_samples"] < 1000
    rec = read_recording(_recording(live, sid, second["id"]))
    assert rec.n_samples == t2["samples_recorded"] > 3000
    assert rec.gaps() == 0
    assert t2["samples_played"] == t2["samples_recorded"] + t2["lost_samples"] or (
        t2["samples_played"] == t2["n_samples"]
    )
    events = live.api().get(f"/sessions/{sid}/events").json()["data"]
    assert "trial_interrupted" in [e["kind"] for e in events]
    # The next trial runs on the adopted controller. While the power was off the closed valves
    # trapped the oil, but the vane motors leak (docs/plant.md): the shoulder sinks under the
    # arm's weight, about 5 degrees in the seconds a restart takes on this VM, and may leave the
    # patient's range. Then the reset (the creep was recorded in FAULT) or the power-on is
    # refused, naming the joint and the way out, and the operator brings the arm back inside
    # (return to range) before the trial.
    r = live.api().post("/status/reset-fault", json={"reason": "server restarted after a crash"})
    if r.status_code == 409:
        detail = r.json()["detail"]
        assert "range-of-motion stop on q1 (shoulder abduction)" in detail, detail
        assert "return_to_range" in detail, detail
        assert "returning q1" in live.return_to_range()
    else:
        assert r.status_code == 200, r.text
        wait_for(lambda: live.status()["safety_state"] in ("OFF", "IDLE"), 10.0, "the reset")
    r = live.api().post(f"/sessions/{sid}/trials", json={"protocol_id": short["id"]})
    if r.status_code == 409 and "range-of-motion stop" in r.json()["detail"]:
        detail = r.json()["detail"]
        assert "POWER_ON refused" in detail and "on q1 (shoulder abduction)" in detail, detail
        assert "return_to_range" in detail, detail
        listed = live.api().get(f"/sessions/{sid}/trials").json()
        assert [t["id"] for t in listed["data"]] == [first["id"], second["id"]], listed
        assert "returning q1" in live.return_to_range()
        r = live.api().post(f"/sessions/{sid}/trials", json={"protocol_id": short["id"]})
    assert r.status_code == 201, (r.text, live.status(), live.api().get("/status/safety").json())
    third = r.json()
    t3 = wait_for(
        lambda: (t := live.api().get(f"/trials/{third['id']}").json())["status"] != "running" and t,
        30.0,
        "the third trial",
    )
    assert t3["status"] == "completed" and t3["lost_samples"] == 0
    assert t3["run"] == 3


def test_a_second_server_on_the_same_data_directory_is_refused(live: LiveServer) -> None:
    import subprocess
    import sys

    from tests.server.live import ROOT, free_port

    r = subprocess.run(
        [sys.executable, "-m", "server", "serve", "--data-dir", str(live.data),
         "--port", str(free_port()), "--station", live.station],
        cwd=ROOT, env=live.env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr[-2000:]
    assert "another server (pid" in r.stderr and "one server per data directory" in r.stderr
    assert live.status()["alive"]  # the first one and its controller carry on
