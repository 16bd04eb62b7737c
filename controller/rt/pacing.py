"""Real-time helpers of the controller process: loop pacing and the scheduling grants.

Pacing. Every pacer keeps an absolute grid of deadlines, ``t_start + k * period`` on
CLOCK_MONOTONIC (``time.monotonic_ns``); :meth:`Pacer.wait` returns when deadline *k* has come
and returns that deadline, so the caller measures its lateness against the grid, not against
the previous wake-up (the error does not accumulate). A deadline already in the past returns at
once: a loop that fell behind runs its ticks back to back until it has caught up, so tick *k*
always stands for ``t_start + k`` periods (see docs/runtime.md). The methods:

``sleep``
    ``time.sleep`` to the deadline (Python 3.11 sleeps with ``clock_nanosleep``); the wake-up
    comes late by the timer slack and the scheduler's latency.
``sleep-spin``
    ``time.sleep`` to ``spin`` before the deadline, then spin on the clock.
``timerfd``
    a one-shot absolute ``timerfd`` (``TFD_TIMER_ABSTIME``) armed at the deadline, read
    blocking (the kernel's hrtimer wakes the thread).
``timerfd-spin``
    the same timer armed ``spin`` before the deadline, then a spin.

The field notes measured the first three on this kind of machine (docs/runtime.md has ours);
:data:`DEFAULT_PACING` is the one we chose and the reason is written there.

Grants. :func:`setup_realtime` asks for SCHED_FIFO (``os.sched_setscheduler``), pins the
process to one CPU (``os.sched_setaffinity``), locks its memory (libc ``mlockall(MCL_CURRENT |
MCL_FUTURE)`` through :mod:`ctypes`) and sets the timer slack to 1 ns (``prctl``). Each is
reported as a :class:`Grant` (granted or refused, with the reason); a refusal is never fatal.
:func:`release_realtime` undoes them (the ``doctor`` command runs the loop inside the command
line's own process).

Only the standard library is imported.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import ctypes.util
import errno
import os
import time
from dataclasses import dataclass
from typing import Protocol

from controller.checks import check_int_range

__all__ = [
    "DEFAULT_PACING",
    "DEFAULT_SPIN_NS",
    "PACING_METHODS",
    "Grant",
    "Pacer",
    "RealtimeGrants",
    "SleepPacer",
    "SleepSpinPacer",
    "TimerfdPacer",
    "make_pacer",
    "release_realtime",
    "setup_realtime",
]

#: The pacing methods :func:`make_pacer` knows.
PACING_METHODS = ("sleep", "sleep-spin", "timerfd", "timerfd-spin")
#: The method the controller uses unless told otherwise (why: docs/runtime.md).
DEFAULT_PACING = "timerfd-spin"
#: How long before the deadline the spinning methods stop sleeping, ns: 150 us covers the
#: wake-up jitter (docs/runtime.md: a longer spin also shortened the tick on this VM, at the
#: cost of the CPU, and several controllers on one CPU then hit the real-time throttling).
DEFAULT_SPIN_NS = 150_000

_CLOCK_MONOTONIC = 1
_TFD_CLOEXEC = 0o2000000
_TFD_TIMER_ABSTIME = 1
_MCL_CURRENT = 1
_MCL_FUTURE = 2
_MCL_ONFAULT = 4
_PR_SET_TIMERSLACK = 29


class _Timespec(ctypes.Structure):
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


class _Itimerspec(ctypes.Structure):
    _fields_ = (("it_interval", _Timespec), ("it_value", _Timespec))


_libc: ctypes.CDLL | None = None


def _get_libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c") or "libc.so.6"
        _libc = ctypes.CDLL(name, use_errno=True)
    return _libc


def _os_error(what: str) -> OSError:
    code = ctypes.get_errno()
    return OSError(code, f"{what}: {os.strerror(code)}")


# ---------------------------------------------------------------------------------- pacing
class Pacer(Protocol):
    """Waits for the deadlines of a fixed-period grid (see the module docstring)."""

    period_ns: int

    def start(self, t_start_ns: int) -> None:
        """Put the first deadline at ``t_start_ns`` (monotonic ns)."""

    def wait(self) -> int:
        """Return when the next deadline has come; return that deadline (monotonic ns)."""

    def close(self) -> None:
        """Release what the pacer holds (a timer descriptor)."""


class _GridPacer(abc.ABC):
    """The deadline grid; subclasses say how to wait until a deadline."""

    name = ""

    def __init__(self, period_ns: int, spin_ns: int = 0) -> None:
        self.period_ns = check_int_range("period_ns", period_ns, 10_000, 1_000_000_000)
        self.spin_ns = check_int_range("spin_ns", spin_ns, 0, self.period_ns)
        self._next_ns = time.monotonic_ns() + self.period_ns

    def start(self, t_start_ns: int) -> None:
        self._next_ns = int(t_start_ns)

    def wait(self) -> int:
        deadline = self._next_ns
        self._next_ns = deadline + self.period_ns
        if time.monotonic_ns() < deadline:
            self._until(deadline)
        return deadline

    @abc.abstractmethod
    def _until(self, deadline_ns: int) -> None:
        """Return at (or just after) ``deadline_ns`` on the monotonic clock."""

    def close(self) -> None:  # noqa: B027 - a pacer that holds nothing has nothing to release
        """Nothing to release."""


class SleepPacer(_GridPacer):
    """``time.sleep`` to each deadline."""

    name = "sleep"

    def _until(self, deadline_ns: int) -> None:
        time.sleep((deadline_ns - time.monotonic_ns()) * 1e-9)


class SleepSpinPacer(_GridPacer):
    """``time.sleep`` to ``spin_ns`` before each deadline, then spin on the clock."""

    name = "sleep-spin"

    def _until(self, deadline_ns: int) -> None:
        clock = time.monotonic_ns
        rest = deadline_ns - self.spin_ns - clock()
        if rest > 0:
            time.sleep(rest * 1e-9)
        while clock() < deadline_ns:
            pass


class TimerfdPacer(_GridPacer):
    """A one-shot absolute timerfd per deadline (armed ``spin_ns`` early, then a spin).

    Raises
    ------
    OSError
        ``timerfd_create`` failed (not Linux, or no libc).
    """

    def __init__(self, period_ns: int, spin_ns: int = 0) -> None:
        super().__init__(period_ns, spin_ns)
        self.name = "timerfd-spin" if spin_ns else "timerfd"
        libc = _get_libc()
        self._settime = libc.timerfd_settime
        self._settime.argtypes = (
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.c_void_p,
        )
        self._settime.restype = ctypes.c_int
        fd = int(libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_CLOEXEC))
        if fd < 0:
            raise _os_error("timerfd_create")
        self._fd: int | None = fd
        # Preallocated: arming and reading the timer allocate nothing per tick.
        self._spec = _Itimerspec()
        self._spec_ref = ctypes.byref(self._spec)
        self._buf = bytearray(8)
        self._bufs = [self._buf]

    def _until(self, deadline_ns: int) -> None:
        fd = self._fd
        if fd is None:
            raise OSError(errno.EBADF, "the timerfd pacer is closed")
        wake = deadline_ns - self.spin_ns
        clock = time.monotonic_ns
        if wake > clock():
            value = self._spec.it_value
            value.tv_sec = wake // 1_000_000_000
            value.tv_nsec = wake % 1_000_000_000
            if self._settime(fd, _TFD_TIMER_ABSTIME, self._spec_ref, None) != 0:
                raise _os_error("timerfd_settime")
            os.readv(fd, self._bufs)  # blocks until the timer expires (EINTR is retried)
        while clock() < deadline_ns:
            pass

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def make_pacer(method: str, period_ns: int, spin_ns: int = DEFAULT_SPIN_NS) -> Pacer:
    """A pacer for ``method`` (one of :data:`PACING_METHODS`).

    Parameters
    ----------
    method : str
        ``"sleep"``, ``"sleep-spin"``, ``"timerfd"`` or ``"timerfd-spin"``.
    period_ns : int
        Period of the grid, ns (10 us to 1 s).
    spin_ns : int
        Spin before each deadline for the ``-spin`` methods, ns (0 to the period).
    """
    if method == "sleep":
        return SleepPacer(period_ns)
    if method == "sleep-spin":
        return SleepSpinPacer(period_ns, spin_ns)
    if method == "timerfd":
        return TimerfdPacer(period_ns, 0)
    if method == "timerfd-spin":
        return TimerfdPacer(period_ns, spin_ns)
    raise ValueError(f"pacing {method!r} is unknown; allowed: {', '.join(PACING_METHODS)}")


# ---------------------------------------------------------------------------------- grants
@dataclass(frozen=True)
class Grant:
    """One real-time request and what the kernel said."""

    name: str
    granted: bool
    detail: str

    def describe(self) -> str:
        """One line, e.g. ``"SCHED_FIFO: granted (priority 50)"``."""
        return f"{self.name}: {'granted' if self.granted else 'refused'} ({self.detail})"


@dataclass(frozen=True)
class RealtimeGrants:
    """What :func:`setup_realtime` obtained."""

    sched_fifo: Grant
    affinity: Grant
    mlock: Grant
    timer_slack: Grant
    #: The CPUs the process could use before it was pinned (restored by release_realtime).
    original_cpus: tuple[int, ...] = ()

    def as_dict(self) -> dict[str, bool]:
        """``{"sched_fifo", "affinity", "mlock"}`` -> granted (the ``doctor`` JSON block)."""
        return {
            "sched_fifo": self.sched_fifo.granted,
            "affinity": self.affinity.granted,
            "mlock": self.mlock.granted,
        }

    def lines(self) -> list[str]:
        """One line per request."""
        return [
            g.describe() for g in (self.sched_fifo, self.affinity, self.mlock, self.timer_slack)
        ]


def _not_requested(name: str) -> Grant:
    return Grant(name, False, "not requested (--no-realtime)")


def _request_fifo(priority: int) -> Grant:
    name = "SCHED_FIFO"
    try:
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
        if not lo <= priority <= hi:
            return Grant(name, False, f"priority {priority} is outside {lo}-{hi}")
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return Grant(name, False, f"{type(exc).__name__}: {exc}; running at normal priority")
    return Grant(name, True, f"priority {priority}")


def _request_affinity(cpu: int | None) -> Grant:
    name = "CPU affinity"
    try:
        allowed = sorted(os.sched_getaffinity(0))
        target = allowed[-1] if cpu is None else cpu
        if target not in allowed:
            return Grant(name, False, f"CPU {target} is not among the allowed CPUs {allowed}")
        os.sched_setaffinity(0, {target})
    except (OSError, AttributeError) as exc:
        return Grant(name, False, f"{type(exc).__name__}: {exc}; the kernel moves the process")
    return Grant(name, True, f"pinned to CPU {target} of {allowed}")


def _request_mlock() -> Grant:
    name = "memory lock"
    try:
        libc = _get_libc()
        # MCL_ONFAULT (Linux 4.4): a page is locked when it is first touched, so the loop's
        # pages (touched by tick 0 and the first ticks) can never be paged out, and the
        # libraries' pages the process never touches (most of LLVM, BLAS, pinocchio's
        # dependencies) are neither read in nor held. Without it every mapped page would be
        # faulted in and pinned: hundreds of MB for nothing (docs/runtime.md).
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
            return Grant(name, True, "mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)")
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            err = _os_error("mlockall")
            return Grant(name, False, f"{err.strerror}; pages may be swapped or faulted in")
    except (OSError, AttributeError) as exc:
        return Grant(name, False, f"{type(exc).__name__}: {exc}")
    return Grant(name, True, "mlockall(MCL_CURRENT | MCL_FUTURE); MCL_ONFAULT refused")


def _set_timer_slack(slack_ns: int) -> Grant:
    name = "timer slack"
    try:
        libc = _get_libc()
        if libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) != 0:
            err = _os_error("prctl(PR_SET_TIMERSLACK)")
            return Grant(name, False, err.strerror or "prctl failed")
    except (OSError, AttributeError) as exc:
        return Grant(name, False, f"{type(exc).__name__}: {exc}")
    return Grant(name, True, f"{slack_ns} ns")


def setup_realtime(
    *, enabled: bool = True, priority: int = 50, cpu: int | None = None, lock_memory: bool = True
) -> RealtimeGrants:
    """Ask for the real-time settings of the calling thread/process; never raises.

    Parameters
    ----------
    enabled : bool
        False: ask for nothing (every grant says "not requested").
    priority : int
        SCHED_FIFO priority (1-99; ros2_control uses 50).
    cpu : int, optional
        CPU to pin to; default the last CPU the process may use.
    lock_memory : bool
        Call ``mlockall(MCL_CURRENT | MCL_FUTURE)``.
    """
    if not enabled:
        return RealtimeGrants(
            _not_requested("SCHED_FIFO"),
            _not_requested("CPU affinity"),
            _not_requested("memory lock"),
            _not_requested("timer slack"),
        )
    try:
        original = tuple(sorted(os.sched_getaffinity(0)))
    except (OSError, AttributeError):
        original = ()
    # The order matters: locking faults in every page (about 0.1 s for 580 MB here), which is
    # done at normal priority and before the pinning, so that it never holds up another
    # real-time loop on that CPU; SCHED_FIFO comes last.
    mlock = _request_mlock() if lock_memory else _not_requested("memory lock")
    affinity = _request_affinity(cpu)
    slack = _set_timer_slack(1)
    fifo = _request_fifo(int(priority))
    return RealtimeGrants(
        sched_fifo=fifo, affinity=affinity, mlock=mlock, timer_slack=slack, original_cpus=original
    )


def release_realtime(grants: RealtimeGrants) -> None:
    """Undo what ``grants`` obtained: normal scheduling, the CPUs allowed before, no memory
    lock, the default timer slack. Never raises."""
    if grants.sched_fifo.granted:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if grants.affinity.granted:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, set(grants.original_cpus or range(os.cpu_count() or 1)))
    try:
        libc = _get_libc()
        if grants.mlock.granted:
            libc.munlockall()
        if grants.timer_slack.granted:
            libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(0), 0, 0, 0)  # 0: the default
    except (OSError, AttributeError):
        pass
