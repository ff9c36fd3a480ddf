"""The one description of the rig (gateway.shared.rig_values) and every face it makes.

Each entry must appear in each of its faces, with the unit of the table, and in no face
it says it is absent from; a face that spells a value the table does not hold fails too.
The document is the gateway's own `state_document` of a rig that has fed once (every
part present), and of one that has not (the parts that can be null are null).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from config import RodfeedConfig
from drivers.can.canopen_frames import TpdoPosition
from drivers.can.encoders import EncoderTracker
from drivers.efort.telegram import RobotMode, RobotStatus
from gateway.cli.main import main
from gateway.dashboard.fields import sensor_value
from gateway.dashboard.model import SENSOR_ORDER, UNITS, Dashboard
from gateway.service.state import RobotView, StateView, state_document
from gateway.shared.rig_values import (
    ALL_FACES,
    SENSOR_UNITS,
    Face,
    GatewayState,
    Kind,
    RigValue,
    Unit,
    in_face,
    markdown,
    metric_families,
    read,
    rig_commands,
    rig_values,
)
from gateway.telemetry.discovery import discovery_configs
from gateway.telemetry.metrics import GatewayMetrics, MqttView
from gateway.telemetry.payloads import tidy
from tests.support.paths import ROOT


def document(config: RodfeedConfig, *, fed: bool) -> dict[str, Any]:
    tracker = EncoderTracker(config.can, config.sensors)
    for index, name in enumerate(("lift", "translation", "angle")):
        node = getattr(config.sensors, name).node_id
        tracker.observe(TpdoPosition(node, 1000 * (index + 1), 10.0), 10.0)
    status = RobotStatus(estop_clear=True, servo_enabled=True, mode=RobotMode.REMOTE)
    lo, hi = config.robot.workspace_min_mm, config.robot.workspace_max_mm
    middle = [(a + b) / 2 + 0.25 for a, b in zip(lo, hi, strict=True)]
    target = dict(zip("xyzabc", [*middle, 12.5, 88.0, -170.0], strict=True))
    last = {
        "command": "feed",
        "sequence": 7,
        "rod": 3,
        "source": "plc",
        "outcome": "placed",
        "code": 0x80,
        "message": "",
        "target": target,
    }
    return state_document(
        StateView(
            state=GatewayState.READY,
            why=(),
            time="2026-12-22T00:00:00+00:00",
            snapshot=tracker.snapshot(10.05),
            zeroed_at={},
            robot=RobotView(True, status, None),
            can={"bus": "active", "failure": None, "malformed_frames": 2},
            model={"id": "0123456789ab", "method": "kinematic+gp"} if fed else None,
            warnings={},
            last_feed=last if fed else None,
        )
    )


@pytest.fixture
def values(config: RodfeedConfig) -> tuple[RigValue, ...]:
    return rig_values(config)


def test_the_table_says_each_thing_once(values: tuple[RigValue, ...]) -> None:
    names = [v.name for v in values]
    assert len(names) == len(set(names))
    assert len({v.path for v in values}) == len(values)
    for value in values:
        assert re.fullmatch(r"[a-z_]+(/[a-z_]+)+", value.name), value.name
        assert value.title, value.name
        assert value.description, value.name
        # Absent from a face: the table says why.
        assert (value.faces == ALL_FACES) == (not value.absent), value.name
        assert (value.kind is Kind.ENUM) == bool(value.options), value.name
        # A key in the payload that carries a unit names it (height_mm, age_ms).
        leaf = value.path[-1]
        if value.unit is not None and leaf not in "xyzabc":
            assert leaf.endswith(f"_{value.unit.suffix}"), value.name
        if value.range is not None:
            assert value.range[0] < value.range[1], value.name
    for command in rig_commands():
        assert command.fields.__name__.endswith("Fields")


def test_units_name_themselves_in_every_convention() -> None:
    assert [(u.suffix, u.symbol, u.unece, u.base) for u in Unit] == [
        ("mm", "mm", "MMT", "meters"),
        ("deg", "°", "DD", "radians"),
        ("ms", "ms", "C26", "seconds"),
    ]
    # OPC UA Part 8: the common code's characters, 8 bits each ("MMT" = 0x4D4D54).
    assert Unit.MM.unece_id == 0x4D4D54
    assert Unit.DEG.unece_id == 0x4444
    assert Unit.DEG.to_base == pytest.approx(math.pi / 180)
    assert {name: u.suffix for name, u in SENSOR_UNITS.items()} == {
        "lift": "mm",
        "translation": "mm",
        "angle": "deg",
    }


@pytest.mark.parametrize("fed", [True, False])
def test_every_entry_is_in_the_mqtt_state(config: RodfeedConfig, fed: bool) -> None:
    doc = json.loads(json.dumps(tidy(document(config, fed=fed))))
    for value in rig_values(config):
        parent = doc
        for key in value.path[:-1]:
            parent = parent.get(key) if isinstance(parent, dict) else None
        if parent is None:
            # Only the parts that are null before a feed or a model may be missing.
            assert not fed, value.name
            assert value.path[0] in ("last_feed", "model"), value.name
            continue
        assert value.path[-1] in parent, value.name
        got = read(doc, value)
        if value.kind is Kind.NUMBER:
            assert isinstance(got, float), value.name
        elif value.kind is Kind.INTEGER:
            assert isinstance(got, int), value.name
        elif value.kind is Kind.BOOLEAN:
            assert isinstance(got, bool), value.name
        elif value.kind is Kind.ENUM:
            assert got in value.options, (value.name, got)
        else:
            assert isinstance(got, str), value.name
        if value.range is not None and isinstance(got, float) and value.quality is None:
            assert value.range[0] <= got <= value.range[1], value.name


def test_every_entry_shown_in_home_assistant_has_its_unit(config: RodfeedConfig) -> None:
    configs = discovery_configs(config, "1")
    by_id = {c["unique_id"]: c for c in configs.values()}
    shown = [v for v in rig_values(config) if Face.HOME_ASSISTANT in v.faces]
    assert all(v.ha is not None for v in shown)
    assert len(by_id) == len(shown)
    # Every entity is an entry: nothing in Home Assistant the table does not hold.
    for value in shown:
        assert value.ha is not None
        name = value.ha.object_id or "_".join(value.segments)
        entity = by_id[f"{config.rig_id}_{name}"]
        assert entity["name"] == value.title
        unit = None if value.unit is None else value.unit.symbol
        assert entity.get("unit_of_measurement") == unit, value.name
        component = "binary_sensor" if value.kind is Kind.BOOLEAN else "sensor"
        assert value.ha.component == component, value.name
        if value.kind is Kind.ENUM:
            assert entity["options"] == list(value.options)
        # The template reads the entry's path, not a spelling of its own.
        assert (
            ".".join(value.path[1 if value.path[0] == "sensors" else 0 :])
            in (entity["value_template"])
        )
    for value in rig_values(config):
        if Face.HOME_ASSISTANT not in value.faces:
            assert not any(value.title == c["name"] for c in configs.values()), value.name


class Source:
    def __init__(self, doc: dict[str, Any]) -> None:
        self.doc = doc

    def metrics_document(self) -> dict[str, Any]:
        return self.doc

    def metrics_can_frames(self) -> dict[str, int]:
        return {}

    def metrics_mqtt(self) -> MqttView | None:
        return None


def test_every_entry_has_one_prometheus_family_in_base_units(config: RodfeedConfig) -> None:
    values = rig_values(config)
    doc = document(config, fed=True)
    text = GatewayMetrics(Source(doc), values).page().body.decode()
    families = {f.name: f for f in text_string_to_metric_families(text)}
    for name, entries in metric_families(values).items():
        # One unit per family, and the unit is the family name's suffix (base units).
        assert len({v.unit for v in entries}) == 1, name
        unit = entries[0].unit
        family = families[name]
        if unit is not None:
            assert name.endswith(f"_{unit.base}"), name
        for value in entries:
            assert value.metric is not None
            own = dict(value.metric.labels)
            samples = [s for s in family.samples if own.items() <= s.labels.items()]
            got = read(doc, value)
            if value.kind is Kind.TEXT:
                assert samples[0].labels[value.segments[-1]] == got
            elif value.kind is Kind.ENUM:
                current = [s.labels[value.segments[-1]] for s in samples if s.value == 1.0]
                assert current == [got], value.name
                assert len(samples) == len(value.options), value.name
            else:
                expected = float(got) * (1.0 if unit is None else unit.to_base)
                assert [s.value for s in samples] == [pytest.approx(expected)], value.name
    shown = {v.name for v in values if Face.PROMETHEUS in v.faces}
    assert shown == {v.name for entries in metric_families(values).values() for v in entries}
    # The mixed family of the first version is gone: one unit per family.
    assert "rodfeed_sensor_value" not in families


def _on_the_page(dashboard: Dashboard, value: RigValue) -> Any:
    """What the dashboard's page is sent for an entry (its sections' JSON)."""
    head, *rest = value.path
    if head == "sensors":
        item = next(x for x in dashboard.section("r1", "sensors", 1.0) if x["name"] == rest[0])
        return item["value" if rest[1].startswith("value_") else rest[1]]
    if head == "last_feed":
        feed = dashboard.section("r1", "feeds", 1.0)[0]
        if rest[0] == "target":
            return feed["target"][rest[1]]
        return feed["stage" if rest[0] == "outcome" else "why" if rest[0] == "message" else rest[0]]
    here: Any = dashboard.section("r1", "state", 1.0)
    for key in value.path:
        here = here[key]
    return "; ".join(here) if isinstance(here, list) else here


def test_the_dashboard_shows_every_entry_of_its_face_in_the_table_s_units(
    config: RodfeedConfig,
) -> None:
    assert tuple(SENSOR_UNITS) == SENSOR_ORDER
    assert {name: unit.symbol for name, unit in SENSOR_UNITS.items()} == UNITS
    published = json.loads(json.dumps(tidy(document(config, fed=True))))
    dashboard = Dashboard()
    dashboard.apply("rodfeed/r1/status", b"online", 1.0)
    dashboard.apply("rodfeed/r1/state", json.dumps(published).encode(), 1.0)
    sensors = {x["name"]: x for x in dashboard.section("r1", "sensors", 1.0)}
    for value in in_face(rig_values(config), Face.DASHBOARD):
        expected = read(published, value)
        got = _on_the_page(dashboard, value)
        assert (got or "") == (expected or "") if value.kind is Kind.TEXT else got == expected, (
            value.name
        )
        if value.path[0] == "sensors" and value.unit is not None and value.quality:
            assert sensors[value.path[1]]["unit"] == value.unit.symbol, value.name
            number, unit = sensor_value(published["sensors"][value.path[1]])
            assert (number, unit) == (expected, value.unit.symbol)


def test_faces_with_fewer_entries_say_why(values: tuple[RigValue, ...]) -> None:
    for face in Face:
        missing = [v for v in values if v not in in_face(values, face)]
        assert all(v.absent for v in missing), face
    # Everything an operator acts on is in every face.
    for name in ("state/state", "sensors/lift/value", "robot/servo", "last_feed/outcome"):
        assert next(v for v in values if v.name == name).faces == ALL_FACES


def test_the_shipped_acl_lets_the_rig_write_exactly_its_discovery_configs(
    config: RodfeedConfig,
) -> None:
    acl = (ROOT / "deploy" / "mosquitto" / "rodfeed.acl").read_text()
    rig_block = acl.split(f"# >>> rig {config.rig_id}")[1].split(f"# <<< rig {config.rig_id}")[0]
    written = {
        line.removeprefix("topic write ")
        for line in rig_block.splitlines()
        if line.startswith("topic write homeassistant/")
    }
    assert written == set(discovery_configs(config, "1"))


def test_docs_rig_values_is_the_table(config: RodfeedConfig) -> None:
    page = (ROOT / "docs" / "rig-values.md").read_text()
    assert markdown(rig_values(config), rig_commands()) in page


def test_rodfeed_values_prints_every_entry_and_command(
    config: RodfeedConfig, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["values"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    names = [line["name"] for line in lines if "name" in line]
    assert names == [v.name for v in rig_values(config)]
    assert [line["command"] for line in lines if "command" in line] == [
        c.name for c in rig_commands()
    ]
    lift = next(line for line in lines if line.get("name") == "sensors/lift/value")
    assert (lift["unit"], lift["unece"], lift["prometheus"]) == (
        "mm",
        "MMT",
        "rodfeed_sensor_position_meters",
    )


def test_the_shipped_acl_gives_the_rig_its_own_sparkplug_node(config: RodfeedConfig) -> None:
    from drivers.sparkplug.topics import NodeTopics  # noqa: PLC0415 - protobuf's room

    acl = (ROOT / "deploy" / "mosquitto" / "rodfeed.acl").read_text()
    rig_block = acl.split(f"# >>> rig {config.rig_id}")[1].split(f"# <<< rig {config.rig_id}")[0]
    lines = {line for line in rig_block.splitlines() if "spBv1.0" in line}
    node = NodeTopics(config.sparkplug.group_id, config.sparkplug.edge_node_id or config.rig_id)
    assert lines == {
        f"topic write {node.nbirth}",
        f"topic write {node.ndata}",
        f"topic write {node.ndeath}",
        f"topic read {node.ncmd}",
        "topic read spBv1.0/STATE/+",
    }


def test_every_entry_is_a_sparkplug_metric_with_its_unit(config: RodfeedConfig) -> None:
    from drivers.sparkplug import sparkplug_b_pb2 as pb  # noqa: PLC0415 - protobuf's room
    from drivers.sparkplug.payloads import NodeTable, birth  # noqa: PLC0415
    from gateway.telemetry.sparkplug import metric_specs  # noqa: PLC0415

    specs = metric_specs(config)
    doc = document(config, fed=True)
    values = {v.name: read(doc, v) for v in in_face(rig_values(config), Face.SPARKPLUG)}
    # The birth's bytes, read back by the schema's own class: what a host sees.
    payload = pb.Payload.FromString(birth(NodeTable(specs), values, bdseq=0, timestamp_ms=1))
    metrics = {m.name: m for m in payload.metrics}
    for value in rig_values(config):
        if Face.SPARKPLUG not in value.faces:
            assert value.name not in metrics, value.name
            continue
        metric = metrics[value.name]
        properties = zip(metric.properties.keys, metric.properties.values, strict=True)
        units = [p.string_value for key, p in properties if key == "engUnit"]
        assert units == ([] if value.unit is None else [value.unit.symbol]), value.name


def test_every_entry_is_an_opcua_variable_with_its_unece_unit_and_range(
    config: RodfeedConfig,
) -> None:
    from gateway.telemetry.opcua import value_path, variable_of  # noqa: PLC0415 - asyncua's room

    for value in rig_values(config):
        if Face.OPCUA not in value.faces:
            continue
        variable = variable_of(value)
        assert variable.path == value_path(value)
        assert len(variable.path) == len(value.segments) + 1, value.name
        if value.unit is None:
            assert variable.units is None, value.name
        else:
            assert variable.units is not None, value.name
            assert (variable.units.code, variable.units.display) == (
                value.unit.unece,
                value.unit.symbol,
            )
            assert variable.units.unit_id == value.unit.unece_id
        assert variable.range == value.range, value.name
