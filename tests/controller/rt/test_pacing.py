"""Tests of controller/rt/pacing.py: the deadline grid of every pacer and the real-time grants.

The grants change the scheduling of the process that asks for them, so the tests that ask for
real ones run in a child process and check what the kernel reports there (/proc, sched_*).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from controller.rt.pacing import (
    DEFAULT_PACING,
    PACING_METHODS,
    TimerfdPacer,
    make_pacer,
    release_realtime,
    setup_realtime,
)

REPO = Path(__file__).resolve().parents[3]
PERIOD_NS = 1_000_000


@pytest.mark.parametrize("method", PACING_METHODS)
def test_pacer_returns_the_absolute_grid_and_never_wakes_early(method: str) -> None:
    pacer = make_pacer(method, PERIOD_NS, 100_000)
    try:
        t0 = time.monotonic_ns() + 2 * PERIOD_NS
        pacer.start(t0)
        for k in range(30):
            deadline = pacer.wait()
            now = time.monotonic_ns()
            assert deadline == t0 + k * PERIOD_NS
            assert now >= deadline
    finally:
        pacer.close()


@pytest.mark.parametrize("method", PACING_METHODS)
def test_pacer_catches_up_after_a_stall_without_skipping_deadlines(method: str) -> None:
    pacer = make_pacer(method, PERIOD_NS, 100_000)
    try:
        t0 = time.monotonic_ns() + PERIOD_NS
        pacer.start(t0)
        assert pacer.wait() == t0
        time.sleep(0.006)  # the tick overran by about 5 periods
        stall_end = time.monotonic_ns()
        overdue = []
        for _ in range(8):
            d = pacer.wait()
            overdue.append(d < stall_end)
        # The deadlines stay on the grid (k = 1..8) and the overdue ones come first.
        assert d == t0 + 8 * PERIOD_NS
        assert overdue[:4] == [True] * 4
        assert overdue == sorted(overdue, reverse=True)
    finally:
        pacer.close()


def test_make_pacer_refuses_an_unknown_method_and_bad_periods() -> None:
    with pytest.raises(ValueError, match=r"pacing 'busy' is unknown; allowed: sleep"):
        make_pacer("busy", PERIOD_NS)
    with pytest.raises(ValueError, match="period_ns"):
        make_pacer("sleep", 0)
    with pytest.raises(ValueError, match="spin_ns"):
        make_pacer("sleep-spin", PERIOD_NS, 2 * PERIOD_NS)
    assert DEFAULT_PACING in PACING_METHODS


def test_timerfd_pacer_refuses_to_wait_once_closed() -> None:
    pacer = TimerfdPacer(PERIOD_NS)
    assert pacer.name == "timerfd"
    assert TimerfdPacer(PERIOD_NS, 50_000).name == "timerfd-spin"
    pacer.start(time.monotonic_ns() + PERIOD_NS)
    pacer.close()
    pacer.close()  # twice is fine
    with pytest.raises(OSError, match="closed"):
        pacer.wait()


def test_nothing_is_requested_when_disabled() -> None:
    grants = setup_realtime(enabled=False)
    assert grants.as_dict() == {"sched_fifo": False, "affinity": False, "mlock": False}
    lines = grants.lines()
    assert len(lines) == 4
    assert all("refused (not requested" in line for line in lines)


def test_a_refusal_is_reported_with_its_reason_and_never_raises() -> None:
    # A priority outside 1-99 and a CPU the process may not use: both refused, nothing changed.
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    grants = setup_realtime(priority=100, cpu=4095, lock_memory=False)
    try:
        assert not grants.sched_fifo.granted
        assert "priority 100 is outside" in grants.sched_fifo.detail
        assert not grants.affinity.granted
        assert "CPU 4095 is not among the allowed CPUs" in grants.affinity.detail
        assert not grants.mlock.granted
        assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before
    finally:
        release_realtime(grants)


_CHILD = r"""
import json, os
from controller.rt.pacing import setup_realtime, release_realtime
def vmlck():
    for line in open('/proc/self/status'):
        if line.startswith('VmLck:'):
            return int(line.split()[1])
    return -1
allowed = sorted(os.sched_getaffinity(0))
g = setup_realtime()
during = {"policy": os.sched_getscheduler(0), "cpus": sorted(os.sched_getaffinity(0)),
          "vmlck_kb": vmlck()}
release_realtime(g)
after = {"policy": os.sched_getscheduler(0), "cpus": sorted(os.sched_getaffinity(0)),
         "vmlck_kb": vmlck()}
print(json.dumps({"grants": g.as_dict(), "lines": g.lines(), "allowed": allowed,
                  "during": during, "after": after, "fifo": os.SCHED_FIFO,
                  "other": os.SCHED_OTHER}))
"""


def test_grants_match_what_the_kernel_reports_and_are_released() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    r = json.loads(out.stdout)
    g, during, after = r["grants"], r["during"], r["after"]
    assert len(r["lines"]) == 4
    # Whatever was granted is what the kernel shows; whatever was refused left things alone.
    assert (during["policy"] == r["fifo"]) == g["sched_fifo"]
    if g["affinity"]:
        assert during["cpus"] == [r["allowed"][-1]]
    else:
        assert during["cpus"] == r["allowed"]
    assert (during["vmlck_kb"] > 0) == g["mlock"]
    assert after == {"policy": r["other"], "cpus": r["allowed"], "vmlck_kb": 0}
