"""The one vocabulary of commands: what the mailbox carries and what the safety layer is asked.

:class:`CommandKind` is what an operator's command is on the wire (the shared-memory mailbox
stores it as an integer, docs/shared-memory.md); :class:`Request` is a transition the safety
layer is asked for (:meth:`controller.control.safety.SafetyLayer.request`). :data:`REQUEST_OF`
says which commands are plain safety requests; the others (``SET_MODE``, ``ARM``,
``SET_LIMITS``, ``SET_ARM``, ``LOAD_PROGRAM``) carry a payload the station checks first, and
``FINISH`` is asked by the station itself when a program has played to its end.
"""

from __future__ import annotations

import enum

__all__ = ["REQUEST_KINDS", "REQUEST_OF", "CommandKind", "Request"]


class CommandKind(enum.IntEnum):
    """What a command asks the controller to do (the controller decides what that means)."""

    SET_MODE = 1
    POWER_ON = 2
    POWER_OFF = 3
    ARM = 4
    START = 5
    ABORT = 6
    STOP = 7
    RESET_FAULT = 8
    SET_LIMITS = 9
    LOAD_PROGRAM = 10
    ESTOP = 11
    RETURN_TO_RANGE = 12
    SET_ARM = 13


class Request(enum.StrEnum):
    """A transition of the safety layer's state machine (docs/safety.md)."""

    POWER_ON = "power_on"
    POWER_OFF = "power_off"
    ARM = "arm"
    START = "start"
    STOP = "stop"
    FINISH = "finish"
    ABORT = "abort"
    RESET = "reset"
    ESTOP = "estop"
    RETURN_TO_RANGE = "return_to_range"


#: The kinds :meth:`~controller.control.safety.SafetyLayer.request` knows, as strings.
REQUEST_KINDS: tuple[str, ...] = tuple(r.value for r in Request)

#: Commands without payload that are safety-layer requests.
REQUEST_OF: dict[CommandKind, Request] = {
    CommandKind.POWER_ON: Request.POWER_ON,
    CommandKind.POWER_OFF: Request.POWER_OFF,
    CommandKind.START: Request.START,
    CommandKind.STOP: Request.STOP,
    CommandKind.ABORT: Request.ABORT,
    CommandKind.RESET_FAULT: Request.RESET,
    CommandKind.ESTOP: Request.ESTOP,
    CommandKind.RETURN_TO_RANGE: Request.RETURN_TO_RANGE,
}
