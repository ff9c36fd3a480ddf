"""The gateway's Sparkplug B face (interfaces §15, docs/sparkplug.md): its metrics, derived
from the one table of the rig, and its commands, through the gate of the MQTT ones.

Metrics (`metric_specs`), in the table's order:

* every `rig_values` entry with `Face.SPARKPLUG`, named by the entry's `name`
  (``sensors/lift/value``), its datatype from its kind (number: Double, integer: Int64,
  boolean: Boolean, text and enum: String), its unit's symbol as ``engUnit``, its range
  as ``engLow``/``engHigh``, its description (and an enum's options) as
  ``documentation``;
* ``Command/<name>`` for each of `rig_commands()`: a writable String whose value is the
  command's JSON exactly as on MQTT's ``cmd/<name>`` (`CommandGate.parse` reads it:
  size, nesting, fields, permissions, signatures);
* ``Command/abort_now``: a writable Boolean; true is an abort (an HMI's button needs no
  JSON to stop the rig), with an id of its own (``sparkplug-abort-<n>``);
* ``Command/Result``: a String, the answer to the last command as JSON, MQTT's
  ``cmd/<name>/result`` body with the command's name and a ``seq`` that grows by one
  (so that two equal answers are two changes, and a host sees one it missed).

`SparkplugFace.update(document)` takes the ``state`` document and hands the edge the
values it holds (`rig_values.read`): the edge sends those that changed as NDATA.
`commands()` gives the `Command`s that the gate let through (source ``sparkplug``); a
refused one is answered at once on ``Command/Result``. `answer` is the gateway's
answerer for the commands of this face (`Gateway.add_answerer`).

`sparkplug_gate(config)`: abort is always accepted; feed and unload need
``[sparkplug] allow_commands`` and a user name (or a client certificate); zero, teach,
refit and reload need ``allow_commands`` and ``[mqtt] allow_commissioning_commands``;
with ``[mqtt] command_key_file`` every command but abort must be signed, with the nonces
shared with the MQTT link's (a command signed once is carried out once).

Imported by the daemon only with ``[sparkplug] enabled``: it loads the protobuf runtime.
"""

from __future__ import annotations

import datetime as dt
import itertools
import json
import logging
from collections.abc import AsyncIterator, Callable, Mapping
from typing import Any, Protocol

from compensation.finite_json import dumps
from config.schema import RodfeedConfig
from drivers.mqtt.access import load_command_key
from drivers.mqtt.commands import MAX_COMMAND_BYTES, Command, CommandGate, CommandRefusal
from drivers.sparkplug.edge import SparkplugEdge
from drivers.sparkplug.payloads import Datatype, MetricSpec, NodeTable, Refusal, Value, Write
from gateway.shared.rig_values import (
    Face,
    Kind,
    RigCommand,
    RigValue,
    in_face,
    read,
    rig_commands,
    rig_values,
)

SOURCE = "sparkplug"
COMMAND_PREFIX = "Command/"
ABORT_NOW = "Command/abort_now"
RESULT = "Command/Result"
# An answer larger than this is replaced by an error saying so (a feed's is ~1 KiB).
MAX_RESULT_BYTES = MAX_COMMAND_BYTES

DATATYPES: dict[Kind, Datatype] = {
    Kind.NUMBER: Datatype.DOUBLE,
    Kind.INTEGER: Datatype.INT64,
    Kind.BOOLEAN: Datatype.BOOLEAN,
    Kind.TEXT: Datatype.STRING,
    Kind.ENUM: Datatype.STRING,
}

_log = logging.getLogger(__name__)


def sparkplug_values(config: RodfeedConfig) -> tuple[RigValue, ...]:
    """The entries of the table that are Sparkplug metrics."""
    return in_face(rig_values(config), Face.SPARKPLUG)


def value_spec(value: RigValue) -> MetricSpec:
    description = value.description
    if value.options:
        description += f" (one of: {', '.join(value.options)})"
    return MetricSpec(
        value.name,
        DATATYPES[value.kind],
        unit=None if value.unit is None else value.unit.symbol,
        low=None if value.range is None else value.range[0],
        high=None if value.range is None else value.range[1],
        description=description or None,
    )


def command_spec(command: RigCommand) -> MetricSpec:
    return MetricSpec(
        f"{COMMAND_PREFIX}{command.name}",
        Datatype.STRING,
        description=f"{command.description}: write the command's JSON, as on MQTT's "
        f"cmd/{command.name} (who: {command.who})",
        writable=True,
    )


def metric_specs(config: RodfeedConfig) -> tuple[MetricSpec, ...]:
    """The node's metrics (bdSeq and Node Control/Rebirth aside: the edge adds them)."""
    return (
        *(value_spec(value) for value in sparkplug_values(config)),
        *(command_spec(command) for command in rig_commands()),
        MetricSpec(
            ABORT_NOW,
            Datatype.BOOLEAN,
            description="Write true to abort: the request in progress and every one queued",
            writable=True,
        ),
        MetricSpec(
            RESULT,
            Datatype.STRING,
            description="The answer to the last command written here, as JSON: command, "
            "id, ok, result or error, seq",
        ),
    )


def edge_for(config: RodfeedConfig) -> SparkplugEdge:
    """The edge node of `[sparkplug]`, with the face's metrics (configuration errors:
    `SparkplugConfigError`, at once)."""
    return SparkplugEdge(config.sparkplug, config.rig_id, metric_specs(config))


def sparkplug_gate(config: RodfeedConfig) -> CommandGate:
    """What `[sparkplug]` (and `[mqtt]`'s commissioning switch and key) let through."""
    spark = config.sparkplug
    return CommandGate(
        allow_motion=spark.allow_commands,
        allow_commissioning=spark.allow_commands and config.mqtt.allow_commissioning_commands,
        has_credentials=bool(spark.username) or (spark.tls and bool(spark.cert_file)),
        key=load_command_key(config.mqtt.command_key_file)
        if config.mqtt.command_key_file
        else None,
        rig_id=config.rig_id,
        source=SOURCE,
        motion_switch="sparkplug.allow_commands",
        commissioning_switch="sparkplug.allow_commands and mqtt.allow_commissioning_commands",
        credentials_switch="sparkplug.username is empty",
    )


class EdgePort(Protocol):
    """What the face needs of the edge node (`SparkplugEdge`; a fake in tests)."""

    def update(self, values: Mapping[str, Value]) -> None: ...

    def writes(self) -> AsyncIterator[Write | Refusal]: ...


class SparkplugFace:
    """The face of one gateway: values out, commands in, answers out."""

    def __init__(
        self,
        config: RodfeedConfig,
        edge: EdgePort,
        gate: CommandGate,
        *,
        wall_clock: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    ) -> None:
        self.values = sparkplug_values(config)
        self.edge = edge
        self.gate = gate
        self._wall = wall_clock
        self._aborts = itertools.count(1)
        self._answers = itertools.count(1)

    def update(self, document: Mapping[str, Any]) -> None:
        """The values of the ``state`` document: the changed ones go out as NDATA."""
        self.edge.update({value.name: read(document, value) for value in self.values})

    async def commands(self) -> AsyncIterator[Command]:
        """The commands the gate let through, in arrival order."""
        async for item in self.edge.writes():
            command = self._take(item)
            if command is not None:
                yield command

    def _take(self, item: Write | Refusal) -> Command | None:
        metric = None if item.metric is None else item.metric.name
        if metric is None or not metric.startswith(COMMAND_PREFIX):
            return None
        name = "abort" if metric == ABORT_NOW else metric.removeprefix(COMMAND_PREFIX)
        if isinstance(item, Refusal):
            self._result(name, {"id": None, "ok": False, "error": item.reason})
            return None
        if metric == ABORT_NOW:
            if item.value is not True:
                return None
            raw = json.dumps({"id": f"sparkplug-abort-{next(self._aborts)}"}).encode()
        elif isinstance(item.value, str):
            raw = item.value.encode("utf-8")
        else:  # the edge takes a String metric's strings only
            return None
        parsed = self.gate.parse(name, raw, now=self._wall())
        if isinstance(parsed, CommandRefusal):
            self._result(name, {"id": parsed.id, "ok": False, "error": parsed.error})
            return None
        return parsed

    async def answer(
        self,
        command: Command,
        ok: bool,
        result: Mapping[str, Any] | None = None,
        error: str | None = None,
    ) -> None:
        """The gateway's answer to one of this face's commands, on ``Command/Result``."""
        body: dict[str, Any] = {"id": command.id, "ok": ok}
        if ok:
            body["result"] = dict(result) if result is not None else {}
        else:
            body["error"] = error or "refused"
            if result is not None:
                body["result"] = dict(result)
        self._result(command.name, body)

    def _result(self, name: str, body: Mapping[str, Any]) -> None:
        answer = {"command": name, **body, "seq": next(self._answers)}
        text = dumps(answer)
        if len(text.encode("utf-8")) > MAX_RESULT_BYTES:
            error = f"the result is more than {MAX_RESULT_BYTES} bytes: not sent"
            text = dumps(
                {"command": name, "id": body.get("id"), "ok": False, "error": error}
                | {"seq": answer["seq"]}
            )
        self.edge.update({RESULT: text})


def markdown(config: RodfeedConfig) -> str:
    """The metrics as docs/sparkplug.md lists them (a test keeps that page so)."""
    table = NodeTable(metric_specs(config))
    lines = [
        "| alias | metric | datatype | engUnit | engLow … engHigh | writable | documentation |",
        "|---|---|---|---|---|---|---|",
    ]
    for spec in table.metrics:
        span = "" if spec.low is None or spec.high is None else f"{spec.low:g} … {spec.high:g}"
        lines.append(
            f"| {table.alias[spec.name]} | `{spec.name}` | {spec.datatype.name.title()} "
            f"| {spec.unit or ''} | {span} | {'yes' if spec.writable else ''} "
            f"| {(spec.description or '').replace('|', '/')} |"
        )
    return "\n".join(lines) + "\n"
