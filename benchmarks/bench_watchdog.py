"""Benchmark of the watchdogs between the controller process and the server.

Server silence. ``limpact controller`` runs on a private station; a "server" child process
(forked from this one) attaches and beats the heartbeat every 5 ms, and this process plays the
operator: reset, power on, write a 30 s hold program at the current pose, arm, start. After a
random 10-60 ms in RUNNING the server is silenced, in turn:

* ``kill -9`` of the server process,
* ``SIGSTOP`` of it (then killed),
* its heartbeat stopped while the process stays alive.

For each silence the time from the server's last beat (the monotonic time in the segment's
server-beat field, docs/shared-memory.md) to the first published sample in the safe state
(``safety_state`` FAULT with ``HEARTBEAT_LOST``, valves 0 V; FAULT means power enable off) is
taken from the sample's own UTC stamp, so this process's polling delay does not count.

Controller death. ``--kills`` times a fresh controller is started, attached to, and killed
with ``kill -9``; the time until the client's ``controller_alive()`` is False is measured.

Targets: every silence in the safe state within 120 ms of the last beat; every killed
controller noticed within 100 ms. Examples::

    .venv/bin/python benchmarks/bench_watchdog.py                    # 200 silences, 5 kills
    .venv/bin/python benchmarks/bench_watchdog.py --rounds 15 --kills 2     # a quick check
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.commands import CommandKind
from controller.rt.link import LinkClient, segment_path

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]
CTX = mp.get_context("fork")  # the server child needs only the link; forking is fast
MODES = ("kill -9", "SIGSTOP", "beats stopped")
TARGET_SAFE_S = 0.120
TARGET_NOTICE_S = 0.100
# Enum values of controller.control.safety (SafetyState, Fault) and controller.control.tick.Mode:
# importing
# those modules would load the whole control stack into this process for four numbers.
OFF, IDLE, RUNNING, FAULT = 0, 1, 3, 4
HEARTBEAT_LOST = 1 << 9
POSITION = 3


def _spawn_controller(station: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "controller.cli", "controller", "--station", station],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _attach_alive(station: str, proc: subprocess.Popen[str]) -> LinkClient:
    deadline = time.monotonic() + 60
    client: LinkClient | None = None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr is not None else ""
            raise RuntimeError(f"controller exited with {proc.returncode}: {err}")
        try:
            client = client or LinkClient.attach(station)
        except FileNotFoundError:
            time.sleep(0.02)
            continue
        if client.controller_alive():
            return client
        time.sleep(0.02)
    raise RuntimeError(f"controller of {station} did not start")


def _server(station: str, beating: Any, started: Any) -> None:
    """The server child: beat every 5 ms while ``beating`` is set."""
    client = LinkClient.attach(station)
    started.set()
    while True:
        if beating.is_set():
            client.beat()
        time.sleep(0.005)


class _Segment:
    """The fields of the segment this benchmark reads directly (docs/shared-memory.md)."""

    def __init__(self, station: str) -> None:
        self.path = segment_path(station)
        with open(self.path, "rb") as f:
            offsets = struct.unpack_from("<8Q", f.read(160), 96)
        self.server_beat = offsets[1]

    def server_beat_ns(self) -> int:
        with open(self.path, "rb") as f:
            f.seek(self.server_beat + 8)
            return int(struct.unpack("<q", f.read(8))[0])


def _newest(client: LinkClient) -> tuple[int, np.ndarray]:
    got = client.newest()
    assert got is not None
    return got


def _wait(client: LinkClient, index: int, value: int, timeout_s: float) -> tuple[int, np.ndarray]:
    deadline = time.monotonic() + timeout_s
    while True:
        tick, s = _newest(client)
        if int(s[index]) == value:
            return tick, s
        if time.monotonic() > deadline:
            raise TimeoutError(f"channel {index} did not become {value} in {timeout_s} s")
        time.sleep(0.0005)


def _command(client: LinkClient, kind: CommandKind, *payload: float) -> None:
    ack = client.send_command(kind, payload)
    if not ack.accepted:
        raise RuntimeError(f"{kind.name} refused: {ack.reason}")
    target = client.controller_tick + 1  # the sample of the tick that handled it
    while _newest(client)[0] < target:
        time.sleep(0.0002)


class _OtherTrip(Exception):  # noqa: N818 - not an error of the benchmark
    """The controller tripped on something other than the heartbeat (e.g. a stall of the VM
    long enough for the overrun streak); the round is repeated and the trip reported."""


def _one_silence(
    client: LinkClient, seg: _Segment, mode: str, idx: dict[str, Any], rng: random.Random
) -> float:
    station = client.station
    beating, started = CTX.Event(), CTX.Event()
    beating.set()
    server = CTX.Process(target=_server, args=(station, beating, started), daemon=True)
    server.start()
    try:
        if not started.wait(10):
            raise RuntimeError("the server child did not start")
        time.sleep(0.02)  # a few fresh beats
        state = int(_newest(client)[1][idx["state"]])
        if state == FAULT:
            _command(client, CommandKind.RESET_FAULT)
            state = OFF
        if state == OFF:
            _command(client, CommandKind.POWER_ON)
        q = _newest(client)[1][idx["q"]]
        n = 30_000
        zeros = np.zeros((n, 4))
        pid = client.write_program(np.tile(q, (n, 1)), zeros, zeros)
        _command(client, CommandKind.ARM, pid, POSITION)
        _command(client, CommandKind.START)
        _wait(client, idx["state"], RUNNING, 1.0)
        time.sleep(rng.uniform(0.01, 0.06))
        before = client.controller_tick
        pid_s = server.pid
        assert pid_s is not None
        if mode == "kill -9":
            os.kill(pid_s, signal.SIGKILL)
        elif mode == "SIGSTOP":
            os.kill(pid_s, signal.SIGSTOP)
        else:
            beating.clear()
        _wait(client, idx["state"], FAULT, 2.0)
        ticks, samples, _ = client.read_since(before - 100)  # 100 ticks of context
        hits = np.nonzero((samples[:, idx["state"]] == FAULT) & (ticks > before))[0]
        trip = samples[hits[0]]
        latched = int(trip[idx["latched"]])
        if latched != HEARTBEAT_LOST:
            worst = float(samples[: hits[0] + 1, idx["lateness"]].max())
            raise _OtherTrip(f"faults {latched:#x}, worst lateness before it {worst / 1e3:.1f} ms")
        if np.any(trip[idx["valve"]] != 0.0):
            raise RuntimeError(f"{mode}: valves not at 0 V in the trip sample")
        offset_s = (time.time_ns() - time.monotonic_ns()) * 1e-9
        return float(trip[idx["utc"]] - offset_s - seg.server_beat_ns() * 1e-9)
    finally:
        if server.is_alive():
            server.kill()
        server.join()


def _silences(rounds: int, seed: int, other: list[str]) -> dict[str, list[float]]:
    station = f"wd-{os.getpid()}"
    proc = _spawn_controller(station)
    try:
        client = _attach_alive(station, proc)
        seg = _Segment(station)
        names = client.channel_names
        idx: dict[str, Any] = {
            "state": names.index("safety_state"),
            "latched": names.index("faults_latched"),
            "utc": names.index("utc_s"),
            "lateness": names.index("lateness_us"),
            "q": slice(names.index("q_q1"), names.index("q_q1") + 4),
            "valve": slice(names.index("valve_q1"), names.index("valve_q1") + 4),
        }
        rng = random.Random(seed)
        delays: dict[str, list[float]] = {m: [] for m in MODES}
        for i in range(rounds):
            mode = MODES[i % len(MODES)]
            for _ in range(5):
                try:
                    delays[mode].append(_one_silence(client, seg, mode, idx, rng))
                    break
                except _OtherTrip as exc:
                    other.append(f"round {i} ({mode}): {exc}")
        client.detach()
        return delays
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        if segment_path(station).exists():
            segment_path(station).unlink()


def _kills(n: int) -> list[float]:
    notice: list[float] = []
    for i in range(n):
        station = f"wdk-{os.getpid()}-{i}"
        proc = _spawn_controller(station)
        try:
            client = _attach_alive(station, proc)
            time.sleep(0.2)
            t_kill = time.monotonic()
            proc.kill()
            while client.controller_alive():
                if time.monotonic() - t_kill > 2.0:
                    break
                time.sleep(0.0002)
            notice.append(time.monotonic() - t_kill)
            client.detach()
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            if segment_path(station).exists():
                segment_path(station).unlink()
    return notice


def _ms(x: list[float] | np.ndarray) -> str:
    a = np.asarray(x) * 1e3
    if a.size == 0:
        return "-"
    return (
        f"n {a.size:3d}  min {a.min():6.1f}  p50 {np.percentile(a, 50):6.1f}  "
        f"p99 {np.percentile(a, 99):6.1f}  max {a.max():6.1f} ms"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures; returns 0 when the targets are met."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=200, help="server silences (default 200)")
    parser.add_argument("--kills", type=int, default=5, help="controller kills (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not 0 <= args.rounds <= 10_000:
        parser.error(f"--rounds {args.rounds} is out of range; allowed 0-10000")
    if not 0 <= args.kills <= 100:
        parser.error(f"--kills {args.kills} is out of range; allowed 0-100")
    load0 = os.getloadavg()
    t0 = time.monotonic()
    other: list[str] = []
    delays = _silences(args.rounds, args.seed, other) if args.rounds else {m: [] for m in MODES}
    notice = _kills(args.kills)
    load1 = os.getloadavg()
    every = [d for m in MODES for d in delays[m]]
    print(
        f"watchdog benchmark: {len(every)} server silences, {len(notice)} controller kills, "
        f"{time.monotonic() - t0:.0f} s; load average {load0[0]:.2f} -> {load1[0]:.2f} (1 min)"
    )
    print("last server beat -> controller in its safe state (FAULT, HEARTBEAT_LOST, valves 0 V):")
    for m in MODES:
        print(f"  {m:14s} {_ms(delays[m])}")
    print(f"  {'all':14s} {_ms(every)}")
    print(f"kill -9 of the controller -> client sees controller_alive() False: {_ms(notice)}")
    print(f"rounds repeated after a trip other than the heartbeat: {len(other)}")
    for line in other:
        print(f"  {line}")
    checks = [
        (
            f"every silence safe within {TARGET_SAFE_S * 1e3:g} ms",
            bool(every) and max(every) <= TARGET_SAFE_S,
        ),
        (
            f"every killed controller noticed within {TARGET_NOTICE_S * 1e3:g} ms",
            bool(notice) and max(notice) <= TARGET_NOTICE_S,
        ),
    ]
    for name, ok in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(ok for _, ok in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
