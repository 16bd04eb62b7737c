"""An e-stop pressed while the real controller process of a real ``limpact serve`` is stopped
(SIGSTOP, as a stalled machine stops it) during a trial: the press does everything it can
(ESTOP into the mailbox, the heartbeat withheld until the reset, the press audited) and says so;
the controller is in ESTOP, valves at 0 V, at its first tick after SIGCONT; the heartbeat stays
withheld until an operator resets, and the reset brings it back."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.control.safety import SafetyState
from controller.rt.link import LinkClient
from tests.server.live import LiveServer, prbs_protocol, wait_for

STALL_S = 1.3
# Pressed once the controller's beat is older than the 0.5 s after which the server no longer
# takes it for alive (the case that was answered 409 and sent nothing).
PRESS_AFTER_S = 0.7


@pytest.fixture
def live(tmp_path: Path) -> Iterator[LiveServer]:
    # The VM steals ~20 ms from a core now and then: the trial must reach the stall without a
    # trip of its own (overrun streak 1000, heartbeat 0.3 s, as in test_server_kill.py). Both
    # stay far below the stall, so the test still tells whether the controller stops at once.
    srv = LiveServer(tmp_path, overrun_streak=1000, heartbeat_timeout_s=0.3).start()
    yield srv
    srv.stop()


def _audit_rows(live: LiveServer, action: str) -> list[dict[str, Any]]:
    """The audit rows of ``action``, read from the server's database file."""
    with sqlite3.connect(live.data / "limpact.db") as db:
        got = db.execute(
            "SELECT username, after_json FROM audit_log WHERE action = ? ORDER BY seq", (action,)
        ).fetchall()
    return [{"username": u, "after": json.loads(a or "null")} for u, a in got]


def _beats_still(client: LinkClient, seconds: float) -> bool:
    beats = client.server_beats
    time.sleep(seconds)
    return client.server_beats == beats


def test_an_estop_during_a_controller_stall_stops_it_the_moment_it_runs_again(
    live: LiveServer,
) -> None:
    sid = live.ready_session("STALL-1")
    protocol = live.post("/protocols", json=prbs_protocol("stall", 12.0))
    trial = live.post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
    wait_for(
        lambda: live.api().get(f"/trials/{trial['id']}/progress").json()["percent"] > 10,
        30.0,
        "10 % of the trial",
    )
    pid = live.status()["pid"]
    client = LinkClient.attach(live.station)
    names = client.channel_names
    i_state, i_utc = names.index("safety_state"), names.index("utc_s")
    i_valves = [names.index(f"valve_q{j}") for j in range(1, 5)]
    try:
        got = client.newest()
        assert got is not None and int(got[1][i_state]) == SafetyState.RUNNING
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            last_tick = client.newest()[0]  # type: ignore[index]
            time.sleep(PRESS_AFTER_S)
            r = live.api().post("/status/estop", timeout=10.0)
            press_s = time.monotonic() - t_stop - PRESS_AFTER_S
            body = r.json()
            # the server's beat stops at the press, whatever the controller does
            assert _beats_still(client, 0.2), "the heartbeat goes on after the e-stop"
            time.sleep(max(0.0, t_stop + STALL_S - time.monotonic()))
            withheld_age_s = client.server_heartbeat_age_s()
        finally:
            t_cont_utc = time.time()
            os.kill(pid, signal.SIGCONT)
        assert r.status_code == 202, r.text
        assert body["estop_written"] is True, body
        assert body["heartbeat_withheld"] is True and body["press_recorded"] is True, body
        assert body["delivered"] is False and body["controller_alive"] is False, body
        assert "ESTOP written to the mailbox: yes" in body["detail"]
        assert "heartbeat withheld until the reset: yes" in body["detail"]
        assert "press recorded: yes" in body["detail"]
        assert press_s < 1.0, f"the e-stop answered after {press_s:.3f} s"
        assert withheld_age_s > STALL_S - PRESS_AFTER_S - 0.2

        # the first ticks after SIGCONT, from the ring
        ticks = np.empty(0, dtype=np.int64)
        vals = np.empty((0, len(names)))
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            t, v, _ = client.read_since(last_tick if ticks.size == 0 else int(ticks[-1]))
            ticks, vals = np.concatenate([ticks, t]), np.concatenate([vals, v])
            if ticks.size and (vals[:, i_state] == SafetyState.ESTOP).any():
                break
            time.sleep(0.002)
        states = vals[:, i_state].astype(int)
        assert ticks.size and (states == SafetyState.ESTOP).any(), states[:20]
        k = int(np.argmax(states == SafetyState.ESTOP))
        ticks_to_safe = int(ticks[k] - ticks[0])
        ms_to_safe = (vals[k, i_utc] - t_cont_utc) * 1e3
        print(
            f"\ne-stop during a {STALL_S:g} s stall: answered in {press_s * 1e3:.0f} ms; after "
            f"SIGCONT the controller was in ESTOP at tick +{ticks_to_safe} of its resumed "
            f"loop, {ms_to_safe:.1f} ms after SIGCONT (valves {vals[k, i_valves].tolist()} V)"
        )
        # +0, unless the SIGSTOP caught a tick between its mailbox read and its publication
        # (likelier on a loaded machine): that tick is finished and published first, as it was
        # computed, and the next one, the first to read the mailbox after the stall, is ESTOP
        assert ticks_to_safe <= 1, f"ESTOP at resumed tick +{ticks_to_safe}: {states[: k + 1]}"
        assert ms_to_safe < 100.0
        assert np.all(vals[k, i_valves] == 0.0)
        assert not (states[k:] == SafetyState.RUNNING).any()

        # the trial ends tripped; the press is audited with what was done
        t = wait_for(
            lambda: (
                (x := live.api().get(f"/trials/{trial['id']}").json())["status"] != "running" and x
            ),
            30.0,
            "the end of the trial",
        )
        assert t["status"] == "tripped" and t["faults"] == ["ESTOP"], t
        # the status is the monitor's view, refreshed every 0.1 s (the trial's end is read from
        # the telemetry directly, so it may come first)
        st = wait_for(
            lambda: (x := live.status())["safety_state"] == "ESTOP" and x,
            2.0,
            "the status to show ESTOP",
        )
        assert st["safety_state"] == "ESTOP" and st["heartbeat_withheld"], st
        assert st["estop_acknowledged"] is True and st["estop_latched_at"], st
        rows = _audit_rows(live, "controller.estop")
        assert len(rows) == 1 and rows[0]["username"] == "live", rows
        assert rows[0]["after"]["estop_written"] is True and rows[0]["after"]["delivered"] is False
        # withheld until the reset, also once the controller is in ESTOP
        assert _beats_still(client, 0.5)
        start = live.api().post(f"/sessions/{sid}/trials", json={"protocol_id": protocol["id"]})
        assert start.status_code == 409, start.text

        # the reset releases the latch, then resets the controller (or, if the shoulder sank
        # out of range while unpowered, the return to range does, as in test_server_kill.py)
        beats = client.server_beats
        r = live.api().post("/status/reset-fault", json={"reason": "patient checked"})
        if r.status_code == 409:
            detail = r.json()["detail"]
            assert "range-of-motion stop" in detail and "latch was released" in detail, detail
            live.return_to_range()
        else:
            assert r.status_code == 200 and "latch was released" in r.json()["reason"], r.text
        assert client.server_beats > beats
        wait_for(lambda: not live.status()["heartbeat_withheld"], 5.0, "the heartbeat back")
        assert not _beats_still(client, 0.2)
    finally:
        client.detach()
