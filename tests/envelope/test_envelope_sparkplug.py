"""Interfaces §14 on the Sparkplug face: generated NCMD and STATE payloads against the
edge node's readers.

Whatever arrives on ``spBv1.0/<group>/NCMD/<node>``, `parse_command` gives writes and
refusals and never raises; a write is only ever of a writable metric, with a value its
datatype holds. Whatever arrives on the primary host's STATE topic, `parse_state` gives
a STATE or nothing, and never raises; `HostWatch` never goes back in time.
"""

from __future__ import annotations

import json
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from drivers.sparkplug import sparkplug_b_pb2 as pb
from drivers.sparkplug.host import HostState, HostVerdict, HostWatch, parse_state
from drivers.sparkplug.payloads import (
    MAX_COMMAND_METRICS,
    Datatype,
    MetricSpec,
    NodeTable,
    Refusal,
    Write,
    check_value,
    parse_command,
)
from tests.envelope import envelope

TABLE = NodeTable(
    [
        MetricSpec("sensors/lift/value", Datatype.DOUBLE, unit="mm"),
        MetricSpec("sensors/lift/count", Datatype.INT64),
        MetricSpec("robot/ready", Datatype.BOOLEAN),
        MetricSpec("Command/feed", Datatype.STRING, writable=True),
        MetricSpec("Command/abort", Datatype.STRING, writable=True),
        MetricSpec("Command/abort_now", Datatype.BOOLEAN, writable=True),
        MetricSpec("ticks", Datatype.UINT8, writable=True),
        MetricSpec("level", Datatype.INT16, writable=True),
        MetricSpec("ratio", Datatype.FLOAT, writable=True),
    ]
)
NAMES = st.sampled_from([*TABLE.by_name, "nope", "", "Command/FEED", "bdseq"]) | st.text(
    max_size=20
)
VALUE_FIELDS: dict[str, st.SearchStrategy[Any]] = {
    "int_value": st.integers(0, 2**32 - 1),
    "long_value": st.integers(0, 2**64 - 1),
    "float_value": st.floats(width=32),
    "double_value": st.floats(),
    "boolean_value": st.booleans(),
    "string_value": st.text(max_size=100),
    "bytes_value": st.binary(max_size=50),
}


@st.composite
def metrics(draw: st.DrawFn) -> dict[str, Any]:
    fields: dict[str, Any] = {}
    if draw(st.booleans()):
        fields["name"] = draw(NAMES)
    if draw(st.booleans()):
        fields["alias"] = draw(st.integers(0, len(TABLE) + 3) | st.integers(0, 2**64 - 1))
    if draw(st.booleans()):
        fields["datatype"] = draw(st.integers(0, 40) | st.integers(0, 2**32 - 1))
    if draw(st.integers(0, 9)) == 0:
        fields["is_null"] = True
    field = draw(st.sampled_from([None, *VALUE_FIELDS]))
    if field is not None:
        fields[field] = draw(VALUE_FIELDS[field])
    return fields


def _ncmd(metric_fields: list[dict[str, Any]]) -> bytes:
    payload = pb.Payload(timestamp=1)
    for fields in metric_fields:
        payload.metrics.add(**fields)
    return payload.SerializeToString()


commands = (
    st.builds(_ncmd, st.lists(metrics(), max_size=MAX_COMMAND_METRICS + 2))
    | st.binary(max_size=300)
    | st.builds(
        lambda raw, cut: raw[:cut],
        st.builds(_ncmd, st.lists(metrics(), max_size=4)),
        st.integers(0, 80),
    )
)


@envelope(examples=1500)
@given(raw=commands)
def test_no_ncmd_writes_what_its_metric_does_not_take(raw: bytes) -> None:
    for item in parse_command(TABLE, raw):
        if isinstance(item, Refusal):
            assert item.reason
            continue
        assert isinstance(item, Write)
        assert item.metric.writable
        assert item.value is not None
        assert check_value(item.metric.datatype, item.value) == item.value
        assert type(check_value(item.metric.datatype, item.value)) is type(item.value)


json_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
states = (
    st.binary(max_size=200)
    | st.builds(
        lambda d: json.dumps(d).encode(),
        st.dictionaries(
            st.sampled_from(["online", "timestamp", "bdSeq", "x"]), json_scalars, max_size=4
        ),
    )
    | st.builds(
        lambda online, stamp: json.dumps({"online": online, "timestamp": stamp}).encode(),
        st.booleans(),
        st.integers(-5, 2**64),
    )
)


@envelope(examples=1500)
@given(raws=st.lists(states, max_size=20))
def test_no_state_makes_the_host_watch_go_back_in_time(raws: list[bytes]) -> None:
    watch = HostWatch()
    last: int | None = None
    for raw in raws:
        state = parse_state(raw)
        verdict = watch.observe(raw)
        if state is None:
            assert verdict is HostVerdict.IGNORED
            continue
        assert isinstance(state, HostState)
        assert 0 <= state.timestamp_ms < 2**63
        if last is not None and state.timestamp_ms < last:
            assert verdict is HostVerdict.IGNORED
            continue
        last = state.timestamp_ms
        assert verdict is (HostVerdict.ONLINE if state.online else HostVerdict.OFFLINE)
        assert watch.online is state.online
