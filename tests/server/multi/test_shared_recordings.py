"""Issue 16, defect 3: a recording every station of the installation can reach.

Two real servers on one PostgreSQL: A (with its controller) runs the trials of a session, B
(without a controller) exports that session. The export from B holds every recording of the
session with the checksums A computed; after A's recordings are deleted (its disk "died") the
export from B and A's own results still work, from the database's chunks; a chunk changed in
the database makes the export fail, naming the trial and the chunk.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from collections.abc import Callable
from typing import Any

import psycopg

from server.exports.bids import SESSION_JSON
from tests.server.live import LiveServer, prbs_protocol, wait_for


def _run_trial(a: LiveServer, sid: str, protocol_id: str) -> dict[str, Any]:
    trial = a.start_trial(sid, protocol_id)
    done: dict[str, Any] = wait_for(
        lambda: (
            (t := a.api().get(f"/trials/{trial['id']}").json())["status"]
            not in ("starting", "running")
            and t
        ),
        60.0,
        "the trial's end",
    )
    # a PRBS on a loaded machine may trip; its recording is exported all the same
    assert done["status"] in ("completed", "tripped"), (done["status"], done["reason"])
    assert done["recording_sha256"], done
    # the database copy is made by the server, beside the recording: nothing is lost for it,
    # and the trial says complete only once the database has it all
    assert done["lost_samples"] == 0, done
    return done


def _session_json(bundle: bytes) -> dict[str, Any]:
    with zipfile.ZipFile(io.BytesIO(bundle)) as zf:
        got: dict[str, Any] = json.loads(zf.read(SESSION_JSON))
        return got


def _recordings_in(bundle: bytes) -> list[str]:
    with zipfile.ZipFile(io.BytesIO(bundle)) as zf:
        return sorted(n for n in zf.namelist() if n.endswith("_recording.parquet"))


def test_an_export_from_another_station_holds_every_recording_of_the_session(
    stations: Callable[..., list[LiveServer]], pg_database: str
) -> None:
    a, b = stations(2, controllers=1)
    sid = a.ready_session("SHARED-1")
    protocol = a.post("/protocols", json=prbs_protocol("shared recordings", 2.0))
    trials = [_run_trial(a, sid, protocol["id"]) for _ in range(2)]
    sums = {t["id"]: t["recording_sha256"] for t in trials}
    assert all(sums.values()), trials
    complete = [a.api().get(f"/trials/{t['id']}").json()["recording_complete"] for t in trials]
    assert complete == [True, True], complete

    r = b.api().post(f"/sessions/{sid}/export", json={})
    assert r.status_code == 200, r.text
    meta = _session_json(r.content)
    listed = {t["trial_id"]: t for t in meta["trials"]}
    assert set(listed) == set(sums)
    for tid, want in sums.items():
        assert listed[tid]["in_bundle"], listed[tid]
        assert listed[tid]["recording_sha256"] == want
        assert listed[tid]["recording_source"] == "database", listed[tid]
    assert len(_recordings_in(r.content)) == 2

    # A's disk dies: its recordings are gone; B's export and A's results come from the database
    shutil.rmtree(a.data / "recordings")
    r = b.api().post(f"/sessions/{sid}/export", json={})
    assert r.status_code == 200, r.text
    assert {t["trial_id"]: t["recording_sha256"] for t in _session_json(r.content)["trials"]} == (
        sums
    )
    first = trials[0]["id"]
    sig = a.api().get(f"/trials/{first}/signals", params={"channels": "q"})
    assert sig.status_code == 200, sig.text
    an = a.api().get(f"/trials/{first}/analysis")
    assert an.status_code == 200, an.text
    assert b.api().get(f"/trials/{first}/signals").status_code == 200

    # a chunk changed in the database: the export fails and says which
    with psycopg.connect(pg_database.replace("postgresql+psycopg", "postgresql")) as conn:
        changed = conn.execute(
            "UPDATE recording_chunks SET payload = set_byte(payload, 40, get_byte(payload, 40) # 1)"
            " WHERE trial_id = %s AND seq = 1",
            (first,),
        ).rowcount
    assert changed == 1
    r = b.api().post(f"/sessions/{sid}/export", json={})
    assert r.status_code == 409, r.text
    assert first in r.text and "chunk 1" in r.text, r.text
