"""The results API on real recorded trials (the app's supervised simulated controller): the
signals, decimated and zoomed, checked against the recording read directly; the frequency
response of a PRBS trial; the tracking errors of a stretch trial, checked by hand."""

from __future__ import annotations

import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.db.models import Trial
from server.trials.recording import Recording, read_recording
from tests.server.conftest import Api, make_settings
from tests.server.test_protocols_api import STRETCH
from tests.server.test_trials_api import _finish, _protocol, _ready_session, _start, live_stack

#: An elbow PRBS whose whole periods the analysis averages: 10 bits of 1 ms (1.023 s period),
#: 8 periods, 0.1 s fades (the first and last period carry a fade and are left out).
PRBS_FRF: dict[str, Any] = {
    "name": "elbow prbs frf",
    "blocks": [
        {
            "kind": "torque_prbs",
            "joints": ["q4"],
            "amplitude_nm": 3.0,
            "prbs_bits": 10,
            "bit_period_s": 0.001,
            "periods": 8,
            "fade_in_s": 0.1,
            "fade_out_s": 0.1,
        }
    ],
}


@dataclass
class Recorded:
    api: Api
    prbs: dict[str, Any]
    stretch: dict[str, Any]

    def recording(self, trial: dict[str, Any]) -> Recording:
        with self.api.services.db.reader() as s:
            row = s.get(Trial, trial["id"])
            assert row is not None
            return read_recording(Path(self.api.services.settings.data_dir) / row.recording_path)

    def get(self, path: str, role: str = "viewer", **params: Any) -> Any:
        return self.api.client.get(f"/api/v1{path}", params=params, headers=self.api.as_role(role))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[Recorded]:
    """One server, one PRBS trial and one position (stretch) trial, both completed."""
    work = tmp_path_factory.mktemp("results")
    db = work / "limpact.db"
    shutil.copy(sqlite_template, db)
    settings = make_settings(work / "data", f"sqlite:///{db}")
    with live_stack(settings) as api:
        s = _ready_session(api)
        prbs = _finish(api, _start(api, s["id"], _protocol(api, PRBS_FRF)["id"]).json()["id"])
        assert prbs["status"] == "completed", prbs
        stretch = _finish(api, _start(api, s["id"], _protocol(api, STRETCH)["id"]).json()["id"])
        assert stretch["status"] == "completed", stretch
        yield Recorded(api, prbs, stretch)


def test_a_small_window_comes_back_at_full_resolution(recorded: Recorded) -> None:
    rec = recorded.recording(recorded.prbs)
    t = (rec.ticks - rec.ticks[0]) * 1e-3
    r = recorded.get(
        f"/trials/{recorded.prbs['id']}/signals",
        channels="tau_meas_q4,q",
        t0_s=2.0,
        t1_s=2.5,
        max_points=2000,
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert not body["decimated"]
    sel = (t >= 2.0 - 1e-9) & (t <= 2.5 + 1e-9)
    assert body["rows_total"] == int(sel.sum()) == len(body["t_s"]) == 501
    assert list(body["channels"]) == ["tau_meas_q4", "q_q1", "q_q2", "q_q3", "q_q4"]
    assert body["channels"]["tau_meas_q4"]["unit"] == "N m"
    np.testing.assert_allclose(body["t_s"], t[sel], atol=1e-6)
    np.testing.assert_allclose(
        body["channels"]["tau_meas_q4"]["values"], rec.channels["tau_meas_q4"][sel], atol=1e-5
    )
    np.testing.assert_allclose(
        body["channels"]["q_q4"]["values"], rec.channels["q_q4"][sel], atol=1e-6
    )


def test_decimation_keeps_the_min_and_max_of_every_bucket(recorded: Recorded) -> None:
    rec = recorded.recording(recorded.prbs)
    t = (rec.ticks - rec.ticks[0]) * 1e-3
    r = recorded.get(
        f"/trials/{recorded.prbs['id']}/signals", channels="tau_meas_q4,tau_ref_q4", max_points=500
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["decimated"] and body["rows_total"] == rec.n_samples
    ts = np.asarray(body["t_s"])
    assert ts.size <= 500 and ts.size % 2 == 0
    assert ts[0] == 0.0 and ts[-1] == pytest.approx(t[-1], abs=1e-6)
    for name in ("tau_meas_q4", "tau_ref_q4"):
        raw = rec.channels[name].astype(np.float64)
        got = np.asarray(body["channels"][name]["values"])
        assert got.min() == pytest.approx(raw.min(), abs=1e-5)
        assert got.max() == pytest.approx(raw.max(), abs=1e-5)
        for b in range(ts.size // 2):
            a, z = ts[2 * b], ts[2 * b + 1]
            bucket = raw[(t >= a - 1e-9) & (t <= z + 1e-9)]
            pair = got[2 * b : 2 * b + 2]
            assert pair.min() == pytest.approx(bucket.min(), abs=1e-5), (name, b)
            assert pair.max() == pytest.approx(bucket.max(), abs=1e-5), (name, b)
        # every sample is in exactly one bucket
    starts, ends = ts[0::2], ts[1::2]
    assert np.all(starts[1:] - ends[:-1] == pytest.approx(1e-3, abs=1e-6))


def test_bad_signal_requests_are_refused_naming_the_value(recorded: Recorded) -> None:
    tid = recorded.prbs["id"]
    r = recorded.get(f"/trials/{tid}/signals", channels="tau_meas_q4,torque_q9")
    assert r.status_code == 422
    item = r.json()["detail"][0]
    assert item["field"] == "query.channels" and "'torque_q9'" in item["msg"]
    assert "tau_meas_q4" in item["msg"]  # the allowed ones
    r = recorded.get(f"/trials/{tid}/signals", t0_s=3.0, t1_s=2.0)
    assert r.status_code == 422 and "t1_s=2.0" in r.json()["detail"][0]["msg"]
    r = recorded.get(f"/trials/{tid}/signals", t0_s=-1.0)
    assert r.status_code == 422 and "t0_s=-1.0" in r.json()["detail"][0]["msg"]
    r = recorded.get(f"/trials/{tid}/signals", t1_s=1e6)
    assert r.status_code == 422 and "allowed" in r.json()["detail"][0]["msg"]
    r = recorded.get(f"/trials/{tid}/signals", max_points=3)
    assert r.status_code == 422
    assert recorded.get(f"/trials/{uuid.uuid4()}/signals").status_code == 404
    assert recorded.get(f"/trials/{uuid.uuid4()}/analysis").status_code == 404


def test_a_trial_without_its_recording_is_a_conflict_saying_why(recorded: Recorded) -> None:
    api = recorded.api
    with api.services.db.writer() as s:
        src = s.get(Trial, recorded.prbs["id"])
        assert src is not None
        row = Trial(
            session_id=src.session_id,
            protocol_id=src.protocol_id,
            run=99,
            status="failed",
            reason="the controller refused the program",
            faults=[],
            started_by=src.started_by,
            seed=0,
            mode="torque",
            limits={},
            events=[],
            n_samples=100,
            recording_path="",
            recording_complete=False,
        )
        s.add(row)
        s.flush()
        tid = row.id
        broken = Trial(
            **{
                c: getattr(row, c)
                for c in ("session_id", "protocol_id", "started_by", "seed", "mode", "limits")
            },
            run=100,
            status="interrupted",
            reason="server stopped",
            faults=[],
            events=[],
            n_samples=100,
            recording_path="recordings/garbage.arrows",
            recording_complete=False,
            samples_recorded=10,
        )
        s.add(broken)
        s.commit()
        bid = broken.id
    garbage = Path(api.services.settings.data_dir) / "recordings" / "garbage.arrows"
    garbage.write_bytes(b"not an arrow stream")
    for what in ("signals", "analysis"):
        r = recorded.get(f"/trials/{tid}/{what}")
        assert r.status_code == 409, r.text
        assert "has no recording" in r.json()["detail"]
        assert "the controller refused the program" in r.json()["detail"]
        r = recorded.get(f"/trials/{bid}/{what}")
        assert r.status_code == 409, r.text
        assert "cannot be read" in r.json()["detail"]


def test_the_prbs_frequency_response_shows_a_torque_loop_that_tracks(recorded: Recorded) -> None:
    r = recorded.get(f"/trials/{recorded.prbs['id']}/analysis")
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["kind"] == "frequency_response" and a["protocol_kind"] == "torque"
    (frf,) = a["frequency_responses"]
    assert frf["joint"] == "q4" and frf["method"] == "periodic"
    assert frf["segments"] == 5  # 8 periods, less the two with fades and the first of the rest
    f = np.asarray(frf["freqs_hz"])
    gain = np.asarray(frf["gain_db"])
    coh = np.asarray(frf["coherence"])
    assert frf["band_hz"][0] == pytest.approx(1 / 1.023, rel=1e-3)
    assert np.all(np.diff(f) > 0) and f[-1] <= 500.0
    # the identified band: up to the -3 dB bandwidth, the loop tracks its reference
    bw = frf["bandwidth_3db_hz"]
    assert bw is not None and 10.0 < bw < 500.0, frf
    band = f <= bw
    assert np.all(coh[band] > 0.8), coh[band]
    # On the free simulated arm (not the paper's locked motor) the arm's motion takes a few dB
    # off the delivered torque between 1 and 10 Hz (at a coherence of 1: the loop's real
    # response, not noise), with one dip, -15.2 dB at 6.8 Hz: the exoskeleton's
    # forearm on its series spring (9.7 Hz alone) against a loop whose command reaches the
    # valve one tick late (the DAQ's output latch; -6 dB without it). On average it tracks.
    assert abs(frf["low_frequency_gain_db"]) < 4.0
    low = f < 20.0
    g = gain[low]
    dip = int(np.argmin(g))
    assert abs(float(np.mean(g))) < 3.0, g
    assert 4.0 < f[low][dip] < 10.0 and g[dip] > -18.0, (f[low][dip], g)
    assert np.all(np.abs(np.delete(g, dip)) < 7.0), g
    assert frf["bandwidth_90deg_hz"] is not None
    print(
        f"free-arm elbow PRBS: -3 dB {bw:.1f} Hz, -90 deg {frf['bandwidth_90deg_hz']:.1f} Hz, "
        f"gain {frf['low_frequency_gain_db']:.1f} dB at the lowest line, dip {g[dip]:.1f} dB at "
        f"{f[low][dip]:.1f} Hz, coherence >= {coh[band].min():.2f} up to the -3 dB bandwidth"
    )
    # the second request is answered from the cache
    again = recorded.get(f"/trials/{recorded.prbs['id']}/analysis").json()
    assert again["cached"] and again["frequency_responses"] == a["frequency_responses"]


def test_the_tracking_error_of_a_stretch_is_the_one_computed_by_hand(recorded: Recorded) -> None:
    r = recorded.get(f"/trials/{recorded.stretch['id']}/analysis")
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["kind"] == "tracking" and a["protocol_kind"] == "position"
    rec = recorded.recording(recorded.stretch)
    # the samples of the program: where the program index moved on (sample k at index k + 1)
    idx = rec.channels["program_index"].astype(np.int64)
    played = (idx >= 1) & (idx != np.concatenate([[0], idx[:-1]]))
    assert played.sum() == recorded.stretch["n_samples"] == a["samples_played"]
    by_joint = {j["joint"]: j for j in a["tracking"]}
    assert by_joint["q4"]["perturbed"] and not by_joint["q1"]["perturbed"]
    for j in range(1, 5):
        err = rec.channels[f"ref_q_q{j}"][played].astype(np.float64) - rec.channels[f"q_q{j}"][
            played
        ].astype(np.float64)
        got = by_joint[f"q{j}"]
        assert got["rms_error_rad"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
        assert got["max_error_rad"] == pytest.approx(np.max(np.abs(err)), rel=1e-9)
    # the stretch moves the elbow 20 deg: its error is real but small
    assert 1e-4 < by_joint["q4"]["rms_error_rad"] < 0.05


def test_the_finished_trials_are_listed_newest_first(recorded: Recorded) -> None:
    r = recorded.get("/trials")
    assert r.status_code == 200, r.text
    ids = [t["id"] for t in r.json()["data"]]
    assert ids.index(recorded.stretch["id"]) < ids.index(recorded.prbs["id"])
    r = recorded.get("/trials", status="running")
    assert r.status_code == 200 and r.json()["count"] == 0
    r = recorded.get("/trials", status="finished")
    assert r.status_code == 422 and "completed" in r.text


def test_the_analysis_of_a_long_prbs_trial_takes_under_a_second(recorded: Recorded) -> None:
    """A 60 s recording: the real one's samples repeated (its program index too, renumbered),
    analysed as a PRBS trial of 58 periods."""
    from controller.protocols.protocol import Block, BlockKind, Protocol
    from server.trials import analysis
    from server.trials.recording import RECORDED_CHANNELS, TrialRecorder

    rec = recorded.recording(recorded.prbs)
    period = 1023
    reps = 60_000 // rec.n_samples + 1
    n = reps * rec.n_samples

    class Source:
        channel_names = ("utc_s", *RECORDED_CHANNELS)

        def __init__(self) -> None:
            cols = [np.tile(rec.utc_s, reps)]
            for c in RECORDED_CHANNELS:
                cols.append(np.tile(rec.channels[c].astype(np.float64), reps))
            self.samples = np.column_stack(cols)
            self.samples[:, 1 + RECORDED_CHANNELS.index("program_index")] = np.arange(1, n + 1)
            self.done = False

        def read_since(self, tick: int) -> tuple[np.ndarray, np.ndarray, int]:
            if self.done:
                return np.zeros(0, dtype=np.int64), np.zeros((0, self.samples.shape[1])), 0
            self.done = True
            return np.arange(n, dtype=np.int64), self.samples, 0

    path = Path(recorded.api.services.settings.data_dir) / "long.arrows"
    writer = TrialRecorder(Source(), path, "long", batch_samples=10_000)
    writer.drain_once()
    writer.stop()
    block = Block(
        BlockKind.TORQUE_PRBS, joints=(4,), amplitude=3.0, prbs_bits=10, bit_period_s=0.001,
        periods=58,
    )  # fmt: skip
    events = [{"onset_s": 0.0, "duration_s": 58 * period * 1e-3, "block_index": 0}]
    started = time.perf_counter()
    got = analysis.analyse(
        path,
        trial_id="long",
        protocol=Protocol("long", (block,)),
        mode="torque",
        n_program=n,
        events=events,
    )
    took = time.perf_counter() - started
    print(f"analysis of a {n / 1000:.0f} s recording: {took:.3f} s")
    assert got["kind"] == "frequency_response" and got["frequency_responses"][0]["segments"] == 57
    assert took < 1.0
