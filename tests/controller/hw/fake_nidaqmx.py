"""A recorded-I/O stand-in for the ``nidaqmx`` calls the DAQ backend makes.

:class:`FakeNidaqmx` records every call and answers reads from inputs scripted per physical
channel; ``tests/controller/hw/test_daq.py`` checks the adapter against it (and the recorded calls
against the real package's signatures where it is installed), and
``benchmarks/bench_footprint.py`` runs the DAQ controller process on it.
"""

from __future__ import annotations

import ctypes
import enum
from types import SimpleNamespace
from typing import Any

__all__ = ["FAKE_CONSTANTS", "FakeDaqError", "FakeDaqNotFoundError", "FakeNidaqmx", "FakeTask"]


class FakeError(Exception):
    pass


class FakeDaqNotFoundError(FakeError):
    pass


class FakeDaqNotSupportedError(FakeError):
    pass


class FakeDaqFunctionNotSupportedError(FakeError):
    pass


class FakeDaqError(FakeError):
    def __init__(self, message: str, error_code: int) -> None:
        super().__init__(f"{message}\n\nStatus Code: {error_code}")
        self.error_code = error_code


def _enum(name: str, *members: str) -> type[enum.Enum]:
    return enum.Enum(name, {m: i + 1 for i, m in enumerate(members)})  # type: ignore[return-value]


FAKE_CONSTANTS = SimpleNamespace(
    AcquisitionType=_enum("AcquisitionType", "FINITE", "CONTINUOUS", "HW_TIMED_SINGLE_POINT"),
    Edge=_enum("Edge", "RISING", "FALLING"),
    TerminalConfiguration=_enum("TerminalConfiguration", "RSE", "NRSE", "DIFF", "DEFAULT"),
    VoltageUnits=_enum("VoltageUnits", "VOLTS"),
    EncoderType=_enum("EncoderType", "X_1", "X_2", "X_4"),
    AngleUnits=_enum("AngleUnits", "DEGREES", "RADIANS", "TICKS"),
    LineGrouping=_enum("LineGrouping", "CHAN_PER_LINE", "CHAN_FOR_ALL_LINES"),
)


class _Collection:
    def __init__(self, task: FakeTask, kind: str) -> None:
        self._task = task
        self._kind = kind

    def _add(self, method: str, physical: str, kwargs: dict[str, Any]) -> None:
        fake = self._task.fake
        fake.log.append((self._task.tid, method, kwargs))
        fake.maybe_fail(method, physical)
        self._task.channels.append(physical)
        self._task.kinds.add(self._kind)


class _AI(_Collection):
    def add_ai_voltage_chan(self, **kwargs: Any) -> None:
        self._add("add_ai_voltage_chan", kwargs["physical_channel"], kwargs)


class _AO(_Collection):
    def add_ao_voltage_chan(self, **kwargs: Any) -> None:
        self._add("add_ao_voltage_chan", kwargs["physical_channel"], kwargs)


class _CI(_Collection):
    def add_ci_ang_encoder_chan(self, **kwargs: Any) -> None:
        self._add("add_ci_ang_encoder_chan", kwargs["counter"], kwargs)


class _DO(_Collection):
    def add_do_chan(self, **kwargs: Any) -> None:
        self._add("add_do_chan", kwargs["lines"], kwargs)


class _DI(_Collection):
    def add_di_chan(self, **kwargs: Any) -> None:
        self._add("add_di_chan", kwargs["lines"], kwargs)


class _Timing:
    def __init__(self, task: FakeTask) -> None:
        self._task = task

    def cfg_samp_clk_timing(self, **kwargs: Any) -> None:
        self._task.fake.log.append((self._task.tid, "cfg_samp_clk_timing", kwargs))
        self._task.timing_kwargs = kwargs


class _Interpreter:
    def check_for_error(self, error_code: int) -> None:
        if error_code < 0:
            raise FakeDaqError("scripted wait error", error_code)


class FakeTask:
    def __init__(self, fake: FakeNidaqmx, tid: int) -> None:
        self.fake = fake
        self.tid = tid
        self._handle = 1000 + tid
        self._interpreter = _Interpreter()
        self.channels: list[str] = []
        self.kinds: set[str] = set()
        self.timing_kwargs: dict[str, Any] | None = None
        self.ai_channels = _AI(self, "ai")
        self.ao_channels = _AO(self, "ao")
        self.ci_channels = _CI(self, "ci")
        self.do_channels = _DO(self, "do")
        self.di_channels = _DI(self, "di")
        self.timing = _Timing(self)

    def _op(self, method: str, **kwargs: Any) -> None:
        self.fake.log.append((self.tid, method, kwargs))
        self.fake.maybe_fail(method, self.channels[0] if self.channels else "")

    def start(self) -> None:
        self._op("start")

    def stop(self) -> None:
        self._op("stop")

    def close(self) -> None:
        self._op("close")

    def read(self, **kwargs: Any) -> Any:
        self._op("read", **kwargs)
        values = [self.fake.next_input(ch) for ch in self.channels]
        return values[0] if len(values) == 1 else values

    def write(self, data: Any, **kwargs: Any) -> int:
        self._op("write", data=data, **kwargs)
        return 1


class FakeNidaqmx:
    """The nidaqmx calls the adapter makes, recorded; inputs scripted per physical channel."""

    def __init__(self) -> None:
        self.log: list[tuple[int, str, dict[str, Any]]] = []
        self.tasks: list[FakeTask] = []
        self.inputs: dict[str, list[Any]] = {}
        self.failures: dict[tuple[str, str], BaseException] = {}
        self.task_error: BaseException | None = None
        self.wait_results: list[tuple[int, bool]] = []
        self.wait_calls: list[tuple[int, float]] = []
        self.constants = FAKE_CONSTANTS
        self.errors = SimpleNamespace(
            DaqError=FakeDaqError,
            DaqNotFoundError=FakeDaqNotFoundError,
            DaqNotSupportedError=FakeDaqNotSupportedError,
            DaqFunctionNotSupportedError=FakeDaqFunctionNotSupportedError,
        )

        def wait_for_next_sample_clock(handle: int, timeout: float, is_late_ref: Any) -> int:
            self.wait_calls.append((handle, timeout))
            self.log.append((-1, "DAQmxWaitForNextSampleClock", {"timeout": timeout}))
            status, late = self.wait_results.pop(0) if self.wait_results else (0, False)
            is_late_ref._obj.value = int(late)
            return status

        windll = SimpleNamespace(DAQmxWaitForNextSampleClock=wait_for_next_sample_clock)
        self._lib = SimpleNamespace(
            lib_importer=SimpleNamespace(windll=windll, task_handle=ctypes.c_void_p),
            c_bool32=ctypes.c_uint,
        )

    # nidaqmx.Task
    def Task(self) -> FakeTask:  # noqa: N802 - the name nidaqmx uses
        if self.task_error is not None:
            raise self.task_error
        task = FakeTask(self, len(self.tasks))
        self.tasks.append(task)
        self.log.append((task.tid, "Task", {}))
        return task

    # scripting
    def script(self, channel: str, *values: Any) -> None:
        self.inputs[channel] = list(values)

    def next_input(self, channel: str) -> Any:
        queue = self.inputs.get(channel, [0.0])
        return queue.pop(0) if len(queue) > 1 else queue[0]

    def fail_once(self, method: str, channel: str, exc: BaseException) -> None:
        self.failures[(method, channel)] = exc

    def maybe_fail(self, method: str, channel: str) -> None:
        exc = self.failures.pop((method, channel), None)
        if exc is not None:
            raise exc

    # queries
    def task_of(self, channel: str) -> FakeTask:
        (task,) = [t for t in self.tasks if channel in t.channels]
        return task

    def calls(self, method: str, tid: int | None = None) -> list[tuple[int, dict[str, Any]]]:
        return [(t, kw) for t, m, kw in self.log if m == method and (tid is None or t == tid)]

    def index(self, tid: int, method: str, nth: int = 0) -> int:
        hits = [i for i, (t, m, _) in enumerate(self.log) if t == tid and m == method]
        return hits[nth]

    def writes(self, channel: str) -> list[Any]:
        task = self.task_of(channel)
        return [kw["data"] for _, kw in self.calls("write", task.tid)]
