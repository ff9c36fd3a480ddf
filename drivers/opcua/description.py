"""What an OPC UA server shows, as plain data: pure, no asyncua.

A `Description` is objects (the segments of the paths), `Variable`s and `Method`s, each
at a browse path such as ``("Rig", "Sensors", "Lift", "Value")``: every segment but the
last is an object, created once. A variable has a `DataType`, a title (its DisplayName),
a description, and for a measurement its `Units` (EUInformation of OPC UA Part 8: the
UNECE common code, its numeric UnitId, in the namespace `UNECE_NAMESPACE`) and its range
(EURange); such a variable is an AnalogItemType. Every variable is read-only.

An `Update` is a value and its `Quality`; the quality becomes the value's StatusCode
(`STATUS_OF`), and a Bad one carries no value (OPC UA Part 4 §7.7.1: a Bad value is
null). Values are fitted to their types by `fit` (a value that does not fit is sent as
null with `Quality.CONFIGURATION`, never as something else).

A `Method` is a name at a path, its input and output `Argument`s, whether a session
without a user (anonymous, on loopback only) may call it, and its handler: an async
function from a `Call` (who calls, from where, the arguments by name, already of their
types: `read_arguments`) to an `Answer` (the outputs) or a `Refusal` (a kind, which
becomes the call's Bad StatusCode, and a message for the log).
"""

from __future__ import annotations

import math
import re
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from drivers.opcua import OpcUaConfigError

UNECE_NAMESPACE = "http://www.opcfoundation.org/UA/units/un/cefact"
# A browse name segment: what a client shows in a tree, and a string NodeId's part.
SEGMENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")
MAX_DEPTH = 8
MAX_NODES = 10_000
# A text value longer than this is cut (a `why` of many reasons, a model's path).
MAX_TEXT_CHARS = 4096
# A method's text argument longer than this is refused: no command has a field that long
# (a label is 64 characters), and a huge one should not travel into the command gate.
MAX_ARGUMENT_CHARS = 1024
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


class DataType(StrEnum):
    BOOLEAN = "Boolean"
    INT64 = "Int64"
    DOUBLE = "Double"
    STRING = "String"


class Quality(StrEnum):
    """What a value is worth; each is one StatusCode (`STATUS_OF`)."""

    GOOD = "good"
    UNCERTAIN = "uncertain"  # a reading that is there but not believed (a jump)
    WAITING = "waiting"  # nothing yet (no PDO since the start)
    NO_COMMUNICATION = "no_communication"  # it stopped coming (stale, heartbeat lost)
    SENSOR_FAILURE = "sensor_failure"  # the device says it failed (an emergency)
    DEVICE_FAILURE = "device_failure"  # not the device it should be, or two of them
    CONFIGURATION = "configuration"  # not usable as configured (not zeroed, no fit)


STATUS_OF: Mapping[Quality, str] = {
    Quality.GOOD: "Good",
    Quality.UNCERTAIN: "UncertainSensorNotAccurate",
    Quality.WAITING: "BadWaitingForInitialData",
    Quality.NO_COMMUNICATION: "BadNoCommunication",
    Quality.SENSOR_FAILURE: "BadSensorFailure",
    Quality.DEVICE_FAILURE: "BadDeviceFailure",
    Quality.CONFIGURATION: "BadConfigurationError",
}


def unit_id(code: str) -> int:
    """The EUInformation UnitId of a UNECE common code (OPC UA Part 8 §5.6.3): its
    characters as bytes of one integer, first the most significant (MMT: 5066068)."""
    if not 1 <= len(code) <= 3 or not code.isascii() or not code.isalnum():
        raise OpcUaConfigError(f"{code!r} is not a UNECE common code (1 to 3 letters/digits)")
    number = 0
    for char in code:
        number = (number << 8) | ord(char)
    return number


@dataclass(frozen=True)
class Units:
    """EUInformation: a UNECE common code, the symbol a client shows, and its name."""

    code: str
    display: str
    description: str

    @property
    def unit_id(self) -> int:
        return unit_id(self.code)


@dataclass(frozen=True)
class Variable:
    path: tuple[str, ...]
    datatype: DataType
    title: str
    description: str = ""
    units: Units | None = None
    range: tuple[float, float] | None = None


@dataclass(frozen=True)
class Argument:
    name: str
    datatype: DataType
    description: str = ""


@dataclass(frozen=True)
class Call:
    """A method call: its user (None: anonymous), its client's address, its arguments."""

    user: str | None
    address: str
    arguments: Mapping[str, Any]


@dataclass(frozen=True)
class Answer:
    """The outputs, in the order of the method's `outputs`."""

    outputs: tuple[Any, ...]


class RefusalKind(StrEnum):
    DENIED = "BadUserAccessDenied"  # not this user, not in this configuration
    INVALID = "BadInvalidArgument"  # the arguments do not make a command
    BUSY = "BadTooManyOperations"  # too much at once (a full queue)


@dataclass(frozen=True)
class Refusal:
    kind: RefusalKind
    message: str


Handler = Callable[[Call], Awaitable[Answer | Refusal]]


@dataclass(frozen=True)
class Method:
    path: tuple[str, ...]
    description: str
    inputs: tuple[Argument, ...]
    outputs: tuple[Argument, ...]
    handler: Handler = field(compare=False)
    anonymous: bool = False  # a session without a user may call it


@dataclass(frozen=True)
class Description:
    namespace: str
    variables: tuple[Variable, ...]
    methods: tuple[Method, ...] = ()
    # A description for an object (a path's prefix), shown by a client beside its name.
    objects: Mapping[tuple[str, ...], str] = field(default_factory=dict)

    def object_paths(self) -> list[tuple[str, ...]]:
        """Every object, parents before children, in the order they first appear."""
        seen: dict[tuple[str, ...], None] = {}
        for path in [v.path for v in self.variables] + [m.path for m in self.methods]:
            for end in range(1, len(path)):
                seen.setdefault(path[:end])
        return list(seen)


@dataclass(frozen=True)
class Update:
    path: tuple[str, ...]
    value: Any
    quality: Quality = Quality.GOOD


def check(description: Description) -> None:
    """`OpcUaConfigError` naming what a server could not show: a bad segment, a path
    twice, a path both a value and an object, a unit or a range that cannot be."""
    if not description.namespace or len(description.namespace) > 256:
        raise OpcUaConfigError("the namespace URI must be 1 to 256 characters")
    leaves = [v.path for v in description.variables] + [m.path for m in description.methods]
    if len(leaves) > MAX_NODES:
        raise OpcUaConfigError(f"{len(leaves)} nodes; at most {MAX_NODES}")
    seen: set[tuple[str, ...]] = set()
    for path in leaves:
        where = "/".join(path)
        if not 2 <= len(path) <= MAX_DEPTH or not all(SEGMENT.match(s) for s in path):
            raise OpcUaConfigError(
                f"{where!r}: a path is 2 to {MAX_DEPTH} segments of letters, digits and _"
            )
        if path in seen:
            raise OpcUaConfigError(f"{where!r} is given twice")
        seen.add(path)
    for path in description.object_paths():
        if path in seen:
            raise OpcUaConfigError(f"{'/'.join(path)!r} is both a value and an object")
    for variable in description.variables:
        _check_variable(variable)
    for method in description.methods:
        names = [a.name for a in method.inputs + method.outputs]
        if len(set(names)) != len(names) or not all(SEGMENT.match(n) for n in names):
            raise OpcUaConfigError(f"{'/'.join(method.path)!r}: arguments need distinct names")


def _check_variable(variable: Variable) -> None:
    where = "/".join(variable.path)
    if variable.units is not None:
        unit_id(variable.units.code)
    if variable.range is not None:
        low, high = variable.range
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise OpcUaConfigError(f"{where!r}: a range needs finite low < high")
    if (variable.units or variable.range) and variable.datatype not in (
        DataType.DOUBLE,
        DataType.INT64,
    ):
        raise OpcUaConfigError(f"{where!r}: units and a range are for numbers")


def fit(datatype: DataType, value: Any) -> tuple[Any, bool]:
    """(the value as its type, whether it fitted); None fits every type (no value)."""
    if value is None:
        return None, True
    if datatype is DataType.BOOLEAN:
        return (value, True) if isinstance(value, bool) else (None, False)
    if isinstance(value, bool):
        return None, False  # True is 1 to Python, but no measurement
    if datatype is DataType.INT64:
        if isinstance(value, int) and INT64_MIN <= value <= INT64_MAX:
            return value, True
        return None, False
    if datatype is DataType.DOUBLE:
        if isinstance(value, int | float) and math.isfinite(value):
            return float(value), True
        return None, False
    if isinstance(value, str):
        return value[:MAX_TEXT_CHARS], True
    return None, False


@dataclass(frozen=True)
class ArgumentProblem:
    """Why arguments cannot be read: a StatusCode name, and for one argument its index."""

    status: str
    index: int | None
    message: str


def read_arguments(method: Method, values: Sequence[Any]) -> dict[str, Any] | ArgumentProblem:
    """The call's values by name, each checked against its argument's type."""
    if len(values) < len(method.inputs):
        return ArgumentProblem("BadArgumentsMissing", None, f"{len(method.inputs)} arguments")
    if len(values) > len(method.inputs):
        return ArgumentProblem("BadTooManyArguments", None, f"{len(method.inputs)} arguments")
    read: dict[str, Any] = {}
    for index, (argument, value) in enumerate(zip(method.inputs, values, strict=True)):
        # An integer where a Double goes is the same number (fit takes it as a float).
        fitted, ok = fit(argument.datatype, value)
        if not ok or fitted is None:
            return ArgumentProblem(
                "BadTypeMismatch", index, f"{argument.name} must be a {argument.datatype}"
            )
        if isinstance(value, str) and len(value) > MAX_ARGUMENT_CHARS:
            return ArgumentProblem(
                "BadInvalidArgument",
                index,
                f"{argument.name}: at most {MAX_ARGUMENT_CHARS} characters",
            )
        read[argument.name] = fitted
    return read
