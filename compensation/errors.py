"""Errors of the numerical core. Drawn in `compensation/__init__.py`."""

from __future__ import annotations

from enum import IntEnum


class Reason(IntEnum):
    """Refusal reasons shared with the PLC protocol (interfaces §4)."""

    SENSOR_STALE = 0x81
    OUT_OF_RANGE = 0x82
    ROBOT_NOT_READY = 0x83
    NO_COMPENSATION = 0x84
    IMPLAUSIBLE = 0x85
    ROBOT_TIMEOUT = 0x86
    ABORTED = 0x87


class CompensationError(Exception):
    """Base of every error raised by `compensation`."""


class InputError(CompensationError, ValueError):
    """An argument or value that cannot be used."""


class TeachingDataError(InputError):
    """A teaching or query CSV that cannot be used; names the line."""

    def __init__(self, message: str, *, line: int | None = None, source: str = "") -> None:
        where = source or "input"
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {message}")
        self.line = line
        self.source = source


class ModelFileError(InputError):
    """A compensation model that cannot be read or does not fit this rig."""


class UnfittableError(InputError):
    """A teaching set that gives a method nothing to fit (the paper's method: no boundary
    line with enough taught poses). A caller comparing methods reports it and goes on."""


class Refusal(CompensationError):  # noqa: N818 - a refusal is an answer, not a fault
    """A query that cannot be answered, with the reason code of interfaces §4."""

    def __init__(self, reason: Reason, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
