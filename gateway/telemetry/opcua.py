"""The gateway's OPC UA face (`[opcua]`, docs/opcua.md): the rig as OPC UA shows it,
derived from the one description of the rig (`gateway.shared.rig_values`), served by
`drivers.opcua`.

The address space, in the namespace `NAMESPACE`::

    Objects/Rig                    the rig (its description names the rig id)
      State/State, State/Why       each entry of `rig_values` with Face.OPCUA, at its
      Sensors/Lift/Value …         name as the browse path (each segment in PascalCase:
      Robot/Ready … NotReady       last_feed → LastFeed), of its kind's type (number:
      LastFeed/Outcome … Target/X  Double, integer: Int64, boolean: Boolean, text and
      Model/Id, Model/Method       enumeration: String, its options in the description),
      Can/Bus …                    with EngineeringUnits (the unit's UNECE code) and
                                   EURange where the entry has them
      Abort(), Feed(Rod), …        each command of `rig_commands`, its input arguments
                                   the fields of its schema (drivers.mqtt.commands.FIELDS)

A value's StatusCode is its quality: an entry with a health (a sensor's value) is Good
when the health is ``ok``, Uncertain when ``implausible`` (the value is there but not
believed), and Bad otherwise, with no value (`QUALITY_OF_HEALTH`); a value the document
lacks (no robot telegram yet) is BadWaitingForInitialData.

The task ``opcua`` (`OpcUaFace.run`) reads the ``state`` document at the sensors' rate
(`[service] sensors_rate_hz`) and writes what changed in one batch; the feed path never
waits for it.

A method call becomes the JSON the MQTT command would carry (``{"id": "opcua-N", field:
value …}``) and goes through a `drivers.mqtt.commands.CommandGate` of its own
(``source="opcua"``), then `Commands.handle`, as an MQTT command does. Who may call:

* ``Abort``: every session the server admits (anonymous ones on loopback too): the MQTT
  rule, "abort is always accepted".
* ``Feed``, ``Unload``: a user's session, with `[opcua] allow_commands`; ``Teach``,
  ``Zero``, ``Refit``, ``Reload``: the same, and `[mqtt] allow_commissioning_commands`
  (as for Sparkplug's commands). Anything else is BadUserAccessDenied.

OPC UA sessions are authenticated by the server (certificate and password): the gate
takes no command key (`[mqtt] command_key_file` signs the commands that come through a
broker, MQTT's and Sparkplug's). A call is answered with ``Ok`` (Boolean), ``Result``
(the MQTT result as JSON text) and ``Error`` (text): at once, or, for Feed and Unload,
when their cycle ends (the gateway's answerer ``opcua``), at most `answer_wait_s` later
(then ``Ok`` false and the request still goes on: LastFeed tells its end).

Errors: a configuration the server cannot take (unreadable certificates, a password hash
beyond its bounds) is `drivers.opcua.OpcUaConfigError`, raised when the face is built;
a bind failure is `OpcUaBindError`, which the gateway says and serves on without it.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import itertools
import json
import logging
import types
import typing
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any

from config.schema import RodfeedConfig
from drivers.can.encoders import SensorHealth
from drivers.mqtt.commands import (
    MOTION_COMMANDS,
    Command,
    CommandGate,
    CommandRefusal,
)
from drivers.opcua import OpcUaConfigError, OpcUaSecurityError, OpcUaServerError
from drivers.opcua.access import Security
from drivers.opcua.description import (
    Answer,
    Argument,
    Call,
    DataType,
    Description,
    Method,
    Quality,
    Refusal,
    RefusalKind,
    Units,
    Update,
    Variable,
)
from drivers.opcua.server import Endpoint, Limits, OpcUaServer
from drivers.passwords import PasswordHashError, parse_hash
from drivers.repeats import Repeats
from gateway.shared.rig_values import (
    Face,
    Kind,
    RigCommand,
    RigValue,
    command_json,
    in_face,
    raw,
    read,
)
from gateway.telemetry.payloads import tidy

log = logging.getLogger("rodfeed.opcua")

NAMESPACE = "urn:rodfeed:rig"
ROOT = "Rig"
OUTPUTS = (
    Argument("Ok", DataType.BOOLEAN, "Whether the command was carried out"),
    Argument("Result", DataType.STRING, "What it did, as JSON (the MQTT result's)"),
    Argument("Error", DataType.STRING, "Why not, in words (empty when Ok)"),
)
_KIND_TYPE = {
    Kind.NUMBER: DataType.DOUBLE,
    Kind.INTEGER: DataType.INT64,
    Kind.BOOLEAN: DataType.BOOLEAN,
    Kind.TEXT: DataType.STRING,
    Kind.ENUM: DataType.STRING,
}
QUALITY_OF_HEALTH: Mapping[str, Quality] = {
    SensorHealth.OK.value: Quality.GOOD,
    SensorHealth.IMPLAUSIBLE.value: Quality.UNCERTAIN,
    SensorHealth.NEVER_SEEN.value: Quality.WAITING,
    SensorHealth.STALE.value: Quality.NO_COMMUNICATION,
    SensorHealth.HEARTBEAT_LOST.value: Quality.NO_COMMUNICATION,
    SensorHealth.NOT_OPERATIONAL.value: Quality.NO_COMMUNICATION,
    SensorHealth.EMERGENCY.value: Quality.SENSOR_FAILURE,
    SensorHealth.WRONG_DEVICE.value: Quality.DEVICE_FAILURE,
    SensorHealth.NOT_IDENTIFIED.value: Quality.DEVICE_FAILURE,
    SensorHealth.TWO_SENDERS.value: Quality.DEVICE_FAILURE,
}
# The fields a face fills itself, never a caller (they name a signed command).
_SIGNING_FIELDS = ("command", "rig")


def browse_name(segment: str) -> str:
    """A name's segment as OPC UA spells browse names: ``last_feed`` → ``LastFeed``."""
    return "".join(part[:1].upper() + part[1:] for part in segment.replace("-", "_").split("_"))


def value_path(value: RigValue) -> tuple[str, ...]:
    return (ROOT, *(browse_name(s) for s in value.segments))


def variable_of(value: RigValue) -> Variable:
    description = value.description
    if value.kind is Kind.ENUM and value.options:
        description = f"{description} (one of: {', '.join(value.options)})"
    units = None
    if value.unit is not None:
        units = Units(value.unit.unece, value.unit.symbol, value.unit.long_name)
    return Variable(
        value_path(value), _KIND_TYPE[value.kind], value.title, description, units, value.range
    )


def quality_of(document: Mapping[str, Any], value: RigValue) -> Quality:
    """The value's quality: its health's, when it has one; WAITING when it is absent."""
    if value.quality is not None:
        here: Any = document
        for key in value.quality:
            here = here.get(key) if isinstance(here, Mapping) else None
        quality = QUALITY_OF_HEALTH.get(str(here), Quality.NO_COMMUNICATION)
        if quality is not Quality.GOOD:
            return quality
    if value.kind not in (Kind.TEXT, Kind.ENUM) and raw(document, value) is None:
        return Quality.WAITING
    return Quality.GOOD


def updates(document: Mapping[str, Any], values: tuple[RigValue, ...]) -> list[Update]:
    """Every value of the document, with its quality."""
    return [Update(value_path(v), read(document, v), quality_of(document, v)) for v in values]


def _datatype(annotation: Any) -> DataType:
    """The OPC UA type of a command field's annotation (``int | None``, ``Annotated[str,
    …]``, a ``Literal`` of texts)."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        kinds = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(kinds) != 1:
            raise OpcUaConfigError(f"a command field of several types: {annotation!r}")
        annotation = kinds[0]
    if typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if typing.get_origin(annotation) is typing.Literal:
        options = typing.get_args(annotation)
        if all(isinstance(o, str) for o in options):
            return DataType.STRING
    for python, datatype in (
        (bool, DataType.BOOLEAN),
        (int, DataType.INT64),
        (float, DataType.DOUBLE),
        (str, DataType.STRING),
    ):
        if annotation is python:
            return datatype
    raise OpcUaConfigError(f"a command field of a type OPC UA is not given: {annotation!r}")


def arguments_of(command: RigCommand) -> tuple[tuple[str, Argument], ...]:
    """(field, argument) for each field of the command's schema a caller gives."""
    words = command_json(command)["fields"]
    found = []
    for name, info in command.fields.model_fields.items():
        if name in _SIGNING_FIELDS:
            continue
        # Every OPC UA argument is given: an optional field's none is its zero ("", 0,
        # false), which means none to the command as well.
        text = words[name].removesuffix(", optional")
        found.append((name, Argument(browse_name(name), _datatype(info.annotation), text)))
    return tuple(found)


def payload(command_id: str, fields: Mapping[str, str], arguments: Mapping[str, Any]) -> bytes:
    """The JSON an MQTT command of these arguments carries (`fields`: argument → field)."""
    body = {"id": command_id, **{field: arguments[arg] for arg, field in fields.items()}}
    return json.dumps(body, ensure_ascii=False, allow_nan=False).encode("utf-8")


def permission(config: RodfeedConfig, command: RigCommand, user: str | None) -> str | None:
    """Why `user` (None: an anonymous session) may not call `command`, or None: as for
    Sparkplug's commands, the face's own switch for motion, and `[mqtt]`'s too for what
    changes later targets."""
    if command.who == "always":
        return None
    if user is None:
        return f"{command.title} needs a user's session (anonymous ones may only read and abort)"
    if not config.opcua.allow_commands:
        return f"{command.title} refused: disabled (opcua.allow_commands)"
    if command.who == "commissioning" and not config.mqtt.allow_commissioning_commands:
        return (
            f"{command.title} refused: commissioning commands are disabled "
            "(mqtt.allow_commissioning_commands)"
        )
    return None


def gate_of(config: RodfeedConfig) -> CommandGate:
    """The gate OPC UA's commands go through: the same rules as MQTT's and Sparkplug's,
    switched by `[opcua] allow_commands` (and `[mqtt] allow_commissioning_commands`); a
    user's session is the credentials; no key (the server authenticates the session)."""
    allowed = config.opcua.allow_commands
    return CommandGate(
        allow_motion=allowed,
        allow_commissioning=allowed and config.mqtt.allow_commissioning_commands,
        has_credentials=True,
        rig_id=config.rig_id,
        source="opcua",
        motion_switch="opcua.allow_commands",
        commissioning_switch="opcua.allow_commands and mqtt.allow_commissioning_commands",
        credentials_switch="an anonymous session",
    )


def security_of(config: RodfeedConfig) -> Security:
    """`[opcua]`'s security; `OpcUaConfigError` naming the key of a hash beyond bounds."""
    opcua = config.opcua
    users = {}
    for name, text in opcua.users.items():
        try:
            users[name] = parse_hash(text)
        except PasswordHashError as exc:
            raise OpcUaConfigError(f"opcua.users.{name}: {exc}") from exc
    return Security.for_host(
        opcua.host,
        cert_file=Path(opcua.cert_file) if opcua.cert_file else None,
        key_file=Path(opcua.key_file) if opcua.key_file else None,
        trusted_certs=tuple(Path(p) for p in opcua.trusted_certs),
        users=users,
        keys={k: f"opcua.{k}" for k in ("cert_file", "key_file", "trusted_certs", "users")},
    )


def limits_of(config: RodfeedConfig) -> Limits:
    opcua = config.opcua
    return Limits(
        max_connections=opcua.max_connections,
        max_connections_per_address=opcua.max_connections_per_address,
        max_sessions=opcua.max_sessions,
        max_subscriptions=opcua.max_subscriptions,
        max_subscriptions_per_session=opcua.max_subscriptions_per_session,
        max_monitored_items_per_session=opcua.max_monitored_items_per_session,
        max_message_bytes=opcua.max_message_bytes,
        max_nodes_per_request=opcua.max_nodes_per_request,
        max_request_bytes_per_s=opcua.max_request_bytes_per_s,
        min_publishing_interval_ms=opcua.min_publishing_interval_ms,
        activation_timeout_s=opcua.activation_timeout_s,
        max_session_timeout_s=opcua.max_session_timeout_s,
    )


CommandHandler = Callable[[Command], Awaitable[Any]]


class OpcUaFace:
    """The server of the rig's description, its update task and its commands' answers.

    `handle` is `Commands.handle` (an `Answer` now, or None: answered later through
    `answer`); `document` gives the ``state`` document."""

    def __init__(
        self,
        config: RodfeedConfig,
        values: tuple[RigValue, ...],
        commands: tuple[RigCommand, ...],
        *,
        handle: CommandHandler,
        document: Callable[[], Mapping[str, Any]],
        wall: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
        answer_wait_s: float | None = None,
    ) -> None:
        self.config = config
        self.values = in_face(values, Face.OPCUA)
        self._handle = handle
        self._document = document
        self._wall = wall
        self._gate = gate_of(config)
        self._ids = itertools.count(1)
        self._pending: dict[str, asyncio.Future[tuple[bool, Any, str | None]]] = {}
        robot = config.robot
        self.answer_wait_s = (
            answer_wait_s
            if answer_wait_s is not None
            else (robot.acknowledge_timeout_ms + robot.arrival_timeout_ms) / 1e3 + 5.0
        )
        self._said = Repeats()
        description = Description(
            NAMESPACE,
            tuple(variable_of(v) for v in self.values),
            tuple(self._method(c) for c in commands),
            {(ROOT,): f"The drilling rig {config.rig_id}: its state, sensors, robot, feeds"},
        )
        opcua = config.opcua
        endpoint = Endpoint(
            opcua.host, opcua.port, f"rodfeed {config.rig_id}", f"urn:rodfeed:{config.rig_id}"
        )
        try:
            self.server = OpcUaServer(endpoint, security_of(config), description, limits_of(config))
        except OpcUaSecurityError as exc:
            # Its message names the setting (cert_file …): named here as the key it is.
            raise OpcUaConfigError(f"opcua.{exc}") from exc

    async def __aenter__(self) -> OpcUaFace:
        await self.server.__aenter__()
        await self.push()
        return self

    async def __aexit__(self, *exc: object) -> None:
        for future in self._pending.values():
            future.cancel()
        await self.server.__aexit__(None, None, None)

    @property
    def url(self) -> str:
        return self.server.url

    # -- values ----------------------------------------------------------------------------

    async def push(self) -> int:
        """Write the document's values that changed; the number written."""
        return await self.server.update(updates(self._document(), self.values))

    async def run(self) -> None:
        """The ``opcua`` task: `push` at the sensors' rate, never raising (a failed write
        is said once a minute, and the next period tries again)."""
        period_s = 1.0 / self.config.service.sensors_rate_hz
        loop = asyncio.get_running_loop()
        while True:
            started = loop.time()
            try:
                await self.push()
            except OpcUaServerError as exc:
                unsaid = self._said.occurred(str(exc), started)
                if unsaid is not None:
                    log.error("opcua: %s (%d more in the last minute)", exc, unsaid)
            await asyncio.sleep(max(0.0, period_s - (loop.time() - started)))

    # -- commands --------------------------------------------------------------------------

    def _method(self, command: RigCommand) -> Method:
        pairs = arguments_of(command)
        fields = {argument.name: field for field, argument in pairs}

        async def call(invocation: Call) -> Answer | Refusal:
            return await self._call(command, fields, invocation)

        return Method(
            (ROOT, browse_name(command.title)),
            command.description,
            tuple(argument for _, argument in pairs),
            OUTPUTS,
            call,
            anonymous=command.who == "always",
        )

    async def _call(
        self, command: RigCommand, fields: Mapping[str, str], call: Call
    ) -> Answer | Refusal:
        denied = permission(self.config, command, call.user)
        if denied is not None:
            return Refusal(RefusalKind.DENIED, denied)
        command_id = f"opcua-{next(self._ids)}"
        raw_payload = payload(command_id, fields, call.arguments)
        parsed = self._gate.parse(command.name, raw_payload, now=self._wall())
        if isinstance(parsed, CommandRefusal):
            return Refusal(RefusalKind.INVALID, parsed.error)
        log.info(
            "opcua: %s by %s from %s",
            command.name,
            call.user or "an anonymous session",
            call.address,
        )
        waits = command.name in MOTION_COMMANDS
        if waits:
            self._pending[command_id] = asyncio.get_running_loop().create_future()
        try:
            reply = await self._handle(parsed)
            if reply is not None:
                return _answer(reply.ok, reply.result, reply.error)
            if not waits:
                return _answer(True, None, None)
            try:
                async with asyncio.timeout(self.answer_wait_s):
                    ok, result, error = await self._pending[command_id]
            except TimeoutError:
                return _answer(
                    False,
                    None,
                    f"no end of the {command.name} within {self.answer_wait_s:g} s; it goes "
                    "on (LastFeed tells its end)",
                )
            return _answer(ok, result, error)
        finally:
            self._pending.pop(command_id, None)

    async def answer(
        self,
        command: Command,
        *,
        ok: bool,
        result: Mapping[str, Any] | None = None,
        error: str | None = None,
    ) -> None:
        """The gateway's answerer ``opcua``: the end of a Feed or Unload to its caller."""
        future = self._pending.get(str(command.id))
        if future is not None and not future.done():
            future.set_result((ok, result, error))


def _answer(ok: bool, result: Any, error: str | None) -> Answer:
    text = "" if result is None else json.dumps(tidy(result), ensure_ascii=False, allow_nan=False)
    return Answer((ok, text, error or ""))


__all__ = [
    "NAMESPACE",
    "OUTPUTS",
    "QUALITY_OF_HEALTH",
    "OpcUaFace",
    "arguments_of",
    "browse_name",
    "gate_of",
    "permission",
    "updates",
    "value_path",
    "variable_of",
]
