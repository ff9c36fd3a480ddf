"""Sparkplug B payloads of one edge node (Sparkplug 3.0, chapter 6): pure, no broker.

The bytes are made and read by the protobuf runtime with the specification's schema
(`sparkplug_b_pb2`, generated from `sparkplug_b.proto`); nothing here writes the wire
format by hand.

* `MetricSpec` describes one metric, generically (a name, a `Datatype`, a unit and a
  range): the driver knows nothing of the rig. `NodeTable` is the node's metrics with
  their aliases, the `bdSeq` and ``Node Control/Rebirth`` metrics the specification asks
  for first.
* `birth` (NBIRTH: every metric with its name, alias, datatype, timestamp, current value
  and properties: ``engUnit``, ``engLow``/``engHigh``, ``documentation``, as Ignition
  names its tag properties; ``seq`` 0), `data` (NDATA: aliases only, changed values),
  `death` (NDEATH: the ``bdSeq`` alone, no ``seq``).
* `parse_command` reads an NCMD into `Write`s of writable metrics (by name or alias) and
  `Refusal`s; it never raises for what the bytes hold: a payload that is not protobuf,
  too large, with too many metrics, an unknown name or alias, a metric that is not
  writable, of another datatype, null or out of range is a refusal.
* `next_seq` and `next_bdseq`: both count 0..255 and wrap.

Errors: `ValueError` for arguments that cannot be encoded (a table with two metrics of
one name, a value of the wrong type for its datatype); refusals are data.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum

from google.protobuf.message import DecodeError

from drivers.sparkplug import sparkplug_b_pb2 as pb

Value = bool | int | float | str | None
"""A metric's value as Python holds it; None is a null value (``is_null``)."""

BDSEQ = "bdSeq"
REBIRTH = "Node Control/Rebirth"
SEQ_MODULUS = 256
# An NCMD larger than this is refused unread. The largest write rodfeed takes is a
# command's JSON text (drivers.mqtt.commands.MAX_COMMAND_BYTES, 64 KiB), with room for
# the protobuf around it.
MAX_COMMAND_BYTES = 96 * 1024
MAX_COMMAND_METRICS = 16
MAX_NAME_CHARS = 256
# What one NDATA carries at most; more changes go out in the next one.
MAX_DATA_METRICS = 256


class Datatype(IntEnum):
    """The datatypes a `MetricSpec` may have: the specification's basic scalar types
    (their codes are `sparkplug_b_pb2.DataType`'s)."""

    INT8 = pb.Int8
    INT16 = pb.Int16
    INT32 = pb.Int32
    INT64 = pb.Int64
    UINT8 = pb.UInt8
    UINT16 = pb.UInt16
    UINT32 = pb.UInt32
    UINT64 = pb.UInt64
    FLOAT = pb.Float
    DOUBLE = pb.Double
    BOOLEAN = pb.Boolean
    STRING = pb.String
    DATETIME = pb.DateTime  # ms since the epoch, UTC
    TEXT = pb.Text


_INT_RANGES: dict[Datatype, tuple[int, int]] = {
    Datatype.INT8: (-(2**7), 2**7 - 1),
    Datatype.INT16: (-(2**15), 2**15 - 1),
    Datatype.INT32: (-(2**31), 2**31 - 1),
    Datatype.INT64: (-(2**63), 2**63 - 1),
    Datatype.UINT8: (0, 2**8 - 1),
    Datatype.UINT16: (0, 2**16 - 1),
    Datatype.UINT32: (0, 2**32 - 1),
    Datatype.UINT64: (0, 2**64 - 1),
    Datatype.DATETIME: (0, 2**63 - 1),
}
# The specification carries the signed types two's complement in the unsigned fields:
# up to 32 bits in int_value (uint32), 64 bits in long_value (uint64).
_LONG = frozenset({Datatype.INT64, Datatype.UINT64, Datatype.DATETIME})
_TEXT = frozenset({Datatype.STRING, Datatype.TEXT})
_FLOAT32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


@dataclass(frozen=True)
class MetricSpec:
    """One metric of the node. `unit`, `low`/`high` and `description` go into the birth
    as the properties ``engUnit``, ``engLow``/``engHigh`` and ``documentation``; only a
    `writable` metric is taken from an NCMD."""

    name: str
    datatype: Datatype
    unit: str | None = None
    low: float | None = None
    high: float | None = None
    description: str | None = None
    writable: bool = False

    def __post_init__(self) -> None:
        check_name(self.name)
        for bound in (self.low, self.high):
            if bound is not None and not math.isfinite(bound):
                raise ValueError(f"metric {self.name!r}: low and high must be finite")
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"metric {self.name!r}: low {self.low} is above high {self.high}")


def check_name(name: str) -> str:
    """A metric name: 1 to `MAX_NAME_CHARS` characters, no control character (``/``
    separates folders, as hosts such as Ignition read it); `ValueError` otherwise."""
    if not 1 <= len(name) <= MAX_NAME_CHARS or any(ord(c) < 0x20 or ord(c) == 0x7F for c in name):
        raise ValueError(
            f"metric name {name!r}: 1 to {MAX_NAME_CHARS} characters, no control character"
        )
    if name != name.strip() or "//" in name or name.startswith("/") or name.endswith("/"):
        raise ValueError(f"metric name {name!r}: no empty folder, no space at either end")
    return name


BDSEQ_SPEC = MetricSpec(BDSEQ, Datatype.INT64)
REBIRTH_SPEC = MetricSpec(REBIRTH, Datatype.BOOLEAN, writable=True)


class NodeTable:
    """The node's metrics in birth order, each with its alias (from 1, in that order):
    `BDSEQ_SPEC` and `REBIRTH_SPEC` first, then `metrics`. Names must differ, and not
    only in case (the specification asks that of hosts that fold case)."""

    def __init__(self, metrics: Iterable[MetricSpec]) -> None:
        self.metrics: tuple[MetricSpec, ...] = (BDSEQ_SPEC, REBIRTH_SPEC, *metrics)
        self.by_name: dict[str, MetricSpec] = {}
        self.alias: dict[str, int] = {}
        self.by_alias: dict[int, MetricSpec] = {}
        folded: set[str] = set()
        for alias, spec in enumerate(self.metrics, start=1):
            if spec.name.casefold() in folded:
                raise ValueError(
                    f"two metrics named {spec.name!r} (names must differ in more than case)"
                )
            folded.add(spec.name.casefold())
            self.by_name[spec.name] = spec
            self.alias[spec.name] = alias
            self.by_alias[alias] = spec

    def __len__(self) -> int:
        return len(self.metrics)

    def __contains__(self, name: object) -> bool:
        return name in self.by_name


# -- values ---------------------------------------------------------------------------------


def check_value(datatype: Datatype, value: Value) -> Value:
    """`value` as a metric of `datatype` holds it (an int for a float type is a float);
    `ValueError` when it cannot be one: wrong type, out of range, not finite."""
    if value is None:
        return None
    if datatype is Datatype.BOOLEAN:
        if isinstance(value, bool):
            return value
    elif datatype in _TEXT:
        if isinstance(value, str):
            _utf8(value)
            return value
    elif datatype in _INT_RANGES:
        if isinstance(value, int) and not isinstance(value, bool):
            low, high = _INT_RANGES[datatype]
            if not low <= value <= high:
                raise ValueError(f"{value} is outside {datatype.name}'s {low}..{high}")
            return value
    elif isinstance(value, int | float) and not isinstance(value, bool):
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{value} is not a finite number")
        if datatype is Datatype.FLOAT and abs(number) > _FLOAT32_MAX:
            raise ValueError(f"{value} does not fit a 32-bit float")
        return number
    raise ValueError(f"{value!r} ({type(value).__name__}) is not a {datatype.name} value")


def _utf8(text: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("not valid Unicode text (a lone surrogate)") from None


def _set_value(metric: pb.Payload.Metric, datatype: Datatype, value: Value) -> None:
    value = check_value(datatype, value)
    if value is None:
        metric.is_null = True
    elif isinstance(value, bool):
        metric.boolean_value = value
    elif isinstance(value, str):
        metric.string_value = value
    elif isinstance(value, int):
        if datatype in _LONG:
            metric.long_value = value % 2**64
        else:
            metric.int_value = value % 2**32
    elif datatype is Datatype.FLOAT:
        metric.float_value = value
    else:
        metric.double_value = value


def _signed(raw: int, bits: int) -> int:
    return raw - 2**bits if raw >= 2 ** (bits - 1) else raw


_BITS = {
    Datatype.INT8: 32,
    Datatype.INT16: 32,
    Datatype.INT32: 32,
    Datatype.INT64: 64,
}


def metric_value(metric: pb.Payload.Metric, datatype: Datatype) -> Value:
    """The value a metric of `datatype` carries, as `check_value` would give it;
    `ValueError` when the metric carries another kind of value, or one out of range."""
    if metric.is_null:
        return None
    field = metric.WhichOneof("value")
    value: Value
    if datatype is Datatype.BOOLEAN and field == "boolean_value":
        value = metric.boolean_value
    elif datatype in _TEXT and field == "string_value":
        value = metric.string_value
    elif datatype in _LONG and field == "long_value":
        value = metric.long_value
        if datatype is Datatype.INT64:
            value = _signed(value, 64)
    elif datatype in _INT_RANGES and datatype not in _LONG and field == "int_value":
        value = metric.int_value
        if datatype in _BITS:
            value = _signed(value, _BITS[datatype])
    elif datatype is Datatype.FLOAT and field == "float_value":
        value = metric.float_value
    elif datatype is Datatype.DOUBLE and field == "double_value":
        value = metric.double_value
    else:
        raise ValueError(f"a {datatype.name} metric carries {field or 'no value'}")
    return check_value(datatype, value)


# -- NBIRTH, NDATA, NDEATH ------------------------------------------------------------------


def _properties(metric: pb.Payload.Metric, spec: MetricSpec) -> None:
    entries: list[tuple[str, int, str | float]] = []
    if spec.unit is not None:
        entries.append(("engUnit", pb.String, spec.unit))
    if spec.low is not None:
        entries.append(("engLow", pb.Double, spec.low))
    if spec.high is not None:
        entries.append(("engHigh", pb.Double, spec.high))
    if spec.description is not None:
        entries.append(("documentation", pb.String, spec.description))
    for key, kind, value in entries:
        metric.properties.keys.append(key)
        prop = metric.properties.values.add()
        prop.type = kind
        if isinstance(value, str):
            prop.string_value = value
        else:
            prop.double_value = value


def birth(table: NodeTable, values: Mapping[str, Value], *, bdseq: int, timestamp_ms: int) -> bytes:
    """The NBIRTH: every metric of `table` with its current value (`values`; a missing
    one is null), ``seq`` 0, `bdseq` as the connect's will carried it."""
    payload = pb.Payload(timestamp=timestamp_ms, seq=0)
    for spec in table.metrics:
        metric = payload.metrics.add(
            name=spec.name,
            alias=table.alias[spec.name],
            timestamp=timestamp_ms,
            datatype=spec.datatype,
        )
        _properties(metric, spec)
        if spec is BDSEQ_SPEC:
            _set_value(metric, spec.datatype, bdseq)
        elif spec is REBIRTH_SPEC:
            _set_value(metric, spec.datatype, False)
        else:
            _set_value(metric, spec.datatype, values.get(spec.name))
    return payload.SerializeToString()


@dataclass(frozen=True)
class Change:
    """A metric's new value and when it changed (ms since the epoch, UTC)."""

    name: str
    value: Value
    timestamp_ms: int


def data(table: NodeTable, changes: Sequence[Change], *, seq: int, timestamp_ms: int) -> bytes:
    """An NDATA of `changes`, in their order: alias, timestamp and value (no name, no
    datatype: the birth gave them)."""
    if not 0 <= seq < SEQ_MODULUS:
        raise ValueError(f"seq {seq} is not in 0..255")
    payload = pb.Payload(timestamp=timestamp_ms, seq=seq)
    for change in changes:
        spec = table.by_name[change.name]
        metric = payload.metrics.add(alias=table.alias[spec.name], timestamp=change.timestamp_ms)
        _set_value(metric, spec.datatype, change.value)
    return payload.SerializeToString()


def death(*, bdseq: int, timestamp_ms: int) -> bytes:
    """The NDEATH: the ``bdSeq`` metric alone (by name: it is made before the birth
    gives aliases), and no ``seq``."""
    payload = pb.Payload(timestamp=timestamp_ms)
    metric = payload.metrics.add(name=BDSEQ, timestamp=timestamp_ms, datatype=pb.Int64)
    _set_value(metric, Datatype.INT64, bdseq)
    return payload.SerializeToString()


def next_seq(seq: int) -> int:
    """The ``seq`` after `seq`: 255 is followed by 0."""
    return (seq + 1) % SEQ_MODULUS


def next_bdseq(bdseq: int) -> int:
    """The ``bdSeq`` of the connect after one with `bdseq`: 255 is followed by 0."""
    return (bdseq + 1) % SEQ_MODULUS


# -- NCMD -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Write:
    """A value an NCMD writes to a writable metric."""

    metric: MetricSpec
    value: Value


@dataclass(frozen=True)
class Refusal:
    """A part of an NCMD that is not taken, and why; `metric` when it named a metric of
    the node (an answer can then say which)."""

    reason: str
    metric: MetricSpec | None = None


def read_payload(raw: bytes) -> pb.Payload:
    """The payload `raw` holds; `ValueError` when it is not a Sparkplug B payload."""
    try:
        return pb.Payload.FromString(raw)
    except (DecodeError, RecursionError) as exc:
        raise ValueError(f"not a Sparkplug B payload ({exc})") from exc


def parse_command(
    table: NodeTable,
    raw: bytes,
    *,
    max_bytes: int = MAX_COMMAND_BYTES,
    max_metrics: int = MAX_COMMAND_METRICS,
) -> list[Write | Refusal]:
    """The writes of one NCMD, in its order, each a `Write` or a `Refusal`; never raises
    for the bytes' sake."""
    if len(raw) > max_bytes:
        return [Refusal(f"NCMD of {len(raw)} bytes, more than {max_bytes}")]
    try:
        payload = read_payload(raw)
    except ValueError as exc:
        return [Refusal(str(exc))]
    if not payload.metrics:
        return [Refusal("NCMD without metrics")]
    if len(payload.metrics) > max_metrics:
        return [Refusal(f"NCMD of {len(payload.metrics)} metrics, more than {max_metrics}")]
    return [_write(table, metric) for metric in payload.metrics]


def _write(table: NodeTable, metric: pb.Payload.Metric) -> Write | Refusal:
    spec: MetricSpec | None = None
    if metric.HasField("alias"):
        spec = table.by_alias.get(metric.alias)
        if spec is None:
            return Refusal(f"no metric has alias {metric.alias}")
        if metric.HasField("name") and metric.name != spec.name:
            return Refusal(f"alias {metric.alias} is {spec.name!r}, not {metric.name!r}", spec)
    elif metric.HasField("name"):
        spec = table.by_name.get(metric.name)
        if spec is None:
            return Refusal(f"no metric is named {metric.name[:MAX_NAME_CHARS]!r}")
    else:
        return Refusal("a metric with neither name nor alias")
    if not spec.writable:
        return Refusal(f"{spec.name!r} is read-only", spec)
    if metric.HasField("datatype") and metric.datatype != spec.datatype:
        return Refusal(
            f"{spec.name!r} is {spec.datatype.name}, not datatype {metric.datatype}", spec
        )
    if metric.is_null:
        return Refusal(f"{spec.name!r} takes no null", spec)
    try:
        value = metric_value(metric, spec.datatype)
    except ValueError as exc:
        return Refusal(f"{spec.name!r}: {exc}", spec)
    return Write(spec, value)
