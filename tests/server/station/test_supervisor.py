"""The controller child process: started, watched, reported when it dies, restarted only when
it was not armed or running, stopped with SIGTERM then SIGKILL."""

from __future__ import annotations

import os
import signal
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.rt.link import segment_path
from server.station.monitor import StationMonitor
from server.station.supervisor import ControllerSupervisor, RestartRefusedError

ROOT = Path(__file__).resolve().parents[3]


def _wait(cond: Callable[[], Any], timeout_s: float = 10.0) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


def _command(station: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "tests.server.fake_controller", "--station", station, *extra]


@pytest.fixture
def station() -> str:
    return f"sup{uuid.uuid4().hex[:10]}"


@pytest.fixture
def events() -> list[tuple[str, dict[str, Any]]]:
    return []


@pytest.fixture
def make(
    tmp_path: Path, events: list[tuple[str, dict[str, Any]]]
) -> Iterator[Callable[..., tuple[ControllerSupervisor, StationMonitor]]]:
    made: list[tuple[ControllerSupervisor, StationMonitor]] = []
    cwd = os.getcwd()
    os.chdir(ROOT)  # the child runs `-m tests.server.fake_controller`

    def factory(
        station: str, *extra: str, **kw: Any
    ) -> tuple[ControllerSupervisor, StationMonitor]:
        monitor = StationMonitor(station)
        sup = ControllerSupervisor(
            _command(station, *extra),
            monitor=monitor,
            log_path=tmp_path / "controller.log",
            on_event=lambda a, d: events.append((a, d)),
            poll_period_s=0.05,
            **kw,
        )
        monitor.start()
        sup.start()
        made.append((sup, monitor))
        return sup, monitor

    yield factory
    for sup, monitor in made:
        sup.stop()
        monitor.stop()
        # A SIGKILLed controller leaves its segment behind (the next one would take it over).
        segment_path(monitor.station).unlink(missing_ok=True)
    os.chdir(cwd)


def test_a_controller_that_dies_while_armed_is_reported_not_restarted(
    station: str, make: Any, events: list[Any]
) -> None:
    sup, monitor = make(station, "--state", "ARMED")
    _wait(lambda: monitor.snapshot().safety_state == "ARMED")
    pid = sup.status().pid
    os.kill(pid, signal.SIGKILL)
    st = _wait(lambda: (s := sup.status()).died_at is not None and s)
    assert st.exit_code == -signal.SIGKILL and st.died_in_state == "ARMED" and not st.running
    assert st.auto_restart_blocked is not None and "ARMED" in st.auto_restart_blocked
    time.sleep(0.5)
    assert sup.status().pid is None and sup.status().restarts == 0
    assert events[0][0] == "controller.died" and events[0][1]["state"] == "ARMED"
    _wait(lambda: not monitor.snapshot().alive)
    # A clean restart on request is allowed once it is dead.
    sup.restart()
    assert sup.status().running and sup.status().restarts == 1
    _wait(lambda: monitor.snapshot().alive and monitor.snapshot().safety_state == "ARMED")
    with pytest.raises(RestartRefusedError, match="ARMED"):
        sup.restart()


def test_a_controller_that_dies_while_off_is_restarted_a_few_times(
    station: str, make: Any, events: list[Any]
) -> None:
    sup, _ = make(station, "--exit-after", "0.3", max_auto_restarts=2)
    _wait(lambda: sup.status().auto_restart_blocked is not None, timeout_s=15.0)
    st = sup.status()
    assert st.restarts == 2 and st.exit_code == 3 and "3 times" in st.auto_restart_blocked

    def kinds() -> list[str]:
        return [k for k, _ in events]

    # The status is set under the supervisor's lock and the event is emitted just after it, on
    # the supervisor's thread: the third death's event may lag the status it reports (a CI run
    # read the events in between). Then no further restart may follow.
    _wait(lambda: kinds().count("controller.died") >= 3, timeout_s=5.0)
    time.sleep(1.5)  # longer than the supervisor's pause before an automatic restart
    assert kinds().count("controller.died") == 3 and kinds().count("controller.restart") == 2
    assert sup.status().restarts == 2


def test_stop_sends_sigterm_then_sigkill(station: str, make: Any) -> None:
    sup, monitor = make(station, "--ignore-sigterm", stop_timeout_s=0.5)
    _wait(lambda: monitor.snapshot().alive)
    t0 = time.monotonic()
    code = sup.stop()
    assert code == -signal.SIGKILL and 0.4 < time.monotonic() - t0 < 5.0
    sup2, monitor2 = make(f"{station}b")
    _wait(lambda: monitor2.snapshot().alive)
    assert sup2.stop() == 0  # the fake exits cleanly on SIGTERM
