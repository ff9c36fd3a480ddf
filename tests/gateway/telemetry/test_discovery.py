"""Home Assistant discovery and payload hygiene (interfaces §12), against a real Mosquitto.

The gateway runs with discovery on; every retained config under the prefix is collected
from the broker and checked against Home Assistant's schema for its component, written
here as data from Home Assistant's own source (home-assistant/core, 2025):

* ``homeassistant/components/mqtt/config.py`` ``MQTT_RO_SCHEMA``: ``state_topic``
  required; ``value_template``, ``qos``, ``encoding``;
* ``.../mqtt/schemas.py`` ``MQTT_ENTITY_COMMON_SCHEMA``, ``MQTT_AVAILABILITY_SCHEMA``
  (``availability_topic`` exclusive with ``availability``), ``MQTT_ENTITY_DEVICE_INFO_SCHEMA``
  (at least one of ``identifiers``/``connections``), ``MQTT_ORIGIN_INFO_SCHEMA`` (``name``
  required); ``default_entity_id`` (which replaced ``object_id``, removed in 2026.4);
* ``.../mqtt/sensor.py`` ``_PLATFORM_SCHEMA_BASE`` and
  ``validate_sensor_state_and_device_class_config`` (``options`` only with device class
  ``enum``, never with ``state_class`` or ``unit_of_measurement``);
* ``.../mqtt/binary_sensor.py`` ``PLATFORM_SCHEMA`` (``payload_on``/``payload_off``);
* ``.../sensor/const.py`` ``DEVICE_CLASS_UNITS``, ``SensorStateClass``,
  ``DEVICE_CLASS_STATE_CLASSES``;
* ``.../mqtt/discovery.py`` ``TOPIC_MATCHER`` (object ids of ``[a-zA-Z0-9_-]``).

Home Assistant drops keys it does not know (``REMOVE_EXTRA``) without a word, so an
unknown key here is a typo that would silently lose a setting: the checks refuse it.
"""

from __future__ import annotations

import json
import math
import re
import time
import types
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from config.links import MqttConfig
from drivers.mqtt import MqttLink
from gateway import __version__
from gateway.shared.rig_values import Face, in_face, rig_values
from gateway.telemetry.discovery import (
    OLDEST_RELEASE,
    discovery_configs,
    entity_id,
    topic_object_id,
)
from gateway.telemetry.payloads import tidy
from tests.support import deadline
from tests.support.broker import Broker, BrokerFactory, Observer
from tests.support.gateway_harness import running_system

RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"
PREFIX = "homeassistant"

# -- Home Assistant's schemas, as data (sources in the module docstring) -----------------

RO_KEYS = {"state_topic", "value_template", "qos", "encoding"}
AVAILABILITY_KEYS = {
    "availability",
    "availability_mode",
    "availability_template",
    "availability_topic",
    "payload_available",
    "payload_not_available",
}
ENTITY_COMMON_KEYS = {
    "device",
    "origin",
    "enabled_by_default",
    "entity_category",
    "entity_picture",
    "icon",
    "json_attributes_topic",
    "json_attributes_template",
    "object_id",
    "default_entity_id",
    "unique_id",
    "name",
}
COMPONENT_KEYS = {
    "sensor": RO_KEYS
    | AVAILABILITY_KEYS
    | ENTITY_COMMON_KEYS
    | {
        "device_class",
        "expire_after",
        "force_update",
        "last_reset_value_template",
        "options",
        "suggested_display_precision",
        "state_class",
        "unit_of_measurement",
    },
    "binary_sensor": RO_KEYS
    | AVAILABILITY_KEYS
    | ENTITY_COMMON_KEYS
    | {"device_class", "expire_after", "force_update", "off_delay", "payload_off", "payload_on"},
}
# What Home Assistant requires, and what interfaces §12 requires on top of it.
REQUIRED = {"state_topic"} | {"unique_id", "device", "availability_topic", "name"}
DEVICE_KEYS = {
    "identifiers",
    "connections",
    "manufacturer",
    "model",
    "model_id",
    "name",
    "hw_version",
    "serial_number",
    "sw_version",
    "via_device",
    "suggested_area",
    "configuration_url",
}
ORIGIN_KEYS = {"name", "sw_version", "support_url"}
STATE_CLASSES = {"measurement", "measurement_angle", "total", "total_increasing"}
# DEVICE_CLASS_UNITS of the classes a rig could use; an unlisted class fails the test.
SENSOR_CLASS_UNITS: dict[str, set[str | None]] = {
    "distance": {"mm", "cm", "m", "km", "in", "ft", "yd", "mi"},
    "duration": {"d", "h", "min", "s", "ms", "µs"},
    "wind_direction": {"°"},
    "enum": {None},
}
SENSOR_CLASS_STATE_CLASSES = {
    "distance": STATE_CLASSES,
    "duration": STATE_CLASSES,
    "wind_direction": {"measurement_angle"},
    "enum": set(),
}
STATE_CLASS_UNITS = {"measurement_angle": {"°"}}
BINARY_SENSOR_CLASSES = {
    *("battery", "battery_charging", "carbon_monoxide", "cold", "connectivity", "door"),
    *("garage_door", "gas", "heat", "light", "lock", "moisture", "motion", "moving"),
    *("occupancy", "opening", "plug", "power", "presence", "problem", "running", "safety"),
    *("smoke", "sound", "tamper", "update", "vibration", "window"),
}
TOPIC_MATCHER = re.compile(
    r"(?P<component>\w+)/(?:(?P<node_id>[a-zA-Z0-9_-]+)/)?(?P<object_id>[a-zA-Z0-9_-]+)/config"
)


def schema_problems(topic: str, config: dict[str, Any]) -> list[str]:
    """Everything Home Assistant (or §12) would refuse or silently drop in `config`."""
    problems: list[str] = []
    match = TOPIC_MATCHER.fullmatch(topic.removeprefix(f"{PREFIX}/"))
    if not topic.startswith(f"{PREFIX}/") or match is None:
        return [f"{topic}: not a discovery topic Home Assistant matches"]
    component = match["component"]
    if component not in COMPONENT_KEYS:
        return [f"{topic}: component {component} not checked here"]
    problems += [f"unknown key {k}" for k in sorted(set(config) - COMPONENT_KEYS[component])]
    problems += [f"missing key {k}" for k in sorted(REQUIRED - set(config))]
    if "availability" in config and "availability_topic" in config:
        problems.append("availability and availability_topic are exclusive")
    device = config.get("device", {})
    problems += [f"unknown device key {k}" for k in sorted(set(device) - DEVICE_KEYS)]
    if not (device.get("identifiers") or device.get("connections")):
        problems.append("device without identifiers or connections")
    origin = config.get("origin", {})
    problems += [f"unknown origin key {k}" for k in sorted(set(origin) - ORIGIN_KEYS)]
    if "origin" in config and "name" not in origin:
        problems.append("origin without name")
    entity = str(config.get("default_entity_id", f"{component}.x"))
    if not re.fullmatch(rf"{component}\.[a-z0-9_]+", entity):
        problems.append(f"default_entity_id {entity} is no entity id")
    for key in ("state_topic", "availability_topic", "json_attributes_topic"):
        if key in config and (not config[key] or any(c in config[key] for c in "+#")):
            problems.append(f"{key} {config[key]!r} is not a topic to subscribe to")
    if component == "sensor":
        problems += _sensor_problems(config)
    elif "device_class" in config and config["device_class"] not in BINARY_SENSOR_CLASSES:
        problems.append(f"binary_sensor device_class {config['device_class']}")
    return [f"{topic}: {p}" for p in problems]


def _sensor_problems(config: dict[str, Any]) -> list[str]:
    problems = []
    device_class = config.get("device_class")
    unit = config.get("unit_of_measurement")
    state_class = config.get("state_class")
    if state_class is not None and state_class not in STATE_CLASSES:
        problems.append(f"state_class {state_class}")
    if device_class is not None:
        if device_class not in SENSOR_CLASS_UNITS:
            problems.append(f"device_class {device_class} not known to this test")
        else:
            if unit not in SENSOR_CLASS_UNITS[device_class]:
                problems.append(f"unit {unit!r} with device_class {device_class}")
            if state_class is not None and state_class not in SENSOR_CLASS_STATE_CLASSES.get(
                device_class, set()
            ):
                problems.append(f"state_class {state_class} with device_class {device_class}")
    if state_class in STATE_CLASS_UNITS and unit not in STATE_CLASS_UNITS[state_class]:
        problems.append(f"unit {unit!r} with state_class {state_class}")
    if "options" in config:
        if not config["options"]:
            problems.append("empty options")
        if state_class or unit:
            problems.append("options with state_class or unit_of_measurement")
        if device_class != "enum":
            problems.append("options without device_class enum")
    precision = config.get("suggested_display_precision")
    if precision is not None and not (isinstance(precision, int) and precision >= 0):
        problems.append(f"suggested_display_precision {precision!r}")
    return problems


# -- the value templates ------------------------------------------------------------------


def render(template: str, payload: dict[str, Any]) -> str:
    """The template applied to a payload as Home Assistant does (``value_json``; a None
    renders "None"). With jinja2 installed, by jinja2; without, our templates are written
    in the part of Jinja that is also Python (conditional expressions, and/or, ``is
    none``, literals, ``| tojson``), which is evaluated as Python on attribute views."""
    try:
        import jinja2  # noqa: PLC0415 - optional
    except ImportError:
        inner = template.strip()
        assert inner.startswith("{{"), template
        assert inner.endswith("}}"), template
        expression = inner[2:-2].strip()
        for jinja, python in (
            (" is not none", " is not None"),
            (" is none", " is None"),
            (" is true", " is True"),
            (" is false", " is False"),
            (" else none", " else None"),
        ):
            expression = expression.replace(jinja, python)
        if expression.endswith("| tojson"):
            expression = f"tojson({expression.removesuffix('| tojson').strip()})"
        assert "|" not in expression, expression
        assert "__" not in expression, expression
        # Our own templates, on our own payloads, without builtins.
        value = eval(
            expression,
            {"__builtins__": {}},
            {"value_json": _view(payload), "tojson": lambda v: json.dumps(_plain(v))},
        )
        return str(value)
    env = jinja2.Environment(autoescape=False)
    env.filters["tojson"] = json.dumps
    return str(env.from_string(template).render(value_json=payload))


def _view(value: Any) -> Any:
    if isinstance(value, dict):
        return types.SimpleNamespace(**{k: _view(v) for k, v in value.items()})
    return value


def _plain(value: Any) -> Any:
    if isinstance(value, types.SimpleNamespace):
        return {k: _plain(v) for k, v in vars(value).items()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


# -- pure checks ---------------------------------------------------------------------------


def test_the_configuration_takes_topic_levels_and_refuses_wildcards() -> None:
    assert MqttConfig().discovery_prefix == "homeassistant"
    for good in ("", "homeassistant", "site-3/ha"):
        assert MqttConfig(discovery_prefix=good).discovery_prefix == good
    for bad in ("home/+", "#", "ha/", "/ha", "a//b", "x" * 129, "ha\x01"):
        with pytest.raises(ValidationError, match="discovery_prefix"):
            MqttConfig(discovery_prefix=bad)


def test_topics_and_entity_ids_keep_what_home_assistant_accepts(config: Any) -> None:
    assert topic_object_id("rig 7/ä", "lift") == "rig_7___lift"
    assert entity_id("sensor", "ZDY-01", "last_feed") == "sensor.zdy_01_last_feed"
    odd = config.model_copy(update={"rig_id": "Rig 7"})
    for topic, entity in discovery_configs(odd, "1").items():
        assert not schema_problems(topic, entity), schema_problems(topic, entity)
        assert entity["unique_id"].startswith("Rig 7_")
    off = config.model_copy(update={"mqtt": MqttConfig(discovery_prefix="")})
    assert discovery_configs(off, "1") == {}


@given(
    st.floats(allow_nan=False, allow_infinity=False, min_value=-1e9, max_value=1e9),
    st.sampled_from(["value_mm", "value_deg", "height_mm", "x", "b"]),
)
def test_published_lengths_and_angles_are_rounded_to_a_thousandth(value: float, key: str) -> None:
    pose = dict.fromkeys("xyzabc", 0.0)
    payload = {**pose, key: value} if key in pose else {key: value}
    published = tidy({"outer": [payload]})["outer"][0][key]
    assert published == round(value, 3)
    assert math.copysign(1.0, published) == 1.0 or published != 0.0  # no -0.0


@given(st.floats(min_value=-1e9, max_value=1e9), st.integers(-(2**31), 2**31))
def test_ages_are_whole_milliseconds_and_other_numbers_are_left(age: float, count: int) -> None:
    published = tidy({"age_ms": age, "count": count, "k": age, "why": ("a", "b")})
    assert published == {"age_ms": round(age), "count": count, "k": age, "why": ["a", "b"]}
    assert isinstance(published["age_ms"], int)


def test_rounding_keeps_a_pose_angle_in_its_range() -> None:
    pose = {"x": 1.00049, "y": -0.0004, "z": 2.0, "a": 179.9996, "b": 10.0, "c": -179.99}
    assert tidy(pose) == {"x": 1.0, "y": 0.0, "z": 2.0, "a": -180.0, "b": 10.0, "c": -179.99}


# -- against a real broker -----------------------------------------------------------------


def _link(broker: Broker, **config: Any) -> MqttLink:
    return MqttLink(broker.mqtt_config(**config), RIG, backoff_initial_s=0.05, backoff_max_s=0.2)


def _configs(observer: Observer) -> dict[str, dict[str, Any]]:
    return {
        m.topic: json.loads(m.payload)
        for m in observer.messages
        if m.topic.startswith(f"{PREFIX}/") and m.payload
    }


async def test_every_discovery_config_is_one_home_assistant_takes(
    broker: Broker, tmp_path: Path, model: Path
) -> None:
    link = _link(broker)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        expected = set(discovery_configs(system.config, __version__))
        shown = in_face(rig_values(system.config), Face.HOME_ASSISTANT)
        assert len(expected) == len(shown) > 6
        await system.feed()  # a last feed for its sensor
        with Observer(broker).connect(f"{PREFIX}/#", f"{BASE}/state", f"{BASE}/sensors") as ha:
            await ha.wait_for(lambda _: set(_configs(ha)) >= expected, 10.0, "configs")
            await ha.wait_topic(f"{BASE}/sensors")
            await ha.wait_for(
                lambda ms: any(
                    json.loads(m.payload)["last_feed"] for m in ms if m.topic == f"{BASE}/state"
                ),
                5.0,
                "a state with its last feed",
            )
            configs = _configs(ha)
            retained = {m.topic for m in ha.messages if m.retain}
            sensors = json.loads(ha.on(f"{BASE}/sensors")[-1].payload)
            state = json.loads(ha.on(f"{BASE}/state")[-1].payload)
            snapshot = system.gateway.tracker.snapshot(time.monotonic())
    assert set(configs) == expected
    assert expected <= retained
    problems = [p for topic, c in configs.items() for p in schema_problems(topic, c)]
    assert problems == []
    by_id = {c["unique_id"]: c for c in configs.values()}
    for name in ("lift", "translation", "angle"):
        entity = by_id[f"{RIG}_{name}"]
        assert entity["unit_of_measurement"] == ("°" if name == "angle" else "mm")
        assert entity["state_class"] == "measurement"
        # The rig holds still: what Home Assistant shows is the gateway's value, rounded.
        internal = getattr(snapshot, name).value
        assert render(entity["value_template"], sensors) == str(round(internal, 3))
    for entity in configs.values():
        assert entity["availability_topic"] == f"{BASE}/status"
        assert (entity["payload_available"], entity["payload_not_available"]) == (
            "online",
            "offline",
        )
        assert entity["device"] == {
            "identifiers": [RIG],
            "name": f"rodfeed {RIG}",
            "model": "ZDY4500LK",
            "manufacturer": "rodfeed",
            "sw_version": __version__,
        }
        if "json_attributes_template" in entity:
            assert isinstance(json.loads(render(entity["json_attributes_template"], state)), dict)
    assert render(by_id[f"{RIG}_state"]["value_template"], state) == state["state"]
    assert state["state"] in by_id[f"{RIG}_state"]["options"]
    robot = state["robot"]
    ready = robot["connected"] and robot["not_ready"] is None  # slow machines: not always
    assert render(by_id[f"{RIG}_robot_ready"]["value_template"], state) == (
        "ON" if ready else "OFF"
    )
    is_ready = {**state, "robot": {**robot, "connected": True, "not_ready": None, "ready": True}}
    assert render(by_id[f"{RIG}_robot_ready"]["value_template"], is_ready) == "ON"
    outcome = render(by_id[f"{RIG}_last_feed"]["value_template"], state)
    assert outcome == "placed"
    assert outcome in by_id[f"{RIG}_last_feed"]["options"]
    not_ready = {**state, "robot": {**robot, "not_ready": "servo off", "ready": False}}
    assert render(by_id[f"{RIG}_robot_ready"]["value_template"], not_ready) == "OFF"
    # Before the first telegram the robot's interlocks are unknown, not "off".
    unknown = {**state, "robot": {**robot, "servo": None}}
    assert render(by_id[f"{RIG}_robot_servo"]["value_template"], unknown) == "None"
    # A value under a part that is null (no model loaded) renders none, not an error.
    no_model = {**state, "model": None}
    assert render(by_id[f"{RIG}_model_id"]["value_template"], no_model) == "None"
    no_feed = {**state, "last_feed": None}
    assert render(by_id[f"{RIG}_last_feed"]["value_template"], no_feed) == "none"


async def test_the_published_payloads_are_rounded_and_name_their_units(
    broker: Broker, tmp_path: Path, model: Path
) -> None:
    link = _link(broker)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        with Observer(broker).connect(f"{BASE}/#") as watcher:
            await system.feed()
            await watcher.wait_topic(f"{BASE}/sensors")
            await watcher.wait_for(
                lambda ms: any(b'"placed"' in m.payload for m in ms), 5.0, "placed"
            )
            messages = list(watcher.messages)
    found: list[float] = []

    def walk(value: Any, key: str = "") -> None:
        if isinstance(value, dict):
            assert "value" not in value, f"a bare value under {key}: {value}"
            for k, v in value.items():
                walk(v, k)
        elif isinstance(value, list):
            for v in value:
                walk(v, key)
        elif isinstance(value, float) and (key.endswith(("_mm", "_deg")) or key in "xyzabc"):
            found.append(value)
            assert value == round(value, 3), (key, value)
        elif key.endswith("_ms") and value is not None:
            assert isinstance(value, int), (key, value)

    topics = {m.topic for m in messages}
    assert {f"{BASE}/{t}" for t in ("state", "sensors", "target", "events")} <= topics
    seqs = []
    for m in messages:
        if m.topic.endswith(("/state", "/sensors", "/target", "/events")):
            body = json.loads(m.payload)
            walk(body)
            if m.topic.endswith("/events"):
                seqs.append(body["seq"])
                assert body["time"].endswith("+00:00"), body["time"]
    assert len(found) > 20  # the walk saw the numbers it is about
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    sensors = json.loads([m for m in messages if m.topic.endswith("/sensors")][-1].payload)
    assert set(sensors["angle"]) >= {"value_deg", "count", "age_ms", "health"}
    assert "value_mm" in sensors["lift"]
    assert "value_mm" in sensors["translation"]


async def test_an_empty_prefix_publishes_no_discovery(
    broker: Broker, tmp_path: Path, model: Path
) -> None:
    link = _link(broker, discovery_prefix="")
    off = '[mqtt]\ndiscovery_prefix = ""\n'
    with Observer(broker).connect("#") as watcher:
        async with running_system(tmp_path, model=model, mqtt=link, extra_config=off):
            await watcher.wait_topic(f"{BASE}/state")
            await watcher.wait_topic(f"{BASE}/sensors", count=3)
        topics = {m.topic for m in watcher.messages}
    assert topics
    assert all(t.startswith(f"{BASE}/") for t in topics), topics


async def test_the_configs_come_back_after_a_broker_restart(
    broker_factory: BrokerFactory, tmp_path: Path, model: Path
) -> None:
    # No persistence: a restarted broker has forgotten every retained message.
    server = broker_factory()

    link = _link(server)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        expected = set(discovery_configs(system.config, __version__))
        with Observer(server).connect(f"{PREFIX}/#") as before:
            await before.wait_for(lambda _: set(_configs(before)) >= expected, 10.0, "first")
        connections = link.connections
        server.restart()
        await deadline.eventually(
            lambda: link.connected and link.connections > connections, 10.0, "reconnect"
        )
        with Observer(server).connect(f"{PREFIX}/#") as after:
            await after.wait_for(lambda _: set(_configs(after)) >= expected, 10.0, "again")
        # Retained again: a subscriber that comes later gets them from the broker.
        with Observer(server).connect(f"{PREFIX}/#") as late:
            await late.wait_for(lambda _: set(_configs(late)) >= expected, 10.0, "retained")
            assert all(m.retain for m in late.messages)
            again = _configs(late)
    assert again == {t: c for t, c in again.items() if t in expected}
    assert all(not schema_problems(t, c) for t, c in again.items())


# -- the oldest Home Assistant release that takes the configs ------------------------------

# What the MQTT sensor and entity schemas took, by release (Home Assistant's own changes:
# `options` for MQTT sensors in 2024.9, home-assistant/core#123248; `default_entity_id`,
# replacing `object_id`, in 2025.10). A key a release does not know it drops in silence.
ADDED_IN = {"options": (2024, 9), "default_entity_id": (2025, 10)}
# What an entity cannot do without: an enum sensor without its options is refused.
NEEDED = {"options"}


def dropped_by(release: tuple[int, int], config: dict[str, Any]) -> set[str]:
    return {key for key, since in ADDED_IN.items() if key in config and release < since}


def test_the_oldest_release_named_is_the_first_that_takes_every_config(config: Any) -> None:
    configs = discovery_configs(config, "1")
    oldest = tuple(int(part) for part in OLDEST_RELEASE.split("."))
    assert oldest == (2024, 9)

    def takes(release: tuple[int, int]) -> bool:
        return all(not (dropped_by(release, c) & NEEDED) for c in configs.values())

    assert takes(oldest)
    assert not takes((2024, 3))  # drops the enum sensors' options
    assert not takes((oldest[0], oldest[1] - 1))
    # Between 2024.9 and 2025.10 only the suggested entity ids are lost.
    assert {k for c in configs.values() for k in dropped_by((2025, 9), c)} == {"default_entity_id"}
