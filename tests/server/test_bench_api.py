"""The API benchmark's own arithmetic: how it files samples into blocks, interleaves idle and
load, and what its ratio and interval say. A benchmark that misfiles a stall or divides by zero
would report a target met or missed on figures it never measured."""

from __future__ import annotations

import asyncio
import math
import os
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.rt.link import ControllerLink, segment_path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

from bench_api import RingReader, _load, _ratio, block_schedule, ratio_interval

CHANNELS = ("q1", "lateness_us")


@pytest.fixture
def link() -> Iterator[ControllerLink]:
    station = f"b{os.getpid()}-{uuid.uuid4().hex[:10]}"
    ctrl = ControllerLink.create(station, CHANNELS)
    yield ctrl
    ctrl.close()
    path = segment_path(station)
    if path.exists():
        path.unlink()


def _publish(ctrl: ControllerLink, ticks: range, late_us: float) -> None:
    for t in ticks:
        ctrl.publish(t, np.array([0.0, late_us]))


def test_schedule_interleaves_pairs_and_alternates_their_order() -> None:
    sched = block_schedule(5)
    assert len(sched) == 10
    for k in range(5):
        pair = sched[2 * k : 2 * k + 2]
        assert {kind for kind, _ in pair} == {"idle", "load"}
        assert {n for _, n in pair} == {k}
    firsts = [sched[2 * k][0] for k in range(5)]
    assert firsts == ["idle", "load", "idle", "load", "idle"]


def test_ratio_of_rates_and_its_edge_cases() -> None:
    assert _ratio(20, 1000, 10, 1000) == pytest.approx(2.0)
    assert _ratio(10, 2000, 10, 1000) == pytest.approx(0.5)  # rates, not counts
    assert _ratio(0, 1000, 0, 1000) == 1.0
    assert math.isinf(_ratio(3, 1000, 0, 1000))
    assert _ratio(0, 1000, 5, 1000) == 0.0


def test_interval_is_tight_when_every_pair_agrees_and_wide_when_one_pair_decides() -> None:
    idle = np.array([[10.0, 1000.0]] * 8)
    assert ratio_interval(idle, idle.copy()) == pytest.approx((1.0, 1.0))
    twice = idle.copy()
    twice[:, 0] *= 2
    assert ratio_interval(idle, twice) == pytest.approx((2.0, 2.0))
    # All the stalls of the load blocks fell in one block: the point ratio is 1.5, but the
    # interval must show that it rests on a single pair.
    idle = np.array([[4.0, 1000.0]] * 8)
    load = np.array([[0.0, 1000.0]] * 7 + [[48.0, 1000.0]])
    point = _ratio(load[:, 0].sum(), load[:, 1].sum(), idle[:, 0].sum(), idle[:, 1].sum())
    lo, hi = ratio_interval(idle, load)
    assert point == pytest.approx(1.5)
    assert lo < 1.0 < point < hi


def test_interval_has_no_nan_when_some_draws_have_no_idle_miss() -> None:
    # One idle block with a stall, one load block with a smaller one: many resamples leave
    # the idle side without a miss while the load side has one (ratio inf). The bounds must
    # stay numbers that say so, not NaN from interpolating between inf draws.
    idle = np.array([[9.0, 3000.0]] + [[0.0, 3000.0]] * 19)
    load = np.array([[0.0, 3000.0]] * 18 + [[2.0, 3000.0], [0.0, 3000.0]])
    lo, hi = ratio_interval(idle, load)
    assert not math.isnan(lo) and not math.isnan(hi)
    assert lo == 0.0
    assert math.isinf(hi)


def test_reader_files_samples_by_tick_into_the_phase_that_was_current(
    link: ControllerLink,
) -> None:
    reader = RingReader(link.station)
    try:
        reader.start()
        _publish(link, range(0, 100), 0.0)
        reader.phase = "idle-0"
        _publish(link, range(100, 300), 0.0)
        reader.phase = "load-0"  # marks tick 300 as the first of the load block
        _publish(link, range(300, 400), 5000.0)  # one stall: 100 late ticks in a row
        _publish(link, range(400, 500), 0.0)
        reader.phase = "idle-1"
        _publish(link, range(500, 550), 2000.0)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            segs = reader.segments()
            if sum(v.shape[0] for _, v, _ in segs) >= 550:
                break
            time.sleep(0.05)
    finally:
        reader.stop()
        reader.client.detach()
    names = [(name, v.shape[0]) for name, v, _ in reader.segments()]
    assert names == [("warmup", 100), ("idle-0", 200), ("load-0", 200), ("idle-1", 50)]
    idle, load = reader.timing("idle"), reader.timing("load")
    assert (idle.samples, idle.missed) == (250, 50)
    assert (load.samples, load.missed) == (200, 100)
    assert reader.bursts("load") == "1 stall(s), longest 100 ticks, worst lateness 5.0 ms"
    assert reader.bursts("idle").startswith("1 stall(s), longest 50 ticks")


_RUN_OUTPUT = """\
controller: real controller (limpact controller --backend sim); alive: True
load: 12000 requests in 60 s of load blocks = 200.0 req/s (target 200); status codes {{200: 12000}}; errors {errors}
latency ms: p50 3.33  p90 5.24  p99 {p99}  max 43.57  (target p99 <= 25)
server CPU idle 3.0 % of a core; CPU per request: server {cpu} ms, load generator 0.38 ms; load average 0.6 on 2 CPUs
controller missed deadlines, idle: 0 of 60038 ticks = 0.0000 %; lateness p99 3 us; no stalls; per block: 0
missed-deadline rate ratio load/idle: {ratio} (95 % interval over the 20 pairs 0.00-1.00); target no worse: {verdict}
targets met
"""  # noqa: E501 - bench_api.py's lines as it prints them


def _run_text(p99: float, cpu: float = 2.5, errors: int = 0, ratio: str = "0.50",
              verdict: str = "met (no worse under load)") -> str:  # fmt: skip
    return _RUN_OUTPUT.format(p99=p99, cpu=cpu, errors=errors, ratio=ratio, verdict=verdict)


def test_the_runs_script_reads_each_runs_figures_and_judges_the_median_run() -> None:
    from bench_api_runs import parse_run, summary

    run = parse_run(_run_text(8.14, cpu=2.44))
    assert (run.requests, run.rate, run.errors, run.p99_ms, run.server_cpu_ms) == (
        12000, 200.0, 0, 8.14, 2.44
    )  # fmt: skip
    assert run.ratio == 0.5 and run.rate_met
    # 3 of 5 runs meet p99 <= 25: the median run does
    runs = [parse_run(_run_text(p)) for p in (7.7, 76.5, 16.0, 24.3, 107.4)]
    lines, ok = summary(runs)
    assert ok and "p99 24.30 ms" in lines[0] and "met in 3 of 5 runs" in lines[0]
    # 2 of 5: it does not
    runs = [parse_run(_run_text(p)) for p in (7.7, 76.5, 26.0, 24.3, 107.4)]
    lines, ok = summary(runs)
    assert not ok and "p99 26.00 ms" in lines[0] and lines[-1].startswith("TARGET MISSED")
    # one run with an error, or one worse under load beyond the noise, fails the whole
    runs = [parse_run(_run_text(8.0)) for _ in range(3)]
    assert summary(runs)[1]
    errored = [*runs[:2], parse_run(_run_text(8.0, errors=1))]
    lines, ok = summary(errored)
    assert not ok and "runs [3] had errors" in lines[1]
    worse = [*runs[:2], parse_run(_run_text(8.0, ratio="4.00", verdict="NOT MET (worse)"))]
    lines, ok = summary(worse)
    assert not ok and "beyond the noise in runs [3]" in lines[2]


def test_the_runs_script_names_the_line_a_run_did_not_print() -> None:
    from bench_api_runs import parse_run

    text = _run_text(8.0).replace("latency ms:", "lat:")
    with pytest.raises(ValueError, match="no latency line"):
        parse_run(text)
    no_controller = "\n".join(line for line in _run_text(8.0).splitlines() if "ratio" not in line)
    run = parse_run(no_controller)
    assert run.ratio is None and run.ratio_verdict == "not measured"


def test_the_load_sends_its_writes_as_well_formed_posts_beside_the_reads() -> None:
    """The generator's hand-made HTTP: reads at their rate and, with ``writes_per_s``, session
    notes as POSTs whose body arrives whole (a wrong Content-Length would hang or garble it)."""
    seen: list[tuple[str, str, bytes]] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                lines = head.decode().split("\r\n")
                method, path, _ = lines[0].split(" ")
                length = 0
                for line in lines[1:]:
                    if line.lower().startswith("content-length:"):
                        length = int(line.split(":")[1])
                body = await reader.readexactly(length)
                seen.append((method, path, body))
                code = b"201 Created" if method == "POST" else b"200 OK"
                writer.write(b"HTTP/1.1 " + code + b"\r\nContent-Length: 2\r\n\r\n{}")
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()

    async def run() -> tuple[list[float], int, dict[int, int], list[float]]:
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        writes: list[float] = []
        ids = {"patients": ["p1"], "sessions": ["s1", "s2"]}
        async with server:
            lat, err, codes = await _load(
                port, "Bearer x", ids, 40.0, 1.0, writes_per_s=10.0, write_latencies=writes
            )
        return lat, err, codes, writes

    lat, errors, codes, writes = asyncio.run(run())
    posts = [(p, b) for m, p, b in seen if m == "POST"]
    assert len(lat) == 40 and len(writes) == 10 and errors == 0
    assert codes == {200: 40, 201: 10}
    assert len(posts) == 10
    assert all(p in ("/api/v1/sessions/s1/events", "/api/v1/sessions/s2/events") for p, _ in posts)
    assert {b for _, b in posts} == {b'{"text": "bench write"}'}
