"""Tests of the shared-memory link (controller/rt/link/) with real processes and /dev/shm."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import struct
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from controller.commands import CommandKind
from controller.rt.link import (
    COMMAND_PAYLOAD_LEN,
    LAYOUT_VERSION,
    MAGIC,
    REASON_MAX_BYTES,
    ControllerLink,
    LayoutMismatchError,
    LinkClient,
    LinkError,
    ProgramUnavailableError,
    StationBusyError,
    TripSnapshot,
    check_station,
    segment_path,
)

CTX = mp.get_context("fork")
N_CH = 64
OFFSETS = np.arange(N_CH) * 0.25
NAMES = [f"ch{i}" for i in range(N_CH)]
SMALL: dict[str, Any] = {"program_capacity_s": 1.0}  # keep segments small in tests


def expected(ticks: np.ndarray | int) -> np.ndarray:
    """Every channel of the sample of a tick is a known function of the tick."""
    return np.asarray(ticks, dtype=float)[..., None] * 1.0 + OFFSETS


@pytest.fixture
def station() -> Iterator[str]:
    name = f"t{os.getpid()}-{uuid.uuid4().hex[:12]}"
    yield name
    path = segment_path(name)
    if path.exists():
        path.unlink()


@pytest.fixture
def link(station: str) -> Iterator[ControllerLink]:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    yield ctrl
    ctrl.close()


def publish_range(ctrl: ControllerLink, ticks: range) -> None:
    sample = np.empty(N_CH)
    for t in ticks:
        np.add(OFFSETS, float(t), out=sample)
        ctrl.publish(t, sample)


def result_of(results: Any, proc: Any, timeout_s: float) -> Any:
    """The item a child process puts in ``results``; fails at once if the child dies first."""
    import queue

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return results.get(timeout=0.2)
        except queue.Empty:
            if not proc.is_alive():
                pytest.fail(f"child process died with exit code {proc.exitcode}")
    pytest.fail(f"no result from the child process within {timeout_s:g} s")


def wait_for(predicate: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return False


# ---- names and arguments ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["a", "0", "lab-1", "station_2", "x" * 32, "9-a_b"])
def test_valid_station_names_are_accepted(name: str) -> None:
    assert check_station(name) == name
    assert segment_path(name).name == f"limpact-{name}"


@pytest.mark.parametrize(
    "name", ["", "A", "-a", "_a", "x" * 33, "a/b", "a b", "ä", "a.b", "../x", None, 5]
)
def test_invalid_station_names_are_refused(name: Any) -> None:
    with pytest.raises(ValueError, match="station") as info:
        check_station(name)
    assert repr(name) in str(info.value)
    with pytest.raises(ValueError):
        ControllerLink.create(name, ["a"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"ring_capacity": 8192}, "ring_capacity 8192 is out of range"),
        ({"ring_capacity": 20000}, "not a power of two"),
        ({"program_capacity_s": 0.0}, "program_capacity_s"),
        ({"blackbox_capacity": 0}, "blackbox_capacity"),
        ({"channel_units": ["rad"]}, "one per channel"),
    ],
)
def test_create_checks_arguments(station: str, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ControllerLink.create(station, ["a", "b"], **kwargs)
    assert not segment_path(station).exists()


@pytest.mark.parametrize(
    ("names", "match"), [([], "0 names"), (["a", "a"], "repeats"), (["a", ""], "non-empty")]
)
def test_create_checks_channel_names(station: str, names: list[str], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ControllerLink.create(station, names)


def test_publish_checks_shape_and_tick_order(link: ControllerLink) -> None:
    link.publish(5, np.zeros(N_CH))
    with pytest.raises(ValueError, match="shape"):
        link.publish(6, np.zeros(N_CH + 1))
    with pytest.raises(ValueError, match="shape"):
        link.publish(6, [0.0] * N_CH)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tick 5 is not allowed"):
        link.publish(5, np.zeros(N_CH))
    assert link.samples_published == 1


def test_read_since_checks_its_tick(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    with pytest.raises(ValueError, match="not an integer"):
        client.read_since(1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="int64"):
        client.read_since(1 << 64)
    client.detach()


def test_attach_to_missing_station_says_so(station: str) -> None:
    with pytest.raises(FileNotFoundError, match=station):
        LinkClient.attach(station)


# ---- samples ---------------------------------------------------------------------------------


def test_round_trip_of_samples_and_channel_description(station: str) -> None:
    units = ["rad"] * 4 + ["N m"] * (N_CH - 4)
    with ControllerLink.create(station, NAMES, channel_units=units, **SMALL) as ctrl:
        client = LinkClient.attach(station)
        assert client.channel_names == tuple(NAMES)
        assert client.channel_units == tuple(units)
        assert client.info.controller_pid == os.getpid()
        assert client.info.layout_version == LAYOUT_VERSION
        assert client.newest() is None
        publish_range(ctrl, range(100, 150))
        newest = client.newest()
        assert newest is not None
        assert newest[0] == 149
        np.testing.assert_array_equal(newest[1], expected(149))
        ticks, samples, lost = client.read_since(-1)
        np.testing.assert_array_equal(ticks, np.arange(100, 150))
        np.testing.assert_array_equal(samples, expected(ticks))
        assert lost == 0
        ticks, samples, lost = client.read_since(139)
        np.testing.assert_array_equal(ticks, np.arange(140, 150))
        assert lost == 0
        assert client.read_since(149)[0].size == 0
        client.detach()


def test_publish_allocates_no_tracked_objects(link: ControllerLink) -> None:
    import gc

    sample = np.ones(N_CH)
    for t in range(100):
        link.publish(t, sample)
    gc.disable()
    try:
        before = gc.get_count()[0]
        for t in range(100, 2100):
            link.publish(t, sample)
        after = gc.get_count()[0]
    finally:
        gc.enable()
    assert after - before <= 0


def test_lost_count_is_exact_when_reader_falls_behind(link: ControllerLink) -> None:
    cap = 16384
    client = LinkClient.attach(link.station)
    fresh = LinkClient.attach(link.station)
    publish_range(link, range(1000))
    ticks, _, lost = client.read_since(-1)
    assert (ticks[-1], lost) == (999, 0)
    publish_range(link, range(1000, 1000 + cap + 500))
    total_new = cap + 500
    kept = cap - 1
    for reader in (client, fresh):  # with and without a remembered cursor
        ticks, samples, lost = reader.read_since(999)
        assert lost == total_new - kept
        assert ticks.size == kept
        assert ticks[0] == 1000 + lost
        np.testing.assert_array_equal(samples, expected(ticks))
    # Everything since the start: exact through the first tick.
    ticks, _, lost = fresh.read_since(-1)
    assert lost + ticks.size == 1000 + total_new
    client.detach()
    fresh.detach()


def test_read_since_with_non_consecutive_ticks(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    publish_range(link, range(0, 2000, 2))
    ticks, samples, lost = client.read_since(1001)
    np.testing.assert_array_equal(ticks, np.arange(1002, 2000, 2))
    np.testing.assert_array_equal(samples, expected(ticks))
    assert lost == 0
    client.detach()


def test_slots_overwritten_during_the_copy_are_dropped_and_counted(
    link: ControllerLink, monkeypatch: pytest.MonkeyPatch
) -> None:
    client = LinkClient.attach(link.station)
    publish_range(link, range(20_000))
    original = client._copy_ring
    overwrite = 700
    state = {"next": 20_000, "calls": 0}

    def racing_copy(c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        # The writer overwrites the oldest slots of the range just before the reader copies.
        state["calls"] += 1
        if state["calls"] == 1:
            publish_range(link, range(state["next"], state["next"] + overwrite))
            state["next"] += overwrite
        return original(c0, c1)

    monkeypatch.setattr(client, "_copy_ring", racing_copy)
    ticks, samples, lost = client.read_since(-1)
    assert np.all(np.diff(ticks) == 1)
    np.testing.assert_array_equal(samples, expected(ticks))
    # The copy ended at the counter read before the race, so later samples are not included.
    assert ticks[-1] == 19_999
    assert lost == ticks[0]  # everything before the first returned tick, and nothing else
    assert ticks[0] >= 20_000 - 16383 + overwrite
    client.detach()


def _torn_writer(station: str, n: int, created: Any, go: Any, done: Any) -> None:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    created.set()
    go.wait(10)
    publish_range(ctrl, range(n))
    done.wait(30)
    ctrl.close()


def _torn_reader(station: str, n: int, go: Any, results: Any) -> None:
    client = LinkClient.attach(station, timeout_s=5)
    counts = {"newest": 0, "newest_torn": 0, "batches": 0, "rows": 0, "torn_rows": 0}
    counts.update(
        {"lost": 0, "bad_accounting": 0, "names_ok": client.channel_names == tuple(NAMES)}
    )
    go.set()
    last = -1
    out = np.empty(N_CH)
    deadline = time.monotonic() + 30
    while last < n - 1 and time.monotonic() < deadline:
        got = client.newest(out)
        if got is not None:
            counts["newest"] += 1
            if not np.array_equal(got[1], expected(got[0])):
                counts["newest_torn"] += 1
        ticks, samples, lost = client.read_since(last)
        if ticks.size:
            counts["batches"] += 1
            counts["rows"] += ticks.size
            counts["lost"] += lost
            counts["torn_rows"] += int(np.any(samples != expected(ticks), axis=1).sum())
            if ticks[0] != last + 1 + lost or np.any(np.diff(ticks) != 1):
                counts["bad_accounting"] += 1
            last = int(ticks[-1])
    counts["last"] = last
    results.put(counts)


def test_no_torn_reads_between_processes_at_full_speed(station: str) -> None:
    n = 150_000
    created, go, done = CTX.Event(), CTX.Event(), CTX.Event()
    results = CTX.Queue()
    writer = CTX.Process(target=_torn_writer, args=(station, n, created, go, done))
    writer.start()
    try:
        assert created.wait(10)
        reader = CTX.Process(target=_torn_reader, args=(station, n, go, results))
        reader.start()
        counts = result_of(results, reader, 60)
        reader.join(10)
    finally:
        done.set()
        writer.join(10)
    assert counts["names_ok"]
    assert counts["last"] == n - 1
    assert counts["newest"] > 100 and counts["batches"] > 1
    assert counts["newest_torn"] == 0
    assert counts["torn_rows"] == 0
    assert counts["bad_accounting"] == 0
    assert counts["rows"] + counts["lost"] == n


# ---- the segment header ------------------------------------------------------------------------


def _patch(path: os.PathLike[str], offset: int, data: bytes) -> bytes:
    fd = os.open(path, os.O_RDWR)
    try:
        old = os.pread(fd, len(data), offset)
        os.pwrite(fd, data, offset)
    finally:
        os.close(fd)
    return old


def test_wrong_magic_version_or_size_is_refused(link: ControllerLink) -> None:
    path = link.path
    old = _patch(path, 0, b"NOTLIMPA")
    with pytest.raises(LayoutMismatchError, match=r"found magic b'NOTLIMPA', expected b'LIMPACT1'"):
        LinkClient.attach(link.station)
    _patch(path, 0, old)
    old = _patch(path, 8, struct.pack("<I", LAYOUT_VERSION + 1))
    with pytest.raises(
        LayoutMismatchError,
        match=f"found layout version {LAYOUT_VERSION + 1}, expected {LAYOUT_VERSION}",
    ):
        LinkClient.attach(link.station)
    _patch(path, 8, old)
    size = os.stat(path).st_size
    old = _patch(path, 16, struct.pack("<Q", size + 4096))
    with pytest.raises(LayoutMismatchError, match=f"found file size {size} bytes, expected"):
        LinkClient.attach(link.station)
    _patch(path, 16, old)
    old = _patch(path, 32, struct.pack("<Q", 8192))  # ring capacity no longer fits the offsets
    with pytest.raises(LayoutMismatchError, match="expected"):
        LinkClient.attach(link.station)
    _patch(path, 32, old)
    LinkClient.attach(link.station).detach()  # restored: accepted again


def test_a_file_that_is_not_a_segment_is_refused(station: str) -> None:
    segment_path(station).write_bytes(b"hello")
    with pytest.raises(LayoutMismatchError, match="found 5 bytes"):
        LinkClient.attach(station)


# ---- one controller per station ----------------------------------------------------------------


def _hold_controller(station: str, created: Any, beat: bool) -> None:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    created.set()
    tick = 0
    while True:  # until killed
        if beat:
            ctrl.beat(tick)
            tick += 1
        time.sleep(0.001)


def test_second_controller_refused_and_stale_segment_taken_over(station: str) -> None:
    created = CTX.Event()
    holder = CTX.Process(target=_hold_controller, args=(station, created, True))
    holder.start()
    try:
        assert created.wait(10)
        with pytest.raises(StationBusyError) as info:
            ControllerLink.create(station, ["a"], **SMALL)
        assert station in str(info.value)
        assert f"pid {holder.pid}" in str(info.value)
        old_client = LinkClient.attach(station)
        assert wait_for(old_client.controller_alive)
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # type: ignore[arg-type]
        holder.join(10)
    assert segment_path(station).exists()  # the killed controller left its segment behind
    with ControllerLink.create(station, ["a", "b"], **SMALL) as ctrl:
        assert old_client.replaced()
        assert not old_client.controller_alive()
        client = LinkClient.attach(station)
        assert client.info.controller_pid == os.getpid()
        assert client.channel_names == ("a", "b")
        ctrl.publish(0, np.array([1.0, 2.0]))
        newest = client.newest()
        assert newest is not None and newest[0] == 0
        client.detach()
    old_client.detach()
    assert not segment_path(station).exists()


def test_client_notices_a_killed_controller_within_100_ms(station: str) -> None:
    created = CTX.Event()
    holder = CTX.Process(target=_hold_controller, args=(station, created, True))
    holder.start()
    try:
        assert created.wait(10)
        client = LinkClient.attach(station)
        assert wait_for(client.controller_alive)
        t_kill = time.monotonic()
        os.kill(holder.pid, signal.SIGKILL)  # type: ignore[arg-type]
        assert wait_for(lambda: not client.controller_alive(0.1), timeout_s=1.0)
        noticed_s = time.monotonic() - t_kill
    finally:
        holder.kill()
        holder.join(10)
    assert noticed_s < 0.1
    client.detach()


def _killable_reader(station: str, started: Any) -> None:
    client = LinkClient.attach(station, timeout_s=5)
    started.set()
    last = -1
    while True:  # until killed, in the middle of some read
        client.newest()
        ticks, _, _ = client.read_since(last)
        if ticks.size:
            last = int(ticks[-1])


def _paced_writer(station: str, n: int, created: Any, go: Any, results: Any) -> None:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    created.set()
    go.wait(10)
    sample = np.empty(N_CH)
    worst_publish_s = 0.0
    for t in range(n):
        np.add(OFFSETS, float(t), out=sample)
        t0 = time.perf_counter()
        ctrl.publish(t, sample)
        worst_publish_s = max(worst_publish_s, time.perf_counter() - t0)
        ctrl.beat(t)
        time.sleep(0.0002)
    results.put((ctrl.samples_published, worst_publish_s))
    time.sleep(0.5)
    ctrl.close()


def test_a_reader_killed_while_reading_does_not_disturb_the_writer(station: str) -> None:
    n = 3000
    created, go, started = CTX.Event(), CTX.Event(), CTX.Event()
    results = CTX.Queue()
    writer = CTX.Process(target=_paced_writer, args=(station, n, created, go, results))
    writer.start()
    assert created.wait(10)
    reader = CTX.Process(target=_killable_reader, args=(station, started))
    reader.start()
    assert started.wait(10)
    go.set()
    client = LinkClient.attach(station)
    assert wait_for(lambda: client.samples_published > 500)
    os.kill(reader.pid, signal.SIGKILL)  # type: ignore[arg-type]
    reader.join(10)
    killed_at = client.samples_published
    published, _worst = result_of(results, writer, 30)
    writer.join(10)
    assert reader.exitcode == -signal.SIGKILL
    assert writer.exitcode == 0
    assert published == n
    assert killed_at < n  # the writer went on after the kill
    ticks, samples, lost = client.read_since(killed_at - 1)
    assert lost == 0
    np.testing.assert_array_equal(ticks, np.arange(killed_at, n))
    np.testing.assert_array_equal(samples, expected(ticks))
    client.detach()


# ---- heartbeats ------------------------------------------------------------------------------


def test_heartbeats_both_ways(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    assert link.server_heartbeat_age_s(time.monotonic_ns()) == float("inf")
    assert client.controller_heartbeat_age_s() == float("inf")
    assert not client.controller_alive()
    client.beat()
    client.beat()
    assert link.server_beats == 2
    assert 0.0 <= link.server_heartbeat_age_s(time.monotonic_ns()) < 0.5
    assert link.server_heartbeat_age_s(time.monotonic_ns() + 2_000_000_000) > 1.9
    link.beat(42)
    assert client.controller_tick == 42
    assert 0.0 <= client.controller_heartbeat_age_s() < 0.5
    assert client.controller_alive(timeout_s=0.5)
    time.sleep(0.06)
    assert not client.controller_alive(timeout_s=0.05)  # silent for longer than the timeout
    link.beat(43)
    link.close()
    assert not client.controller_alive(timeout_s=10.0)  # closed: gone at once
    assert client.replaced()
    client.detach()


# ---- commands --------------------------------------------------------------------------------


def _command_server(station: str, created: Any) -> None:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    created.set()
    while True:
        cmd = ctrl.poll_command()
        if cmd is None:
            time.sleep(0.0005)
            continue
        if cmd.kind is CommandKind.SET_MODE:
            ctrl.ack(cmd.seq, True, f"mode {cmd.payload.tolist()}")
        elif cmd.kind is CommandKind.ESTOP:
            ctrl.ack(cmd.seq, True, "stopped")
            break
        else:
            ctrl.ack(cmd.seq, False, f"{cmd.kind.name} not allowed now")
    ctrl.close()


def test_command_round_trip_between_processes(station: str) -> None:
    created = CTX.Event()
    ctrl = CTX.Process(target=_command_server, args=(station, created))
    ctrl.start()
    try:
        assert created.wait(10)
        client = LinkClient.attach(station)
        ack = client.send_command(CommandKind.SET_MODE, [3.0, 0.5], timeout_s=2.0)
        assert ack.accepted and ack.reason == "mode [3.0, 0.5]"
        ack2 = client.send_command(CommandKind.ARM, timeout_s=2.0)
        assert not ack2.accepted and ack2.reason == "ARM not allowed now"
        assert ack2.seq == ack.seq + 1

        acks: list[tuple[float, Any]] = []

        def sender(i: int) -> None:
            for j in range(10):
                value = 100.0 * i + j
                acks.append((value, client.send_command(CommandKind.SET_MODE, [value], 2.0)))

        threads = [threading.Thread(target=sender, args=(i,)) for i in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        assert len(acks) == 40
        assert all(a.reason == f"mode [{v}]" for v, a in acks)
        assert len({a.seq for _, a in acks}) == 40
        assert client.send_command(CommandKind.ESTOP, timeout_s=2.0).reason == "stopped"
        client.detach()
    finally:
        ctrl.join(10)
        if ctrl.is_alive():
            ctrl.kill()
    assert ctrl.exitcode == 0


def test_command_timeout_names_station_and_command(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    with pytest.raises(TimeoutError) as info:
        client.send_command(CommandKind.ARM, timeout_s=0.05)
    assert link.station in str(info.value) and "ARM" in str(info.value)
    cmd = link.poll_command()  # the command is still there for a controller that polls late
    assert cmd is not None and cmd.kind is CommandKind.ARM
    assert link.poll_command() is None  # and it is delivered once
    client.detach()


def test_command_arguments_are_checked(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    with pytest.raises(ValueError, match="kind 99"):
        client.send_command(99)
    with pytest.raises(ValueError, match=f"allowed <= {COMMAND_PAYLOAD_LEN}"):
        client.send_command(CommandKind.SET_LIMITS, [0.0] * (COMMAND_PAYLOAD_LEN + 1))
    with pytest.raises(ValueError, match="non-finite"):
        client.send_command(CommandKind.SET_LIMITS, [1.0, float("nan")])
    with pytest.raises(ValueError, match="timeout_s"):
        client.send_command(CommandKind.STOP, timeout_s=0.0)
    assert link.poll_command() is None  # nothing was sent
    client.detach()


def test_long_reason_is_cut_at_a_character_boundary(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    reason = "Gelenkgrenze überschritten ⚠ " * 20

    def controller() -> None:
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            cmd = link.poll_command()
            if cmd is not None:
                link.ack(cmd.seq, False, reason)
                return
            time.sleep(0.0005)

    th = threading.Thread(target=controller)
    th.start()
    ack = client.send_command(CommandKind.START, timeout_s=2.0)
    th.join()
    assert not ack.accepted
    assert reason.startswith(ack.reason)
    assert REASON_MAX_BYTES - 3 <= len(ack.reason.encode("utf-8")) <= REASON_MAX_BYTES
    client.detach()


def _stuck_sender(station: str, started: Any) -> None:
    client = LinkClient.attach(station)
    started.set()
    client.send_command(CommandKind.POWER_ON, timeout_s=30.0)  # never acknowledged: killed


def test_a_client_killed_while_sending_does_not_block_the_mailbox(link: ControllerLink) -> None:
    started = CTX.Event()
    stuck = CTX.Process(target=_stuck_sender, args=(link.station, started))
    stuck.start()
    assert started.wait(10)
    first = None
    deadline = time.monotonic() + 5
    while first is None and time.monotonic() < deadline:
        first = link.poll_command()
        time.sleep(0.001)
    assert first is not None and first.kind is CommandKind.POWER_ON
    os.kill(stuck.pid, signal.SIGKILL)  # type: ignore[arg-type]
    stuck.join(10)
    client = LinkClient.attach(link.station)

    def controller() -> None:
        end = time.monotonic() + 5
        while time.monotonic() < end:
            cmd = link.poll_command()
            if cmd is not None:
                link.ack(cmd.seq, True, "ok")
                return
            time.sleep(0.0005)

    th = threading.Thread(target=controller)
    th.start()
    ack = client.send_command(CommandKind.POWER_OFF, timeout_s=2.0)
    th.join()
    assert ack.accepted and ack.seq == first.seq + 1
    client.detach()


# ---- program buffer --------------------------------------------------------------------------


def _program(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 4)), rng.normal(size=(n, 4)), rng.normal(size=(n, 4))


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ((np.zeros((10, 3)), np.zeros((10, 4)), np.zeros((10, 4))), r"ref_q of shape \(10, 3\)"),
        ((np.zeros((10, 4)), np.zeros(40), np.zeros((10, 4))), "ref_qd of shape"),
        ((np.zeros((10, 4)), np.zeros((10, 4)), np.zeros((9, 4))), "ref_tau has 9 samples"),
        ((np.zeros((0, 4)), np.zeros((0, 4)), np.zeros((0, 4))), "0 samples is out of range"),
        ((np.zeros((1001, 4)),) * 3, "1001 samples is out of range"),
    ],
)
def test_write_program_checks_shapes_and_capacity(
    link: ControllerLink, arrays: tuple[np.ndarray, ...], match: str
) -> None:
    client = LinkClient.attach(link.station)
    with pytest.raises(ValueError, match=match):
        client.write_program(*arrays)
    with pytest.raises(ProgramUnavailableError):
        link.program(1)
    client.detach()


def test_write_program_refuses_non_finite_values(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    q, qd, tau = _program(50)
    tau[17, 2] = np.nan
    with pytest.raises(ValueError, match=r"ref_tau\[17, 2\] = nan is not finite"):
        client.write_program(q, qd, tau)
    qd[3, 0] = np.inf
    with pytest.raises(ValueError, match=r"ref_qd\[3, 0\]"):
        client.write_program(q, qd, tau)
    client.detach()


def test_program_write_and_read(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    q, qd, tau = _program(1000, seed=1)
    pid = client.write_program(q, qd, tau)
    prog = link.program(pid)
    assert prog.n_samples == 1000
    np.testing.assert_array_equal(prog.ref_angle_rad, q)
    np.testing.assert_array_equal(prog.ref_velocity_rad_s, qd)
    np.testing.assert_array_equal(prog.ref_torque_nm, tau)
    with pytest.raises(ValueError, match="read-only"):
        prog.ref_torque_nm[0, 0] = 1.0
    assert prog.intact()
    with pytest.raises(LinkError, match=f"playing program {pid}"):
        client.write_program(*_program(10))  # not while it plays
    assert prog.intact()
    link.release_program()
    q2, qd2, tau2 = _program(10, seed=2)
    pid2 = client.write_program(q2, qd2, tau2)
    assert pid2 == pid + 1
    assert not prog.intact()  # the controller can tell that its program was replaced
    with pytest.raises(ProgramUnavailableError, match=f"program {pid} is not ready"):
        link.program(pid)
    prog2 = link.program(pid2)
    np.testing.assert_array_equal(prog2.ref_angle_rad, q2)
    del prog, prog2
    client.detach()


# ---- black box -------------------------------------------------------------------------------


def test_black_box_freeze_and_read(link: ControllerLink) -> None:
    client = LinkClient.attach(link.station)
    assert client.read_blackbox() is None
    publish_range(link, range(500))
    assert link.freeze_blackbox(499) == 500  # fewer samples than the box holds
    box = client.read_blackbox()
    assert isinstance(box, TripSnapshot) and box.trip_tick == 499
    np.testing.assert_array_equal(box.ticks, np.arange(500))
    publish_range(link, range(500, 20_000))  # the ring wraps
    assert link.freeze_blackbox(19_990) == 2000
    publish_range(link, range(20_000, 21_000))  # later samples do not change the frozen copy
    box = client.read_blackbox()
    assert box is not None and box.trip_tick == 19_990
    np.testing.assert_array_equal(box.ticks, np.arange(18_000, 20_000))
    np.testing.assert_array_equal(box.samples, expected(box.ticks))
    client.detach()


def test_the_package_re_exports_each_side() -> None:
    import controller.rt.link as link_pkg
    from controller.rt.link import client, layout, writer

    assert link_pkg.ControllerLink is writer.ControllerLink
    assert link_pkg.LinkClient is client.LinkClient
    for name in layout.__all__:
        assert getattr(link_pkg, name) is getattr(layout, name)
    assert set(link_pkg.__all__) == {*layout.__all__, "ControllerLink", "LinkClient"}


def test_close_removes_the_segment(station: str) -> None:
    ctrl = ControllerLink.create(station, NAMES, **SMALL)
    assert segment_path(station).exists()
    assert segment_path(station).read_bytes()[:8] == MAGIC
    ctrl.close()
    ctrl.close()  # twice is harmless
    assert not segment_path(station).exists()
    with pytest.raises(LinkError, match="closed"):
        ctrl.program(1)
    with pytest.raises(LinkError, match="closed"):
        ctrl.publish(0, np.zeros(N_CH))
