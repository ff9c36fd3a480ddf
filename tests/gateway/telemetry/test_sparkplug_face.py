"""The Sparkplug face (gateway.telemetry.sparkplug): its metrics are the rig's table, its
values are read from the state document, its commands go through the gate of the MQTT
ones and are answered on ``Command/Result``. The edge here is a fake that records what it
is given; tests/gateway/service/test_gateway_sparkplug.py runs the real one."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
from collections.abc import AsyncIterator, Mapping
from typing import Any

import pytest

from config import RodfeedConfig
from drivers.mqtt.commands import AbortFields, Command, MotionFields, sign
from drivers.sparkplug import sparkplug_b_pb2 as pb
from drivers.sparkplug.payloads import (
    Datatype,
    NodeTable,
    Refusal,
    Value,
    Write,
    birth,
    parse_command,
)
from gateway.shared.rig_values import Face, Kind, in_face, read, rig_commands, rig_values
from gateway.telemetry.sparkplug import (
    ABORT_NOW,
    RESULT,
    SparkplugFace,
    markdown,
    metric_specs,
    sparkplug_gate,
)
from tests.gateway.telemetry.test_rig_values import document
from tests.support.paths import ROOT

NOW = dt.datetime(2026, 12, 22, 12, 0, tzinfo=dt.UTC)
KEY = b"0123456789abcdef0123456789abcdef"


class FakeEdge:
    """Takes values; gives the writes a test puts in."""

    def __init__(self, table: NodeTable) -> None:
        self.table = table
        self.values: dict[str, Value] = {}
        self.updates: list[dict[str, Value]] = []
        self.incoming: asyncio.Queue[Write | Refusal | None] = asyncio.Queue()

    def update(self, values: Mapping[str, Value]) -> None:
        for name in values:
            assert name in self.table, name
        self.updates.append(dict(values))
        self.values.update(values)

    async def writes(self) -> AsyncIterator[Write | Refusal]:
        while (item := await self.incoming.get()) is not None:
            yield item

    def write(self, name: str, value: Value) -> None:
        self.incoming.put_nowait(Write(self.table.by_name[name], value))

    def results(self) -> list[dict[str, Any]]:
        texts = [u.get(RESULT) for u in self.updates]
        return [json.loads(text) for text in texts if isinstance(text, str)]


def configured(config: RodfeedConfig, **sparkplug: Any) -> RodfeedConfig:
    return config.model_copy(
        update={"sparkplug": config.sparkplug.model_copy(update={"enabled": True, **sparkplug})}
    )


def face_of(config: RodfeedConfig) -> tuple[SparkplugFace, FakeEdge]:
    edge = FakeEdge(NodeTable(metric_specs(config)))
    return SparkplugFace(config, edge, sparkplug_gate(config), wall_clock=lambda: NOW), edge


async def taken(face: SparkplugFace, edge: FakeEdge, count: int) -> list[Command]:
    edge.incoming.put_nowait(None)
    return [c async for c in face.commands()][:count]


# -- the metrics -----------------------------------------------------------------------


def test_every_sparkplug_entry_of_the_table_is_a_metric_with_its_unit(
    config: RodfeedConfig,
) -> None:
    specs = {spec.name: spec for spec in metric_specs(config)}
    shown = in_face(rig_values(config), Face.SPARKPLUG)
    assert shown
    kinds = {
        Kind.NUMBER: Datatype.DOUBLE,
        Kind.INTEGER: Datatype.INT64,
        Kind.BOOLEAN: Datatype.BOOLEAN,
        Kind.TEXT: Datatype.STRING,
        Kind.ENUM: Datatype.STRING,
    }
    for value in shown:
        spec = specs.pop(value.name)
        assert spec.datatype is kinds[value.kind]
        assert spec.unit == (None if value.unit is None else value.unit.symbol)
        assert (spec.low, spec.high) == (value.range or (None, None))
        assert not spec.writable
        for option in value.options:
            assert spec.description is not None
            assert option in spec.description
    # What is left: the commands, abort's button and the result.
    commands = {f"Command/{c.name}" for c in rig_commands()}
    assert set(specs) == commands | {ABORT_NOW, RESULT}
    assert all(specs[name].writable for name in commands | {ABORT_NOW})
    assert not specs[RESULT].writable
    # Entries not in the face are not metrics.
    absent = [v.name for v in rig_values(config) if Face.SPARKPLUG not in v.faces]
    assert not set(absent) & {s.name for s in metric_specs(config)}


def test_the_units_are_the_tables_in_the_birth(config: RodfeedConfig) -> None:
    table = NodeTable(metric_specs(config))
    payload = pb.Payload.FromString(birth(table, {}, bdseq=0, timestamp_ms=1))
    units = {
        m.name: dict(zip(m.properties.keys, m.properties.values, strict=True))[
            "engUnit"
        ].string_value
        for m in payload.metrics
        if "engUnit" in m.properties.keys
    }
    assert units["sensors/lift/value"] == "mm"
    assert units["sensors/angle/value"] == "°"
    assert units["sensors/lift/age"] == "ms"


@pytest.mark.parametrize("fed", [True, False])
def test_update_hands_the_edge_every_value_of_the_document(
    config: RodfeedConfig, fed: bool
) -> None:
    face, edge = face_of(configured(config))
    doc = document(config, fed=fed)
    face.update(doc)
    for value in in_face(rig_values(config), Face.SPARKPLUG):
        assert edge.values[value.name] == read(doc, value)
    assert isinstance(edge.values["sensors/lift/value"], float)
    assert edge.values["state/state"] == "ready"


# -- commands ----------------------------------------------------------------------------


async def test_abort_is_taken_without_allow_commands_and_feed_is_refused(
    config: RodfeedConfig,
) -> None:
    face, edge = face_of(configured(config))
    edge.write("Command/abort", '{"id": "a1"}')
    edge.write("Command/feed", '{"id": "f1", "rod": 3}')
    commands = await taken(face, edge, 2)
    assert commands == [Command("abort", "a1", AbortFields(), source="sparkplug")]
    (refused,) = edge.results()
    assert refused["command"] == "feed"
    assert refused["id"] == "f1"
    assert refused["ok"] is False
    assert "sparkplug.allow_commands" in refused["error"]


async def test_feed_with_allow_commands_needs_a_user(config: RodfeedConfig) -> None:
    face, edge = face_of(configured(config, allow_commands=True))
    edge.write("Command/feed", '{"id": 1, "rod": 3}')
    assert await taken(face, edge, 1) == []
    assert "sparkplug.username is empty" in edge.results()[0]["error"]
    face, edge = face_of(configured(config, allow_commands=True, username="scada"))
    edge.write("Command/feed", '{"id": 1, "rod": 3}')
    assert await taken(face, edge, 1) == [
        Command("feed", 1, MotionFields(rod=3), source="sparkplug")
    ]


async def test_commissioning_needs_the_mqtt_switch_too(config: RodfeedConfig) -> None:
    face, edge = face_of(configured(config, allow_commands=True, username="scada"))
    edge.write("Command/reload", '{"id": 1}')
    assert await taken(face, edge, 1) == []
    assert "mqtt.allow_commissioning_commands" in edge.results()[0]["error"]


async def test_with_a_key_only_signed_commands_pass(config: RodfeedConfig, tmp_path: Any) -> None:
    key_file = tmp_path / "command.key"
    key_file.write_bytes(KEY)
    keyed = configured(config, allow_commands=True, username="scada").model_copy(
        update={"mqtt": config.mqtt.model_copy(update={"command_key_file": str(key_file)})}
    )
    face, edge = face_of(keyed)
    signed = sign("feed", {"id": 2, "rod": 4}, KEY, rig=config.rig_id, now=NOW, nonce="n-1")
    edge.write("Command/feed", '{"id": 1, "rod": 4}')
    edge.write("Command/feed", json.dumps(signed))
    edge.write("Command/feed", json.dumps(signed))  # a replay
    edge.write("Command/abort", '{"id": 3}')  # abort needs no signature
    commands = await taken(face, edge, 4)
    assert [(c.name, c.id, c.signed) for c in commands] == [("feed", 2, True), ("abort", 3, False)]
    errors = [r["error"] for r in edge.results()]
    assert "must be signed" in errors[0]
    assert "used before" in errors[1]


async def test_the_abort_button_aborts_and_false_does_nothing(config: RodfeedConfig) -> None:
    face, edge = face_of(configured(config))
    edge.write(ABORT_NOW, False)
    edge.write(ABORT_NOW, True)
    edge.write(ABORT_NOW, True)
    commands = await taken(face, edge, 3)
    assert [(c.name, c.id, c.source) for c in commands] == [
        ("abort", "sparkplug-abort-1", "sparkplug"),
        ("abort", "sparkplug-abort-2", "sparkplug"),
    ]


async def test_bad_json_and_refused_writes_are_answered(config: RodfeedConfig) -> None:
    face, edge = face_of(configured(config))
    edge.write("Command/abort", "{not json")
    edge.write("Command/abort", "[" * 100)
    edge.incoming.put_nowait(
        Refusal("'Command/feed' carries long_value", edge.table.by_name["Command/feed"])
    )
    edge.incoming.put_nowait(Refusal("no metric has alias 99"))  # names no command: silent
    assert await taken(face, edge, 4) == []
    results = edge.results()
    assert [r["command"] for r in results] == ["abort", "abort", "feed"]
    assert "not JSON" in results[0]["error"]
    assert "nested deeper" in results[1]["error"]
    assert "long_value" in results[2]["error"]
    assert [r["seq"] for r in results] == [1, 2, 3]


async def test_answers_go_on_the_result_metric_each_a_change(config: RodfeedConfig) -> None:
    face, edge = face_of(configured(config))
    command = Command("abort", "a", AbortFields(), source="sparkplug")
    await face.answer(command, ok=True, result={"ended": 0})
    await face.answer(command, ok=True, result={"ended": 0})
    await face.answer(command, ok=False, error="no")
    await face.answer(command, ok=True, result={"blob": "x" * 100_000})
    first, second, third, huge = edge.results()
    assert first == {"command": "abort", "id": "a", "ok": True, "result": {"ended": 0}, "seq": 1}
    assert second["seq"] == 2  # the same answer again is a new value
    assert third == {"command": "abort", "id": "a", "ok": False, "error": "no", "seq": 3}
    assert huge["ok"] is False
    assert "more than" in huge["error"]


def test_a_host_s_write_to_a_command_reaches_the_face_as_it_was_written(
    config: RodfeedConfig,
) -> None:
    # The NCMD a host sends for Command/feed, read by the edge's own reader.
    table = NodeTable(metric_specs(config))
    text = '{"id": "x", "rod": 2}'
    raw = pb.Payload(
        metrics=[pb.Payload.Metric(alias=table.alias["Command/feed"], string_value=text)]
    ).SerializeToString()
    assert parse_command(table, raw) == [Write(table.by_name["Command/feed"], text)]


def test_docs_sparkplug_lists_the_metrics(config: RodfeedConfig) -> None:
    page = (ROOT / "docs" / "sparkplug.md").read_text(encoding="utf-8")
    assert markdown(config) in page
