"""Home Assistant MQTT discovery (interfaces §12): the retained configs that let Home
Assistant (and anything else that reads its discovery topics) find a rig by itself.
Pure: `discovery_configs` builds them from the configuration and the rig's description
(`gateway.shared.rig_values`: one entity per entry shown in Home Assistant, its unit the
entry's); the gateway publishes them retained through `MqttLink.publish_discovery`,
which re-sends them after every reconnect.

    <prefix>/<component>/<rig>_<object>/config      one per entity, e.g.
    <prefix>/sensor/<rig>_lift/config               lift, mm        from rodfeed/<rig>/sensors
    <prefix>/sensor/<rig>_state/config              gateway state   from rodfeed/<rig>/state
    <prefix>/binary_sensor/<rig>_robot_ready/config robot ready     from rodfeed/<rig>/state

A sensor's values come from the 10 Hz ``sensors`` topic, the rest from the retained
``state``. Every entity belongs to one device (identifiers ``[<rig>]``) and is available
while ``rodfeed/<rig>/status`` is ``online``; what an operator does not act on (counts,
ages, codes, the CAN bus) is under the device's diagnostics. Keys are Home Assistant's
full names, never the abbreviations, so that a person reading the broker understands
them. Home Assistant only discovers object ids of ``[a-zA-Z0-9_-]``: another character
of the rig id is written ``_`` in the topic (the unique ids keep the rig id as it is).

Releases: Home Assistant 2024.9 or later (the first whose MQTT sensor takes ``options``,
which the enum sensors need); 2025.10 or later for the entity ids rodfeed suggests
(``default_entity_id``; an older release drops the key and names the entity itself).
"""

from __future__ import annotations

import re
from typing import Any

from config.schema import RodfeedConfig
from gateway.shared.rig_values import (
    LAST_FEED_OUTCOMES,
    NO_FEED,
    Face,
    Kind,
    RigValue,
    Unit,
    in_face,
    rig_values,
)

Config = dict[str, Any]

__all__ = ["LAST_FEED_OPTIONS", "NO_FEED", "discovery_configs", "entity_id", "topic_object_id"]
LAST_FEED_OPTIONS = list(LAST_FEED_OUTCOMES)
OLDEST_RELEASE = "2024.9"
"""The oldest Home Assistant release that takes every config as rodfeed sends it."""


def topic_object_id(rig_id: str, name: str) -> str:
    """``<rig>_<name>`` with what Home Assistant does not take in a topic as ``_``."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", f"{rig_id}_{name}")


def entity_id(component: str, rig_id: str, name: str) -> str:
    """``<component>.<rig>_<name>`` as Home Assistant's entity ids are: a-z, 0-9, _."""
    slug = re.sub(r"[^a-z0-9]+", "_", f"{rig_id}_{name}".lower()).strip("_")
    return f"{component}.{slug}"


def _guarded(path: tuple[str, ...]) -> str:
    """``value_json.a.b`` with each part that may be null checked first (a last feed
    before any feed, a model not loaded): the template renders none, not an error."""
    full = "value_json." + ".".join(path)
    guards = ["value_json." + ".".join(path[:n]) for n in range(1, len(path))]
    return full if not guards else f"({full} if {' and '.join(guards)} else none)"


def _entity(value: RigValue, base: str) -> tuple[str, str, Config]:
    ha = value.ha
    assert ha is not None
    in_sensors = value.path[0] == "sensors"
    # A sensor's values come at the sensors rate on their own topic; the rest in `state`.
    topic, path = (
        (f"{base}/sensors", value.path[1:]) if in_sensors else (f"{base}/state", value.path)
    )
    got = _guarded(path)
    fields: Config = {"name": value.title, "state_topic": topic}
    if value.kind is Kind.BOOLEAN:
        # "None" is Home Assistant's unknown: no telegram yet is not "off".
        fields["value_template"] = (
            f"{{{{ 'ON' if {got} is true else ('OFF' if {got} is false else 'None') }}}}"
        )
        fields["payload_on"], fields["payload_off"] = "ON", "OFF"
    elif value.kind is Kind.ENUM:
        fallback = f"'{NO_FEED}'" if NO_FEED in value.options else "none"
        fields["value_template"] = f"{{{{ {got} if {got} is not none else {fallback} }}}}"
        fields["device_class"] = "enum"
        fields["options"] = list(value.options)
    else:
        # A stale sensor publishes null, which the template renders as None: Home
        # Assistant then shows the value as unknown rather than an old one.
        fields["value_template"] = f"{{{{ {got} }}}}"
    if value.unit is not None:
        fields["unit_of_measurement"] = value.unit.symbol
        fields["state_class"] = "measurement"
        fields["suggested_display_precision"] = 0 if value.unit is Unit.MS else 3
    if ha.device_class is not None:
        fields["device_class"] = ha.device_class
    if ha.diagnostic:
        fields["entity_category"] = "diagnostic"
    if ha.attributes is not None:
        part = "value_json." + ".".join(ha.attributes)
        leaf = ha.attributes[-1]
        attributes = f"{{'{leaf}': {part}}}" if value.path == ("state",) else f"({part} or {{}})"
        fields["json_attributes_topic"] = f"{base}/state"
        fields["json_attributes_template"] = f"{{{{ {attributes} | tojson }}}}"
    return ha.component, ha.object_id or "_".join(value.segments), fields


def discovery_configs(config: RodfeedConfig, sw_version: str) -> dict[str, Config]:
    """Topic → config of every entity; empty when ``[mqtt] discovery_prefix`` is empty."""
    prefix = config.mqtt.discovery_prefix
    if not prefix:
        return {}
    rig = config.rig_id
    base = f"rodfeed/{rig}"
    common: Config = {
        "availability_topic": f"{base}/status",
        "payload_available": "online",
        "payload_not_available": "offline",
        "device": {
            "identifiers": [rig],
            "name": f"rodfeed {rig}",
            "model": config.rig.model,
            "manufacturer": "rodfeed",
            "sw_version": sw_version,
        },
        "origin": {"name": "rodfeed", "sw_version": sw_version},
    }
    entities = [
        _entity(value, base)
        for value in in_face(rig_values(config), Face.HOME_ASSISTANT)
        if value.ha is not None
    ]
    return {
        f"{prefix}/{component}/{topic_object_id(rig, name)}/config": {
            **fields,
            "unique_id": f"{rig}_{name}",
            "default_entity_id": entity_id(component, rig, name),
            **common,
        }
        for component, name, fields in entities
    }
