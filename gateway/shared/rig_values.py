"""The one description of the rig: every value rodfeed exposes, and every command.

Each face is derived from this table and spells no name or unit of its own:

    face             what it takes from an entry
    MQTT             `path` in the retained ``state`` document (a sensor's value key names
                     its unit: ``value_mm``; the ``sensors`` topic holds the sensor part)
    Home Assistant   `ha` (component, device class) and the unit's symbol
    Prometheus       `metric` (a family, in base units: metres, radians, seconds)
    dashboard        titles, units and the order of the sensors
    Sparkplug B      `name` as the metric's name, `kind` as its datatype, the unit
    OPC UA           `name` as the browse path, the unit's UNECE code, `range`

`rig_values(config)` is the table (ranges come from the configuration);
`rig_commands()` are the commands, whose fields are `drivers.mqtt.commands.FIELDS` (one
schema for every face that carries them). `read(document, value)` is an entry's value in
a ``state`` document, as the typed faces carry it (a list of reasons as one text, an
absent last feed as ``"none"``). An entry is in every face unless its `faces` say
otherwise, and then `absent` says why (tests/gateway/telemetry/test_rig_values.py checks
every face against the table). Pure: no links.

The service's own series (counted events: requests, frames, the feed latency; the MQTT
link) are Prometheus only and are `SERVICE_SERIES`, in the same terms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum, StrEnum
from typing import Any, Literal

from config.base import SENSOR_NAMES, SENSOR_VALUE_KEYS
from config.schema import RodfeedConfig
from drivers.can.encoders import SensorHealth
from drivers.can.error_frames import BusState
from drivers.can.plc_frames import Outcome
from drivers.efort.telegram import RobotMode
from drivers.mqtt.commands import FIELDS, CommandFields


class GatewayState(StrEnum):
    """The gateway's state (derived in `gateway.service.state`)."""

    STARTING = "starting"
    READY = "ready"
    FEEDING = "feeding"
    DEGRADED = "degraded"
    FAULT = "fault"
    STOPPING = "stopping"


class Unit(Enum):
    """A unit, as each face names it. `unece` is the UN/ECE Recommendation 20 common code
    and `unece_id` the number OPC UA's EUInformation carries for it (OPC UA Part 8: the
    code's characters, 8 bits each); `long_name` its name in words (EUInformation's
    Description); `base` and `to_base` are Prometheus' base unit."""

    MM = ("mm", "mm", "MMT", "millimetre", "meters", 1e-3)
    DEG = ("deg", "°", "DD", "degree", "radians", math.pi / 180.0)
    MS = ("ms", "ms", "C26", "millisecond", "seconds", 1e-3)

    def __init__(  # noqa: PLR0917 - an Enum member's value is one tuple, taken in order
        self, suffix: str, symbol: str, unece: str, long_name: str, base: str, to_base: float
    ) -> None:
        self.suffix = suffix
        self.symbol = symbol
        self.unece = unece
        self.long_name = long_name
        self.base = base
        self.to_base = to_base

    @property
    def unece_id(self) -> int:
        code = 0
        for char in self.unece:
            code = (code << 8) | ord(char)
        return code

    @classmethod
    def of_suffix(cls, suffix: str) -> Unit:
        return next(unit for unit in cls if unit.suffix == suffix)


class Kind(StrEnum):
    NUMBER = "number"
    INTEGER = "integer"
    BOOLEAN = "boolean"
    TEXT = "text"
    ENUM = "enum"


class Face(StrEnum):
    MQTT = "mqtt"
    HOME_ASSISTANT = "home_assistant"
    PROMETHEUS = "prometheus"
    DASHBOARD = "dashboard"
    SPARKPLUG = "sparkplug"
    OPCUA = "opcua"


ALL_FACES = frozenset(Face)


@dataclass(frozen=True)
class HomeAssistant:
    """How Home Assistant shows an entry: its component and, if any, device class;
    ``diagnostic`` entries are under the device's diagnostics, not its controls."""

    component: Literal["sensor", "binary_sensor"] = "sensor"
    device_class: str | None = None
    diagnostic: bool = False
    # The entity's object id after ``<rig>_`` (default: the entry's name, "/" as "_"); the
    # first entities keep theirs, so that Home Assistant keeps their history.
    object_id: str | None = None
    # A part of the state document shown as the entity's attributes (a list is wrapped
    # in an object under its last key).
    attributes: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Metric:
    """A Prometheus family: `family` gets the unit's base as its suffix (a family holds one
    unit), `labels` tell this entry's series apart. An ENUM is a state set (one series per
    option, 1 for the current one); a TEXT is a label of an ``_info`` family."""

    family: str
    labels: tuple[tuple[str, str], ...] = ()
    help: str = ""


@dataclass(frozen=True)
class RigValue:
    """One value of the rig. `name` is a path of ``/``-separated segments (the Sparkplug
    metric's name, the OPC UA browse path); `path` is where the ``state`` document holds
    it; `quality` the path of the health that says whether the value may be trusted;
    `faces` where it appears, `absent` why not in the others."""

    name: str
    title: str
    kind: Kind
    path: tuple[str, ...]
    description: str = ""
    unit: Unit | None = None
    range: tuple[float, float] | None = None
    options: tuple[str, ...] = ()
    quality: tuple[str, ...] | None = None
    ha: HomeAssistant | None = HomeAssistant()
    metric: Metric | None = None
    faces: frozenset[Face] = ALL_FACES
    absent: str = ""  # why the entry is not in every face

    @property
    def segments(self) -> tuple[str, ...]:
        return tuple(self.name.split("/"))

    @property
    def metric_name(self) -> str | None:
        """The Prometheus family's full name: base unit, ``_info`` for text."""
        if self.metric is None:
            return None
        if self.kind is Kind.TEXT:
            return f"{self.metric.family}_info"
        if self.unit is None:
            return self.metric.family
        return f"{self.metric.family}_{self.unit.base}"


@dataclass(frozen=True)
class RigCommand:
    name: str
    title: str
    who: Literal["always", "motion", "commissioning"]
    description: str
    fields: type[CommandFields]


@dataclass(frozen=True)
class Series:
    """One of the service's own Prometheus series (not a value of the rig)."""

    name: str
    kind: Literal["counter", "histogram", "gauge"]
    help: str
    labels: tuple[str, ...] = ()
    unit: Unit | None = None


# -- the options of the enumerations ---------------------------------------------------

NO_FEED = "none"
"""The last feed's outcome before any feed (an enum needs a value for it)."""
_REFUSAL_NAMES = [h.refusal_name for h in SensorHealth if h.refusal_name is not None]
LAST_FEED_OUTCOMES: tuple[str, ...] = tuple(
    dict.fromkeys([outcome.name.lower() for outcome in Outcome] + _REFUSAL_NAMES + [NO_FEED])
)
HEALTHS = tuple(h.value for h in SensorHealth)
ROBOT_MODES = tuple(m.name.lower() for m in RobotMode)
BUS_STATES = tuple(b.name.lower() for b in BusState)
STATES = tuple(s.value for s in GatewayState)

_SENSOR_TITLES: dict[str, str] = {
    "lift": "Lift",
    "translation": "Translation",
    "angle": "Angle",
}
_POSE_AXES = ("x", "y", "z", "a", "b", "c")

_TEXT_ONLY = frozenset({Face.MQTT, Face.DASHBOARD, Face.SPARKPLUG, Face.OPCUA})
_NOT_ON_THE_PAGE = ALL_FACES - {Face.DASHBOARD}
_LONG_TEXT = (
    "a text of up to kilobytes: Home Assistant takes 255 characters in a state (it is in "
    "the entity's attributes) and Prometheus takes numbers"
)
_NO_METRIC_TEXT = "a text that changes with every feed: a Prometheus label would grow without end"
SENSOR_UNITS: dict[str, Unit] = {
    name: Unit.of_suffix(key.rsplit("_", 1)[1])
    for name, key in zip(SENSOR_NAMES, SENSOR_VALUE_KEYS, strict=True)
}


def value_key(sensor: str) -> str:
    """``value_mm`` for the lift and translation sensors, ``value_deg`` for the angle: the
    key of a sensor's corrected value in every payload (never a bare ``value``)."""
    return f"value_{SENSOR_UNITS[sensor].suffix}"


def sensor_title(sensor: str) -> str:
    return _SENSOR_TITLES.get(sensor, sensor.title())


# Longer than a screen: the table itself, one entry per value, in the order a person reads
# the rig (state, sensors, robot, last feed, model, CAN).
def rig_values(config: RodfeedConfig) -> tuple[RigValue, ...]:
    """Every value rodfeed exposes, for this configuration (sensor ranges, workspace)."""
    values: list[RigValue] = [
        RigValue(
            "state/state",
            "State",
            Kind.ENUM,
            ("state",),
            "The gateway's state: ready to feed, feeding, or why not (degraded, fault)",
            options=STATES,
            ha=HomeAssistant(object_id="state", attributes=("why",)),
            metric=Metric("rodfeed_state", help="The gateway's state: 1 for the current one"),
        ),
        RigValue(
            "state/why",
            "Why",
            Kind.TEXT,
            ("why",),
            "Why the gateway is not ready, each reason in words ('; ' between them)",
            ha=None,
            faces=_TEXT_ONLY,
            absent=_LONG_TEXT,
        ),
    ]
    for sensor in SENSOR_NAMES:
        unit = SENSOR_UNITS[sensor]
        cfg = getattr(config.sensors, sensor)
        title = _SENSOR_TITLES[sensor]
        here = ("sensors", sensor)
        label = (("sensor", sensor),)
        values += [
            RigValue(
                f"sensors/{sensor}/value",
                title,
                Kind.NUMBER,
                (*here, value_key(sensor)),
                f"The {sensor} sensor's corrected value (null while it cannot be used)",
                unit=unit,
                range=(cfg.min_value, cfg.max_value),
                quality=(*here, "health"),
                ha=HomeAssistant(
                    device_class="distance" if unit is Unit.MM else None, object_id=sensor
                ),
                metric=Metric(
                    "rodfeed_sensor_position" if unit is Unit.MM else "rodfeed_sensor_angle",
                    label,
                    "Corrected sensor value" if unit is Unit.MM else "Corrected sensor angle",
                ),
            ),
            RigValue(
                f"sensors/{sensor}/count",
                f"{title} count",
                Kind.INTEGER,
                (*here, "count"),
                f"The {sensor} encoder's position count, as its TPDO carries it",
                ha=HomeAssistant(diagnostic=True),
                metric=Metric("rodfeed_sensor_encoder_position", label, "Encoder count"),
            ),
            RigValue(
                f"sensors/{sensor}/age",
                f"{title} age",
                Kind.NUMBER,
                (*here, "age_ms"),
                f"Time since the {sensor} sensor's last position PDO",
                unit=Unit.MS,
                ha=HomeAssistant(device_class="duration", diagnostic=True),
                metric=Metric(
                    "rodfeed_sensor_age", label, "Time since the sensor's last position PDO"
                ),
            ),
            RigValue(
                f"sensors/{sensor}/health",
                f"{title} health",
                Kind.ENUM,
                (*here, "health"),
                f"Whether the {sensor} sensor's value may be used, or why not",
                options=HEALTHS,
                ha=HomeAssistant(diagnostic=True),
                metric=Metric("rodfeed_sensor_health", label, "The sensor's health"),
            ),
        ]
    robot = ("robot",)
    values += [
        RigValue(
            "robot/ready",
            "Robot ready",
            Kind.BOOLEAN,
            (*robot, "ready"),
            "The robot's status telegram comes in and no interlock holds it",
            ha=HomeAssistant("binary_sensor", object_id="robot_ready", attributes=robot),
            metric=Metric("rodfeed_robot_ready", help="1 when the robot may be moved"),
            faces=_NOT_ON_THE_PAGE,
            absent="the operators' page derives 'ready to move' from robot/not_ready",
        ),
        RigValue(
            "robot/connected",
            "Robot connected",
            Kind.BOOLEAN,
            (*robot, "connected"),
            "The robot's status telegram comes in",
            ha=HomeAssistant("binary_sensor", "connectivity", diagnostic=True),
            metric=Metric("rodfeed_robot_connected", help="1 while the telegram comes in"),
        ),
        RigValue(
            "robot/mode",
            "Robot mode",
            Kind.ENUM,
            (*robot, "mode"),
            "The controller's operating mode (only remote and automatic let rodfeed move it)",
            options=ROBOT_MODES,
            metric=Metric("rodfeed_robot_mode", help="The robot's operating mode"),
        ),
        RigValue(
            "robot/servo",
            "Servo on",
            Kind.BOOLEAN,
            (*robot, "servo"),
            "The robot's servo power is on",
            ha=HomeAssistant("binary_sensor", "power"),
            metric=Metric("rodfeed_robot_servo_on", help="1 while the servo power is on"),
        ),
        RigValue(
            "robot/estop",
            "Emergency stop",
            Kind.BOOLEAN,
            (*robot, "estop"),
            "The robot's emergency stop is pressed (or its circuit open)",
            ha=HomeAssistant("binary_sensor", "safety"),
            metric=Metric("rodfeed_robot_estop", help="1 while the emergency stop holds"),
        ),
        RigValue(
            "robot/alarm",
            "Robot alarm",
            Kind.BOOLEAN,
            (*robot, "alarm"),
            "The robot controller has an active alarm",
            ha=HomeAssistant("binary_sensor", "problem"),
            metric=Metric("rodfeed_robot_alarm", help="1 while the controller has an alarm"),
        ),
        RigValue(
            "robot/not_ready",
            "Robot not ready",
            Kind.TEXT,
            (*robot, "not_ready"),
            "Why the robot must not move, in words (empty when it may)",
            ha=None,
            faces=_TEXT_ONLY,
            absent=_LONG_TEXT,
        ),
    ]
    feed = ("last_feed",)
    values += [
        RigValue(
            "last_feed/outcome",
            "Last feed",
            Kind.ENUM,
            (*feed, "outcome"),
            "The last feed's or unload's outcome (placed, or the refusal)",
            options=LAST_FEED_OUTCOMES,
            ha=HomeAssistant(object_id="last_feed", attributes=feed),
            metric=Metric("rodfeed_last_feed_outcome", help="The last feed's outcome"),
        ),
        RigValue(
            "last_feed/code",
            "Last feed code",
            Kind.INTEGER,
            (*feed, "code"),
            "The last answer's code to the PLC (0x80 placed, 0x81 … 0x88 refused)",
            ha=HomeAssistant(diagnostic=True),
            metric=Metric("rodfeed_last_feed_code", help="The last answer's code"),
            faces=_NOT_ON_THE_PAGE,
            absent="the operators' page says the outcome and its reason in words",
        ),
        RigValue(
            "last_feed/command",
            "Last feed command",
            Kind.TEXT,
            (*feed, "command"),
            "feed or unload",
            metric=Metric("rodfeed_last_feed", (), "The last request's command and source"),
        ),
        RigValue(
            "last_feed/source",
            "Last feed source",
            Kind.TEXT,
            (*feed, "source"),
            "Where the request came from: plc, mqtt, sparkplug or opcua",
            metric=Metric("rodfeed_last_feed", (), "The last request's command and source"),
        ),
        RigValue(
            "last_feed/message",
            "Last feed message",
            Kind.TEXT,
            (*feed, "message"),
            "The reason of a refusal, in words",
            ha=None,
            faces=_TEXT_ONLY,
            absent=_LONG_TEXT,
        ),
    ]
    lo, hi = config.robot.workspace_min_mm, config.robot.workspace_max_mm
    for index, axis in enumerate(_POSE_AXES):
        linear = index < 3
        values.append(
            RigValue(
                f"last_feed/target/{axis}",
                f"Last target {axis.upper()}",
                Kind.NUMBER,
                (*feed, "target", axis),
                f"The last target written to the robot: {axis.upper()}"
                + (" (world frame)" if linear else " (Z-Y-Z Euler angle)"),
                unit=Unit.MM if linear else Unit.DEG,
                range=(lo[index], hi[index]) if linear else (-180.0, 180.0),
                ha=HomeAssistant(device_class="distance" if linear else None, diagnostic=True),
                metric=Metric(
                    "rodfeed_last_target_position" if linear else "rodfeed_last_target_angle",
                    (("axis", axis),),
                    "The last target written to the robot",
                ),
            )
        )
    values += [
        RigValue(
            "model/id",
            "Model",
            Kind.TEXT,
            ("model", "id"),
            "The compensation model in use: the first 12 hex digits of its SHA-256",
            metric=Metric("rodfeed_model", (), "The compensation model in use"),
        ),
        RigValue(
            "model/method",
            "Model method",
            Kind.TEXT,
            ("model", "method"),
            "The compensation method of the model in use",
            metric=Metric("rodfeed_model", (), "The compensation model in use"),
        ),
        RigValue(
            "can/bus",
            "CAN bus",
            Kind.ENUM,
            ("can", "bus"),
            "The CAN controller's fault confinement state",
            options=BUS_STATES,
            ha=HomeAssistant(diagnostic=True),
            metric=Metric("rodfeed_can_bus_state", help="The CAN controller's state"),
            faces=_NOT_ON_THE_PAGE,
            absent="a diagnostic: on the operators' page a bus that stops the rig is in its why",
        ),
        RigValue(
            "can/malformed_frames",
            "Malformed CAN frames",
            Kind.INTEGER,
            ("can", "malformed_frames"),
            "CAN frames on the rig's ids that could not be read, since the start",
            ha=HomeAssistant(diagnostic=True),
            metric=Metric("rodfeed_can_malformed_frames", help="Malformed frames since start"),
            faces=_NOT_ON_THE_PAGE,
            absent="a diagnostic for the integrator, not the operators' page",
        ),
    ]
    return tuple(values)


def rig_commands() -> tuple[RigCommand, ...]:
    """The commands every face that takes commands offers, in one order."""
    words = {
        "feed": ("Feed", "motion", "Place a rod on the feed axis (rod: its number)"),
        "unload": ("Unload", "motion", "Take the rod off the feed axis back to the box"),
        "abort": ("Abort", "always", "End the request in progress and every one queued"),
        "teach": ("Teach", "commissioning", "Record the robot's pose here as a taught pose"),
        "zero": ("Zero", "commissioning", "Set a sensor's zero point to a known value"),
        "refit": ("Refit", "commissioning", "Fit a new model from the teaching file"),
        "reload": ("Reload", "commissioning", "Read the model and the zero points again"),
    }
    return tuple(
        RigCommand(name, title, who, description, FIELDS[name])  # type: ignore[arg-type]
        for name, (title, who, description) in words.items()
    )


SERVICE_SERIES: tuple[Series, ...] = (
    Series("rodfeed_can_frames_total", "counter", "CAN frames received, by kind", ("kind",)),
    Series(
        "rodfeed_plc_requests_total",
        "counter",
        "PLC requests, by command and the outcome of their last answer",
        ("command", "outcome"),
    ),
    Series(
        "rodfeed_feed_latency_seconds",
        "histogram",
        "Seconds from a feed or unload request frame to the mailbox write",
        unit=Unit.MS,
    ),
    Series("rodfeed_mqtt_connected", "gauge", "1 when connected to the MQTT broker"),
    Series("rodfeed_mqtt_buffered_events", "gauge", "Events held until the broker takes them"),
)


# -- reading an entry from a state document ---------------------------------------------


def raw(document: Mapping[str, Any], value: RigValue) -> Any:
    """What the document holds at the entry's path (None when a part is absent)."""
    here: Any = document
    for key in value.path:
        if not isinstance(here, Mapping):
            return None
        here = here.get(key)
    return here


def read(document: Mapping[str, Any], value: RigValue) -> Any:
    """The entry's value as a typed face carries it: a number, a bool, a text; None when
    there is none (a sensor never seen, no robot telegram yet)."""
    got = raw(document, value)
    if value.kind is Kind.TEXT:
        if isinstance(got, list):
            return "; ".join(str(part) for part in got)
        return "" if got is None else str(got)
    if value.kind is Kind.ENUM:
        if got is None and value.path[0] == "last_feed":
            return NO_FEED
        return got if isinstance(got, str) else None
    if value.kind is Kind.BOOLEAN:
        return got if isinstance(got, bool) else None
    if isinstance(got, bool) or not isinstance(got, int | float):
        return None
    if not math.isfinite(got):
        return None
    return int(got) if value.kind is Kind.INTEGER else float(got)


def is_good(document: Mapping[str, Any], value: RigValue) -> bool:
    """Whether the value may be trusted now: its quality reads ``ok`` (True without one)."""
    if value.quality is None:
        return True
    here: Any = document
    for key in value.quality:
        here = here.get(key) if isinstance(here, Mapping) else None
    return bool(here == SensorHealth.OK.value)


def in_face(values: tuple[RigValue, ...], face: Face) -> tuple[RigValue, ...]:
    return tuple(v for v in values if face in v.faces)


def metric_families(values: tuple[RigValue, ...]) -> dict[str, list[RigValue]]:
    """Each Prometheus family's entries, by the family's full name (a family's entries
    share one unit by construction: the unit is in the name)."""
    families: dict[str, list[RigValue]] = {}
    for value in values:
        name = value.metric_name
        if name is not None and Face.PROMETHEUS in value.faces:
            families.setdefault(name, []).append(value)
    return families


# -- the table as people read it (`rodfeed values`, docs/rig-values.md) ------------------


def entry_json(value: RigValue) -> dict[str, Any]:
    """One entry as `rodfeed values` prints it: every face's spelling of it."""
    return {
        "name": value.name,
        "title": value.title,
        "kind": value.kind.value,
        "unit": None if value.unit is None else value.unit.symbol,
        "unece": None if value.unit is None else value.unit.unece,
        "state_path": ".".join(value.path),
        "prometheus": value.metric_name if Face.PROMETHEUS in value.faces else None,
        "range": None if value.range is None else list(value.range),
        "options": list(value.options) or None,
        "faces": [face.value for face in Face if face in value.faces],
        "absent": value.absent or None,
        "description": value.description,
    }


def _field_words(schema: Mapping[str, Any], required: bool) -> str:
    """A field of a command's JSON schema in words: ``integer 0…65535, optional``."""
    kinds = [k for k in schema.get("anyOf", [schema]) if k.get("type") != "null"]
    words = []
    for kind in kinds:
        text = kind.get("type", "value")
        if "enum" in kind:
            text = " / ".join(str(option) for option in kind["enum"])
        if "minimum" in kind and "maximum" in kind:
            text += f" {kind['minimum']:g}…{kind['maximum']:g}"
        if "maxLength" in kind:
            text += f" of at most {kind['maxLength']} characters"
        words.append(text)
    return " or ".join(words) + ("" if required else ", optional")


def command_json(command: RigCommand) -> dict[str, Any]:
    schema = command.fields.model_json_schema()
    required = set(schema.get("required", ()))
    fields = {
        name: _field_words(field_schema, name in required)
        for name, field_schema in schema.get("properties", {}).items()
        if name not in ("command", "rig")
    }
    return {
        "command": command.name,
        "title": command.title,
        "who": command.who,
        "fields": fields,
        "description": command.description,
    }


def markdown(values: tuple[RigValue, ...], commands: tuple[RigCommand, ...]) -> str:
    """The table of docs/rig-values.md (that page is this text; a test keeps it so)."""
    short = {
        Face.MQTT: "M",
        Face.HOME_ASSISTANT: "H",
        Face.PROMETHEUS: "P",
        Face.DASHBOARD: "D",
        Face.SPARKPLUG: "S",
        Face.OPCUA: "O",
    }
    lines = [
        "| name (Sparkplug metric, OPC UA path) | kind | unit (UNECE) | `state` path "
        "| Prometheus family | faces | description |",
        "|---|---|---|---|---|---|---|",
    ]
    for v in values:
        unit = "" if v.unit is None else f"{v.unit.symbol} ({v.unit.unece})"
        family = v.metric_name if Face.PROMETHEUS in v.faces and v.metric_name else ""
        faces = "".join(short[f] for f in Face if f in v.faces)
        extra = f" ({', '.join(v.options)})" if v.options else ""
        lines.append(
            f"| `{v.name}` | {v.kind.value}{extra} | {unit} | `{'.'.join(v.path)}` "
            f"| {f'`{family}`' if family else ''} | {faces} | {v.description} |"
        )
    lines += ["", "| command | who | fields | description |", "|---|---|---|---|"]
    for c in commands:
        fields = "; ".join(f"`{k}`: {t}" for k, t in command_json(c)["fields"].items())
        lines.append(f"| `{c.name}` | {c.who} | {fields or '—'} | {c.description} |")
    return "\n".join(lines) + "\n"
