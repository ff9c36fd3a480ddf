"""Home Assistant MQTT discovery (interfaces §12): the retained configs that let Home
Assistant (and anything else that reads its discovery topics) find a rig by itself.
Pure: `discovery_configs` builds them from the configuration; the gateway publishes
them retained through `MqttLink.publish_discovery`, which re-sends them after every
reconnect.

    <prefix>/sensor/<rig>_lift/config          lift, mm          from rodfeed/<rig>/sensors
    <prefix>/sensor/<rig>_translation/config   translation, mm   from rodfeed/<rig>/sensors
    <prefix>/sensor/<rig>_angle/config         angle, °          from rodfeed/<rig>/sensors
    <prefix>/sensor/<rig>_state/config         gateway state (enum)      from .../state
    <prefix>/binary_sensor/<rig>_robot_ready/config  robot ready  from .../state
    <prefix>/sensor/<rig>_last_feed/config     last feed's outcome (enum) from .../state

Every entity belongs to one device (identifiers ``[<rig>]``) and is available while
``rodfeed/<rig>/status`` is ``online``. Keys are Home Assistant's full names, never the
abbreviations, so that a person reading the broker understands them. Home Assistant
only discovers object ids of ``[a-zA-Z0-9_-]``: another character of the rig id is
written ``_`` in the topic (the unique ids keep the rig id as it is).
"""

from __future__ import annotations

import re
from typing import Any

from config.schema import RodfeedConfig
from drivers.can.encoders import SensorHealth
from drivers.can.plc_frames import Outcome
from gateway.service.state import GatewayState
from gateway.telemetry.payloads import SENSOR_UNITS, value_key

Config = dict[str, Any]

# What a dashboard shows for "no feed yet" (an enum sensor needs a value for it).
NO_FEED = "none"
# The outcomes' names, and the refusals that name themselves (an EMCY's 0x81).
_REFUSAL_NAMES = [h.refusal_name for h in SensorHealth if h.refusal_name is not None]
LAST_FEED_OPTIONS = list(
    dict.fromkeys([outcome.name.lower() for outcome in Outcome] + _REFUSAL_NAMES + [NO_FEED])
)
# Home Assistant's unit for degrees is the sign itself (homeassistant.const.DEGREE).
_HA_UNITS = {"mm": "mm", "deg": "°"}
_SENSOR_TITLES = {"lift": "Lift", "translation": "Translation", "angle": "Angle"}


def topic_object_id(rig_id: str, name: str) -> str:
    """``<rig>_<name>`` with what Home Assistant does not take in a topic as ``_``."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", f"{rig_id}_{name}")


def entity_id(component: str, rig_id: str, name: str) -> str:
    """``<component>.<rig>_<name>`` as Home Assistant's entity ids are: a-z, 0-9, _."""
    slug = re.sub(r"[^a-z0-9]+", "_", f"{rig_id}_{name}".lower()).strip("_")
    return f"{component}.{slug}"


# Longer than a screen: one entry per Home Assistant entity, listed as the operator sees them.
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
    entities: list[tuple[str, str, Config]] = []
    for sensor, unit in SENSOR_UNITS.items():
        reading: Config = {
            "name": _SENSOR_TITLES[sensor],
            "state_topic": f"{base}/sensors",
            # A stale sensor publishes null, which the template renders as None:
            # Home Assistant then shows the value as unknown rather than an old one.
            "value_template": f"{{{{ value_json.{sensor}.{value_key(sensor)} }}}}",
            "unit_of_measurement": _HA_UNITS[unit],
            "state_class": "measurement",
            "suggested_display_precision": 3,
        }
        if unit == "mm":
            reading["device_class"] = "distance"  # Home Assistant has no angle class
        entities.append(("sensor", sensor, reading))
    entities.append(
        (
            "sensor",
            "state",
            {
                "name": "State",
                "state_topic": f"{base}/state",
                "value_template": "{{ value_json.state }}",
                "device_class": "enum",
                "options": [state.value for state in GatewayState],
                "json_attributes_topic": f"{base}/state",
                "json_attributes_template": "{{ {'why': value_json.why} | tojson }}",
            },
        )
    )
    entities.append(
        (
            "binary_sensor",
            "robot_ready",
            {
                "name": "Robot ready",
                "state_topic": f"{base}/state",
                # Ready: the status telegram comes in and no interlock holds the robot
                # (manual mode, servo off, e-stop, alarm: interfaces §5).
                "value_template": "{{ 'ON' if value_json.robot.connected and "
                "value_json.robot.not_ready is none else 'OFF' }}",
                "payload_on": "ON",
                "payload_off": "OFF",
                "json_attributes_topic": f"{base}/state",
                "json_attributes_template": "{{ value_json.robot | tojson }}",
            },
        )
    )
    entities.append(
        (
            "sensor",
            "last_feed",
            {
                "name": "Last feed",
                "state_topic": f"{base}/state",
                "value_template": "{{ value_json.last_feed.outcome if value_json.last_feed "
                f"and value_json.last_feed.outcome else '{NO_FEED}' }}}}",
                "device_class": "enum",
                "options": LAST_FEED_OPTIONS,
                "json_attributes_topic": f"{base}/state",
                "json_attributes_template": "{{ (value_json.last_feed or {}) | tojson }}",
            },
        )
    )
    return {
        f"{prefix}/{component}/{topic_object_id(rig, name)}/config": {
            **fields,
            "unique_id": f"{rig}_{name}",
            "default_entity_id": entity_id(component, rig, name),
            **common,
        }
        for component, name, fields in entities
    }
