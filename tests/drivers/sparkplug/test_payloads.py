"""Sparkplug B payloads, made by `drivers.sparkplug.payloads` and read back with the
generated protobuf classes themselves (`sparkplug_b_pb2`), not with the module's own
readers: the schema is the judge, not the encoder's idea of it."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.sparkplug import sparkplug_b_pb2 as pb
from drivers.sparkplug.payloads import (
    BDSEQ,
    MAX_COMMAND_BYTES,
    MAX_COMMAND_METRICS,
    REBIRTH,
    Change,
    Datatype,
    MetricSpec,
    NodeTable,
    Refusal,
    Value,
    Write,
    birth,
    check_value,
    data,
    death,
    metric_value,
    next_bdseq,
    next_seq,
    parse_command,
)

LIFT = MetricSpec("sensors/lift/value", Datatype.DOUBLE, unit="mm", low=0.0, high=2400.0)
COUNT = MetricSpec("sensors/lift/count", Datatype.INT64)
READY = MetricSpec("robot/ready", Datatype.BOOLEAN, description="the robot takes a target")
STATE = MetricSpec("gateway/state", Datatype.STRING)
FEED = MetricSpec("Command/feed", Datatype.STRING, writable=True)
TABLE = NodeTable([LIFT, COUNT, READY, STATE, FEED])


def properties(metric: pb.Payload.Metric) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in zip(metric.properties.keys, metric.properties.values, strict=True):
        out[key] = (value.type, getattr(value, value.WhichOneof("value") or "is_null"))
    return out


def raw_value(metric: pb.Payload.Metric) -> Any:
    if metric.is_null:
        return None
    field = metric.WhichOneof("value")
    assert field is not None
    return getattr(metric, field)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


# -- NBIRTH -------------------------------------------------------------------------------


def test_a_birth_names_every_metric_with_alias_datatype_timestamp_and_unit() -> None:
    raw = birth(
        TABLE,
        {LIFT.name: 812.5, COUNT.name: -3, READY.name: True, STATE.name: "ready"},
        bdseq=7,
        timestamp_ms=1_700_000_000_123,
    )
    payload = pb.Payload.FromString(raw)
    assert payload.seq == 0
    assert payload.timestamp == 1_700_000_000_123
    names = [m.name for m in payload.metrics]
    assert names == [BDSEQ, REBIRTH, LIFT.name, COUNT.name, READY.name, STATE.name, FEED.name]
    aliases = [m.alias for m in payload.metrics]
    assert len(set(aliases)) == len(aliases)
    assert all(m.HasField("alias") and m.timestamp == payload.timestamp for m in payload.metrics)
    by_name = {m.name: m for m in payload.metrics}
    assert by_name[BDSEQ].datatype == pb.Int64
    assert by_name[BDSEQ].long_value == 7
    assert by_name[REBIRTH].datatype == pb.Boolean
    assert by_name[REBIRTH].WhichOneof("value") == "boolean_value"
    assert by_name[REBIRTH].boolean_value is False
    lift = by_name[LIFT.name]
    assert lift.datatype == pb.Double
    assert lift.double_value == 812.5
    assert properties(lift) == {
        "engUnit": (pb.String, "mm"),
        "engLow": (pb.Double, 0.0),
        "engHigh": (pb.Double, 2400.0),
    }
    # Int64 carries two's complement in the unsigned field.
    assert by_name[COUNT.name].long_value == 2**64 - 3
    assert by_name[READY.name].boolean_value is True
    assert properties(by_name[READY.name]) == {
        "documentation": (pb.String, "the robot takes a target")
    }
    assert by_name[STATE.name].string_value == "ready"
    # A value not given yet is an explicit null, with its datatype.
    assert by_name[FEED.name].is_null
    assert by_name[FEED.name].datatype == pb.String


def test_ndata_carries_aliases_and_values_only() -> None:
    raw = data(
        TABLE,
        [Change(LIFT.name, 813.0, 11), Change(READY.name, False, 12), Change(STATE.name, None, 13)],
        seq=42,
        timestamp_ms=14,
    )
    payload = pb.Payload.FromString(raw)
    assert payload.seq == 42
    assert payload.timestamp == 14
    assert [m.alias for m in payload.metrics] == [
        TABLE.alias[LIFT.name],
        TABLE.alias[READY.name],
        TABLE.alias[STATE.name],
    ]
    assert not any(m.HasField("name") or m.HasField("datatype") for m in payload.metrics)
    assert [m.timestamp for m in payload.metrics] == [11, 12, 13]
    assert [raw_value(m) for m in payload.metrics] == [813.0, False, None]


def test_ndeath_is_the_bdseq_alone_without_seq() -> None:
    payload = pb.Payload.FromString(death(bdseq=255, timestamp_ms=5))
    assert not payload.HasField("seq")
    assert [(m.name, m.datatype, m.long_value) for m in payload.metrics] == [(BDSEQ, pb.Int64, 255)]


def test_seq_and_bdseq_wrap_after_255() -> None:
    assert [next_seq(s) for s in (0, 254, 255)] == [1, 255, 0]
    assert [next_bdseq(s) for s in (0, 254, 255)] == [1, 255, 0]
    with pytest.raises(ValueError, match=r"0\.\.255"):
        data(TABLE, [], seq=256, timestamp_ms=0)


# -- values, round trips ------------------------------------------------------------------

_RANGES = {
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


def values_of(datatype: Datatype) -> st.SearchStrategy[Value]:
    if datatype in _RANGES:
        low, high = _RANGES[datatype]
        base: st.SearchStrategy[Value] = st.integers(low, high)
    elif datatype is Datatype.BOOLEAN:
        base = st.booleans()
    elif datatype in (Datatype.STRING, Datatype.TEXT):
        base = st.text(max_size=40)
    elif datatype is Datatype.FLOAT:
        # What a float32 holds exactly: the round trip is then exact.
        base = st.floats(width=32, allow_nan=False, allow_infinity=False)
    else:
        base = st.floats(allow_nan=False, allow_infinity=False)
    return st.none() | base


@st.composite
def tables_and_values(draw: st.DrawFn) -> tuple[NodeTable, dict[str, Value]]:
    types = draw(st.lists(st.sampled_from(list(Datatype)), min_size=1, max_size=12))
    specs = [MetricSpec(f"m/{i}", t, writable=True) for i, t in enumerate(types)]
    values = {spec.name: draw(values_of(spec.datatype)) for spec in specs}
    return NodeTable(specs), values


def _python(datatype: Datatype, metric: pb.Payload.Metric) -> Value:
    """The value as the schema's fields hold it, read here without the module's reader."""
    value = raw_value(metric)
    if value is None or datatype in (Datatype.BOOLEAN, Datatype.STRING, Datatype.TEXT):
        return value  # type: ignore[no-any-return]
    if datatype in (Datatype.FLOAT, Datatype.DOUBLE):
        return float(value)
    bits = 64 if datatype in (Datatype.INT64, Datatype.UINT64, Datatype.DATETIME) else 32
    signed = datatype in (Datatype.INT8, Datatype.INT16, Datatype.INT32, Datatype.INT64)
    return int(value - 2**bits if signed and value >= 2 ** (bits - 1) else value)


# Generation is cheap, but a loaded machine (CI on two cores) can make it look slow.
ROUND_TRIPS = settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)


@ROUND_TRIPS
@given(tables_and_values(), st.integers(0, 255), st.integers(0, 2**63 - 1))
def test_births_read_back_with_the_schema_give_every_value(
    table_values: tuple[NodeTable, dict[str, Value]], bdseq: int, stamp: int
) -> None:
    table, values = table_values
    payload = pb.Payload.FromString(birth(table, values, bdseq=bdseq, timestamp_ms=stamp))
    read = {m.name: m for m in payload.metrics}
    assert read[BDSEQ].long_value == bdseq
    for spec in table.metrics[2:]:
        metric = read[spec.name]
        assert metric.datatype == spec.datatype
        assert metric.alias == table.alias[spec.name]
        assert _python(spec.datatype, metric) == values[spec.name]


@ROUND_TRIPS
@given(tables_and_values(), st.integers(0, 255))
def test_data_read_back_with_the_schema_give_every_change(
    table_values: tuple[NodeTable, dict[str, Value]], seq: int
) -> None:
    table, values = table_values
    changes = [Change(name, value, n) for n, (name, value) in enumerate(values.items())]
    payload = pb.Payload.FromString(data(table, changes, seq=seq, timestamp_ms=1))
    assert payload.seq == seq
    got = [
        (table.by_alias[m.alias].name, _python(table.by_alias[m.alias].datatype, m))
        for m in payload.metrics
    ]
    assert got == list(values.items())


@ROUND_TRIPS
@given(tables_and_values())
def test_commands_made_with_the_schema_parse_to_their_writes(
    table_values: tuple[NodeTable, dict[str, Value]],
) -> None:
    table, values = table_values
    # An NCMD as a host writes it: by alias, or by name, with the birth's datatype.
    sent = pb.Payload(timestamp=1)
    expected: list[Write | Refusal] = []
    for n, (name, value) in enumerate(values.items()):
        spec = table.by_name[name]
        metric = sent.metrics.add(datatype=spec.datatype)
        if n % 2:
            metric.name = name
        else:
            metric.alias = table.alias[name]
        if value is None:
            metric.is_null = True
            expected.append(Refusal(f"{name!r} takes no null", spec))
            continue
        _fill(metric, spec.datatype, value)
        expected.append(Write(spec, value))
    writes = parse_command(table, sent.SerializeToString(), max_metrics=len(values))
    assert writes == expected


def _fill(metric: pb.Payload.Metric, datatype: Datatype, value: Value) -> None:
    if isinstance(value, bool):
        metric.boolean_value = value
    elif isinstance(value, str):
        metric.string_value = value
    elif isinstance(value, int):
        if datatype in (Datatype.INT64, Datatype.UINT64, Datatype.DATETIME):
            metric.long_value = value % 2**64
        else:
            metric.int_value = value % 2**32
    elif datatype is Datatype.FLOAT:
        metric.float_value = float(value or 0.0)
    else:
        metric.double_value = float(value or 0.0)


@pytest.mark.parametrize(
    ("datatype", "value", "why"),
    [
        (Datatype.INT8, 128, "outside"),
        (Datatype.UINT16, -1, "outside"),
        (Datatype.UINT64, 2**64, "outside"),
        (Datatype.INT32, True, "not a INT32"),
        (Datatype.BOOLEAN, 1, "not a BOOLEAN"),
        (Datatype.DOUBLE, math.nan, "not a finite"),
        (Datatype.DOUBLE, math.inf, "not a finite"),
        (Datatype.DOUBLE, "1", "not a DOUBLE"),
        (Datatype.FLOAT, 1e39, "32-bit"),
        (Datatype.STRING, 3, "not a STRING"),
        (Datatype.STRING, "\ud800", "surrogate"),
    ],
)
def test_values_that_a_datatype_cannot_hold_are_refused(
    datatype: Datatype, value: Value, why: str
) -> None:
    with pytest.raises(ValueError, match=why):
        check_value(datatype, value)


def test_a_float_is_the_nearest_float32() -> None:
    table = NodeTable([MetricSpec("f", Datatype.FLOAT)])
    payload = pb.Payload.FromString(birth(table, {"f": 0.1}, bdseq=0, timestamp_ms=0))
    (stored,) = struct.unpack("<f", struct.pack("<f", 0.1))
    assert payload.metrics[2].float_value == stored


# -- the table ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "names",
    [["a", "a"], ["Sensor", "sensor"], [BDSEQ], [REBIRTH.lower()]],
)
def test_a_table_refuses_names_that_collide(names: list[str]) -> None:
    with pytest.raises(ValueError, match="two metrics"):
        NodeTable([MetricSpec(n, Datatype.BOOLEAN) for n in names])


@pytest.mark.parametrize("name", ["", "a\nb", "a\x00", "/a", "a/", "a//b", " a", "x" * 257])
def test_a_metric_name_must_be_usable(name: str) -> None:
    with pytest.raises(ValueError, match="metric name"):
        MetricSpec(name, Datatype.BOOLEAN)


def test_a_range_must_be_finite_and_ordered() -> None:
    with pytest.raises(ValueError, match="finite"):
        MetricSpec("a", Datatype.DOUBLE, low=-math.inf)
    with pytest.raises(ValueError, match="above"):
        MetricSpec("a", Datatype.DOUBLE, low=2.0, high=1.0)


# -- NCMD refusals ------------------------------------------------------------------------


def ncmd(*metrics: dict[str, Any]) -> bytes:
    payload = pb.Payload(timestamp=1)
    for fields in metrics:
        payload.metrics.add(**fields)
    return payload.SerializeToString()


def reasons(raw: bytes) -> list[str]:
    return [item.reason for item in parse_command(TABLE, raw) if isinstance(item, Refusal)]


@pytest.mark.parametrize(
    ("raw", "why"),
    [
        (b"\xff\xff\xff", "not a Sparkplug B payload"),
        (b'{"metrics": []}', "not a Sparkplug B payload"),
        (b"x" * (MAX_COMMAND_BYTES + 1), "more than"),
        (b"", "without metrics"),
        (
            ncmd(*[{"name": REBIRTH, "boolean_value": True}] * (MAX_COMMAND_METRICS + 1)),
            "more than",
        ),
        (ncmd({"alias": 999, "boolean_value": True}), "no metric has alias 999"),
        (ncmd({"name": "nope", "boolean_value": True}), "no metric is named 'nope'"),
        (ncmd({"boolean_value": True}), "neither name nor alias"),
        (ncmd({"name": LIFT.name, "double_value": 1.0}), "read-only"),
        (ncmd({"name": BDSEQ, "long_value": 1}), "read-only"),
        (ncmd({"name": FEED.name, "long_value": 1}), "carries long_value"),
        (ncmd({"name": FEED.name, "datatype": pb.Int64, "string_value": "{}"}), "not datatype 4"),
        (ncmd({"name": FEED.name, "is_null": True}), "takes no null"),
        (ncmd({"name": FEED.name}), "carries no value"),
        (ncmd({"name": REBIRTH, "string_value": "true"}), "carries string_value"),
        (
            ncmd({"name": REBIRTH, "alias": TABLE.alias[FEED.name], "string_value": "{}"}),
            "is 'Command/feed', not",
        ),
    ],
)
def test_bad_commands_are_refused_as_data(raw: bytes, why: str) -> None:
    (found,) = reasons(raw)
    assert why in found


def _field(number: int, body: bytes) -> bytes:
    return _varint(number << 3 | 2) + _varint(len(body)) + body


@pytest.mark.parametrize(
    ("metric", "why"),
    [
        # proto2 keeps a string that is not UTF-8 as bytes: no text, refused.
        (_field(1, FEED.name.encode()) + _field(15, b"\xff\xfe"), "is not a STRING value"),
        (_field(1, b"\xff") + _field(15, b"{}"), "no metric is named"),
    ],
)
def test_text_that_is_not_utf8_is_refused(metric: bytes, why: str) -> None:
    (found,) = reasons(_field(2, metric))
    assert why in found


def test_a_command_by_name_or_alias_is_a_write() -> None:
    raw = ncmd(
        {"name": FEED.name, "string_value": '{"id": 1}'},
        {"alias": TABLE.alias[REBIRTH], "boolean_value": True},
    )
    assert parse_command(TABLE, raw) == [
        Write(FEED, '{"id": 1}'),
        Write(TABLE.by_name[REBIRTH], True),
    ]


@ROUND_TRIPS
@given(st.binary(max_size=512))
def test_no_bytes_make_the_command_reader_raise(raw: bytes) -> None:
    for item in parse_command(TABLE, raw):
        assert isinstance(item, Write | Refusal)


def test_a_deeply_nested_payload_is_refused() -> None:
    # Templates nest metrics: a payload nested past the runtime's recursion limit, put
    # together field by field (the runtime will not serialise one that deep).
    metric = b""
    for _ in range(300):
        template = b"\x12" + _varint(len(metric)) + metric  # Template.metrics = 2
        metric = b"\x92\x01" + _varint(len(template)) + template  # Metric.template_value = 18
    raw = b"\x12" + _varint(len(metric)) + metric  # Payload.metrics = 2
    (why,) = reasons(raw)
    assert "not a Sparkplug B payload" in why


def test_the_module_reader_reads_twos_complement_and_refuses_what_overflows() -> None:
    assert metric_value(pb.Payload.Metric(int_value=2**32 - 1), Datatype.INT8) == -1
    with pytest.raises(ValueError, match="outside"):
        metric_value(pb.Payload.Metric(int_value=128), Datatype.INT8)
    assert metric_value(pb.Payload.Metric(int_value=2**32 - 1), Datatype.INT32) == -1
    assert metric_value(pb.Payload.Metric(int_value=255), Datatype.UINT8) == 255
