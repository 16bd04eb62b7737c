"""Trial recording from the real shared-memory link, crash safety, and the BIDS bundle."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import multiprocessing as mp
import os
import signal
import time
import uuid
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from controller.control.station import CHANNELS
from controller.rt.link import ControllerLink, LinkClient
from server.exports.bids import ExportTrial, export_session
from server.trials.recording import RECORDED_CHANNELS, TrialRecorder, read_recording

NAMES = [n for n, _ in CHANNELS]
UNITS = [u for _, u in CHANNELS]


def _publisher(station: str, n: int, rate_hz: float, ready, out_path: str) -> None:
    """A stand-in controller: the offline simulation's samples, published at ``rate_hz``."""
    import warnings

    warnings.filterwarnings("ignore")
    from controller.sim.runner import build_simulation

    sim = build_simulation(q0_rad=np.deg2rad([20.0, 20.0, -20.0, 60.0]))
    link = ControllerLink.create(station, NAMES, channel_units=UNITS)
    ready.set()
    kept = np.empty((n, len(NAMES)))
    t0 = time.monotonic()
    for i in range(n):
        sim.step()
        link.publish(i, sim.station.sample)
        link.beat(i)
        kept[i] = sim.station.sample
        if rate_hz:
            delay = t0 + (i + 1) / rate_hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    np.save(out_path, kept)
    time.sleep(0.5)  # let the reader drain the last samples
    link.close()


def _recorder(station: str, path: str, ready) -> None:
    client = LinkClient.attach(station, timeout_s=5.0)
    rec = TrialRecorder(client, path, "crash-trial").start()
    ready.set()
    time.sleep(60.0)  # killed long before this
    rec.stop()


@pytest.fixture()
def station() -> str:
    return f"rec-{uuid.uuid4().hex[:10]}"


def _start_publisher(station: str, n: int, rate_hz: float, tmp_path: Path):
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    out = str(tmp_path / "published.npy")
    proc = ctx.Process(target=_publisher, args=(station, n, rate_hz, ready, out))
    proc.start()
    assert ready.wait(60), "publisher did not start"
    return proc, out


def test_recorder_keeps_every_sample_from_the_link(station: str, tmp_path: Path) -> None:
    n = 3000
    proc, published = _start_publisher(station, n, 1000.0, tmp_path)
    client = LinkClient.attach(station, timeout_s=5.0)
    path = tmp_path / "trial.arrows"
    rec = TrialRecorder(
        client, path, "t-1", stop_when=lambda ticks, s: bool(ticks[-1] >= n - 1)
    ).start()
    assert rec.wait(30.0)
    stats = rec.stop()
    proc.join(30)
    assert proc.exitcode == 0
    assert stats.lost == 0 and stats.complete
    assert stats.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    r = read_recording(path)
    assert not r.truncated and r.gaps() == 0
    assert r.ticks[-1] == n - 1
    assert r.n_samples == stats.samples
    truth = np.load(published)
    rows = truth[r.ticks]
    for name in ("q_q1", "tau_meas_q4", "valve_q2", "safety_state", "pressure_a_q3"):
        np.testing.assert_allclose(r.channels[name], rows[:, NAMES.index(name)].astype(np.float32))
    assert r.units["q_q1"] == "rad" and r.units["tau_meas_q4"] == "N m"
    assert set(RECORDED_CHANNELS) == set(r.channels)
    client.detach()


def test_a_recorder_killed_with_sigkill_leaves_a_readable_file(
    station: str, tmp_path: Path
) -> None:
    n = 6000
    proc, _ = _start_publisher(station, n, 1000.0, tmp_path)
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    path = tmp_path / "crash.arrows"
    rproc = ctx.Process(target=_recorder, args=(station, str(path), ready))
    rproc.start()
    assert ready.wait(30)
    time.sleep(1.5)
    client = LinkClient.attach(station, timeout_s=5.0)
    published_at_kill = client.samples_published
    os.kill(rproc.pid, signal.SIGKILL)
    rproc.join(10)
    r = read_recording(path)
    assert r.n_samples > 0 and r.gaps() == 0
    # at most the last second (the recorder drains every 50 ms) is missing
    assert published_at_kill - (r.ticks[-1] + 1) <= 1000
    client.detach()
    proc.join(30)


def test_a_recorder_killed_before_its_first_batch_leaves_an_empty_readable_stream(
    tmp_path: Path,
) -> None:
    class Silent:
        channel_names = tuple(NAMES)

        def read_since(self, tick: int):
            return np.empty(0, dtype=np.int64), np.empty((0, len(NAMES))), 0

    path = tmp_path / "early.arrows"
    rec = TrialRecorder(Silent(), path, "early")  # never started, never stopped: as if killed
    # what a kill -9 leaves is what the OS has: the file as it is on disk now
    copy = tmp_path / "copy.arrows"
    copy.write_bytes(path.read_bytes())
    r = read_recording(copy)
    assert r.n_samples == 0 and r.metadata["trial_id"] == "early"
    rec.stop()


def _fake_recording(tmp_path: Path, n: int = 2500) -> Path:
    class Source:
        channel_names = tuple(NAMES)

        def __init__(self) -> None:
            self.done = False

        def read_since(self, tick: int):
            if self.done:
                return np.empty(0, dtype=np.int64), np.empty((0, len(NAMES))), 0
            self.done = True
            ticks = np.arange(n, dtype=np.int64)
            s = np.zeros((n, len(NAMES)))
            t = ticks / 1000.0
            for j in range(4):
                s[:, NAMES.index(f"q_q{j + 1}")] = 0.5 + 0.1 * np.sin(2 * np.pi * (j + 1) * t)
                s[:, NAMES.index(f"tau_meas_q{j + 1}")] = j + np.cos(t)
            s[:, NAMES.index("utc_s")] = 1.7e9 + t
            return ticks, s, 0

    path = tmp_path / "fake.arrows"
    rec = TrialRecorder(Source(), path, "fake")
    rec.drain_once()
    rec.stop()
    return path


def test_bids_bundle_layout_and_contents(tmp_path: Path) -> None:
    rec_path = _fake_recording(tmp_path)
    seen: list[float] = []
    out = export_session(
        tmp_path / "bundle.zip",
        subject="P-007",
        session="2026-12-12",
        csv=True,
        trials=[
            ExportTrial(
                1,
                "elbow prbs",
                rec_path,
                events=[(0.5, 1.0, "torque_prbs 1.1"), (1.6, 0.7, "rest")],
                metadata={"protocol": "elbow prbs v1"},
            )
        ],
        session_metadata={"operator": "op1", "fit": {"upper_arm_mm": 300}},
        participant={"sex": "F", "year_of_birth": 1958},
        progress=lambda f, m: seen.append(f),
    )
    assert seen[-1] == 1.0 and seen == sorted(seen)
    z = zipfile.ZipFile(out["path"])
    stem = (
        "sub-P007/ses-20261212/motion/sub-P007_ses-20261212_task-elbowprbs_tracksys-LIMPACT_run-1"
    )
    names = set(z.namelist())
    for suffix in ("_motion.tsv", "_channels.tsv", "_motion.json", "_events.tsv"):
        assert stem + suffix in names
    # no header; one column per channels.tsv row
    channels = list(
        csv.DictReader(io.StringIO(z.read(stem + "_channels.tsv").decode()), delimiter="\t")
    )
    assert {"name", "component", "type", "tracked_point", "units"} <= set(channels[0])
    rows = z.read(stem + "_motion.tsv").decode().splitlines()
    assert len(rows) == 2500
    first = [float(x) for x in rows[0].split("\t")]
    assert len(first) == len(channels)
    # joint angles as JNTANG in degrees
    i_q1 = [c["name"] for c in channels].index("q_q1")
    assert channels[i_q1]["type"] == "JNTANG" and channels[i_q1]["units"] == "deg"
    assert first[i_q1] == pytest.approx(np.degrees(0.5), rel=1e-5)
    i_tau = [c["name"] for c in channels].index("tau_meas_q3")
    assert channels[i_tau]["type"] == "MISC" and first[i_tau] == pytest.approx(3.0, rel=1e-5)
    meta = json.loads(z.read(stem + "_motion.json"))
    assert meta["TaskName"] == "elbowprbs" and meta["SamplingFrequency"] == 1000.0
    assert meta["TrackingSystemName"] == "LIMPACT" and meta["SamplesLost"] == 0
    events = z.read(stem + "_events.tsv").decode().splitlines()
    assert events[0] == "onset\tduration\ttrial_type" and len(events) == 3
    # Parquet holds the full-rate data of every recorded channel, unchanged
    src = "sourcedata/sub-P007/ses-20261212/" + stem.split("/")[-1] + "_recording.parquet"
    table = pq.read_table(io.BytesIO(z.read(src)))
    original = read_recording(rec_path)
    np.testing.assert_array_equal(table.column("tick").to_numpy(), original.ticks)
    np.testing.assert_array_equal(table.column("q_q2").to_numpy(), original.channels["q_q2"])
    # with each column's unit and the sampling rate in its metadata
    smeta = table.schema.metadata
    assert smeta[b"sampling_frequency_hz"] == b"1000"
    assert json.loads(smeta[b"units"])["q_q2"] == "rad" == original.units["q_q2"]
    assert table.schema.field("tau_meas_q1").metadata[b"unit"] == b"N m"
    assert table.schema.field("utc_s").metadata[b"unit"] == b"s"
    assert smeta[b"trial_id"] == b"fake"
    assert any(n.endswith("_recording.csv") for n in names)
    # the manifest checks out
    listed = set()
    for line in z.read("MANIFEST.sha256").decode().splitlines():
        digest, name = line.split("  ", 1)
        assert hashlib.sha256(z.read(name)).hexdigest() == digest
        listed.add(name)
    assert listed == names - {"MANIFEST.sha256"}
    assert z.read(".bidsignore") == b"MANIFEST.sha256\n"
    assert json.loads(z.read("sourcedata/session.json"))["operator"] == "op1"
    assert json.loads(z.read("dataset_description.json"))["BIDSVersion"]
