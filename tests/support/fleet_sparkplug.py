"""The fleet's rigs as Sparkplug B edge nodes, and a host application that watches them
(tests/system/test_fleet.py, benchmarks/bench_fleet.py ``--sparkplug``).

**The edge nodes.** `SparkplugFleet` gives every rig of a `Fleet` an edge node of its
own connection, as the gateway's ``[sparkplug]`` does: client id
``rodfeed-spb-<group>-<rig>``, its will the NDEATH with the session's ``bdSeq`` (QoS 1,
not retained), then the NBIRTH (``seq`` 0, every metric). Its metrics and their values
are the gateway's own: the face `gateway.telemetry.sparkplug.SparkplugFace` (the metrics
of the one description of the rig, `metric_specs`), fed the rig's replayed ``state``
document, with the replayed 10 Hz ``sensors`` merged into it as the gateway's document
has them between two states; the face hands `LightEdge` (its `EdgePort`) the values,
and the changed ones go out in an NDATA with ``seq`` one more (255 is followed by 0),
made by the driver's payload builders (`drivers.sparkplug.payloads`). What `LightEdge`
leaves out of the real `drivers.sparkplug.edge.SparkplugEdge` is what a replay needs
not: reconnecting, STATE, NCMD (no host writes here) and a queue of its own (it
publishes at once, on the loop that replays).

**The host.** `FleetHost` is a paho client on ``spBv1.0/<group>/#`` that reads every
message with the generated protobuf class itself (`sparkplug_b_pb2.Payload`), never with
the driver's readers, and keeps for each edge node what a host application keeps: born
or not, the birth's ``bdSeq`` and aliases, the last ``seq``. It counts births, deaths,
NDATA, and every fault a host would act on: data before a birth, a ``seq`` that is not
the last one plus one (a gap), an alias the birth did not name, a death whose ``bdSeq``
is not the birth's.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from google.protobuf.message import DecodeError

from config import load_config
from drivers.mqtt.commands import CommandGate
from drivers.sparkplug import sparkplug_b_pb2 as pb
from drivers.sparkplug.payloads import (
    BDSEQ_SPEC,
    REBIRTH_SPEC,
    Change,
    NodeTable,
    Refusal,
    Value,
    Write,
    birth,
    check_value,
    data,
    death,
    next_seq,
)
from drivers.sparkplug.topics import NodeTopics
from gateway.telemetry.sparkplug import SparkplugFace, metric_specs
from tests.support.fleet import Fleet, Template, _LoopClient

GROUP = "rodfeed"


def _wall_ms() -> int:
    return time.time_ns() // 1_000_000


class LightEdge:
    """One rig's edge node on a paho client of the caller's loop: the face's `EdgePort`
    (see the module)."""

    def __init__(self, table: NodeTable, topics: NodeTopics, client: _LoopClient) -> None:
        self.table, self.topics, self.client = table, topics, client
        self._values: dict[str, Value] = {
            spec.name: None for spec in table.metrics if spec not in (BDSEQ_SPEC, REBIRTH_SPEC)
        }
        self.bdseq = 0
        self.seq = 0
        self.born = False
        self.published = 0

    def will(self) -> None:
        payload = death(bdseq=self.bdseq, timestamp_ms=_wall_ms())
        self.client.client.will_set(self.topics.ndeath, payload, qos=1, retain=False)

    def birth(self) -> None:
        self.seq = 0
        payload = birth(self.table, self._values, bdseq=self.bdseq, timestamp_ms=_wall_ms())
        self.client.publish(self.topics.nbirth, payload, 0, False)
        self.born = True
        self.published += 1

    def death(self) -> None:
        """A clean stop's NDEATH (the broker sends no will on a clean disconnect)."""
        payload = death(bdseq=self.bdseq, timestamp_ms=_wall_ms())
        self.client.publish(self.topics.ndeath, payload, 1, False)
        self.born = False

    def update(self, values: Mapping[str, Value]) -> None:
        now_ms = _wall_ms()
        changes = []
        for name, value in values.items():
            try:
                checked = check_value(self.table.by_name[name].datatype, value)
            except ValueError:
                checked = None  # as the real edge: a value of the wrong type is null
            old = self._values[name]
            if old == checked and type(old) is type(checked):
                continue
            self._values[name] = checked
            changes.append(Change(name, checked, now_ms))
        if changes and self.born:
            self.seq = next_seq(self.seq)
            payload = data(self.table, changes, seq=self.seq, timestamp_ms=now_ms)
            self.client.publish(self.topics.ndata, payload, 0, False)
            self.published += 1

    async def writes(self) -> AsyncIterator[Write | Refusal]:
        """No host writes to the fleet's nodes."""
        return
        yield  # an async generator that ends at once


class SparkplugFleet:
    """An edge node for every rig of `fleet` (see the module); enter it after the fleet,
    leave it before."""

    def __init__(self, fleet: Fleet, group: str = GROUP) -> None:
        self.fleet = fleet
        self.group = group
        config = load_config(environ={})
        self.table = NodeTable(metric_specs(config))
        self.edges: dict[str, LightEdge] = {}
        self.faces: dict[str, SparkplugFace] = {}
        self.documents: dict[str, dict[str, Any]] = {}
        self._config = config
        self._parsed: dict[int, dict[str, Any]] = {}

    def _body(self, template: Template) -> dict[str, Any]:
        """A replayed message's JSON (parsed once per recorded message: what differs
        from one replay to the next, time and seq, no metric reads)."""
        body = self._parsed.get(id(template))
        if body is None:
            body = self._parsed[id(template)] = json.loads(template.render("", 0))
        return body

    async def __aenter__(self) -> SparkplugFleet:
        loop = asyncio.get_running_loop()
        gate = CommandGate()  # no host writes: the face's gate never reads a command
        first = next(t for t in self.fleet.templates if t.topic == "state")
        for name in self.fleet.names:
            topics = NodeTopics(self.group, name)
            client = _LoopClient(f"rodfeed-spb-{self.group}-{name}", loop)
            edge = LightEdge(self.table, topics, client)
            edge.will()
            client.connect(self.fleet.host, self.fleet.port)
            self.edges[name] = edge
            self.faces[name] = SparkplugFace(self._config, edge, gate)
            self.documents[name] = json.loads(json.dumps(self._body(first)))
        async with asyncio.timeout(30):
            for name, edge in self.edges.items():
                await edge.client.connected.wait()
                if edge.client.refused is not None:
                    raise ConnectionError(f"{name}'s edge: refused: {edge.client.refused}")
        for name, edge in self.edges.items():
            self.faces[name].update(self.documents[name])  # the birth's values
            edge.birth()
        self.fleet.listeners.append(self._replayed)
        await self.drain()
        return self

    async def __aexit__(self, *_: object) -> None:
        self.fleet.listeners.remove(self._replayed)
        for edge in self.edges.values():
            edge.death()
        await self.drain()
        for edge in self.edges.values():
            edge.client.close()

    async def drain(self, timeout_s: float = 30.0) -> None:
        async with asyncio.timeout(timeout_s):
            while any(e.client.pending() for e in self.edges.values()):
                await asyncio.sleep(0.01)

    def _replayed(self, rig: str, template: Template) -> None:
        """What the rig's gateway hands its face: its state document, with the live
        sensors of the moment merged in."""
        if template.topic not in ("state", "sensors"):
            return
        body = self._body(template)
        if template.topic == "state":
            document = self.documents[rig] = dict(body)
            document["sensors"] = {k: dict(v) for k, v in body.get("sensors", {}).items()}
        else:
            document = self.documents[rig]
            for sensor, values in body.items():
                if isinstance(values, dict) and sensor in document.get("sensors", {}):
                    document["sensors"][sensor].update(values)
        self.faces[rig].update(document)

    def published(self) -> int:
        return sum(e.published for e in self.edges.values())


# -- the host ----------------------------------------------------------------------------


@dataclass
class Node:
    """What the host knows of one edge node."""

    name: str
    births: int = 0
    deaths: int = 0
    data: int = 0
    born: bool = False
    bdseq: int | None = None
    seq: int | None = None
    aliases: frozenset[int] = frozenset()
    gaps: int = 0
    data_unborn: int = 0
    unknown_aliases: int = 0
    wrong_bdseq: int = 0


@dataclass
class FleetHost:
    """A Sparkplug host application's view of group `group` (see the module)."""

    host: str
    port: int
    group: str = GROUP
    nodes: dict[str, Node] = field(default_factory=dict)
    delays_s: list[float] = field(default_factory=list)
    unreadable: int = 0

    async def __aenter__(self) -> FleetHost:
        self._client = _LoopClient(f"fleet-host-{id(self):x}", asyncio.get_running_loop())
        self._client.client.on_message = self._on_message
        subscribed = asyncio.Event()
        self._client.client.on_subscribe = lambda *_: subscribed.set()
        self._client.connect(self.host, self.port)
        async with asyncio.timeout(10):
            await self._client.connected.wait()
            self._client.client.subscribe(f"spBv1.0/{self.group}/#", qos=1)
            await subscribed.wait()
        return self

    async def __aexit__(self, *_: object) -> None:
        self._client.close()

    def _on_message(self, _c: Any, _u: Any, message: Any) -> None:
        parts = message.topic.split("/")
        if len(parts) != 4:
            return
        kind, name = parts[2], parts[3]
        try:
            payload = pb.Payload.FromString(message.payload)
        except DecodeError:  # a host counts what it cannot read
            self.unreadable += 1
            return
        node = self.nodes.get(name) or self.nodes.setdefault(name, Node(name))
        if kind == "NBIRTH":
            node.births += 1
            node.born = True
            node.seq = payload.seq
            node.gaps += payload.seq != 0
            node.bdseq = _bdseq(payload)
            node.aliases = frozenset(m.alias for m in payload.metrics)
        elif kind == "NDATA":
            node.data += 1
            self.delays_s.append(time.time() - payload.timestamp / 1000)
            if not node.born or node.seq is None:
                node.data_unborn += 1
                return
            node.gaps += payload.seq != (node.seq + 1) % 256
            node.seq = payload.seq
            node.unknown_aliases += sum(m.alias not in node.aliases for m in payload.metrics)
        elif kind == "NDEATH":
            node.deaths += 1
            node.wrong_bdseq += _bdseq(payload) != node.bdseq
            node.born = False

    def faults(self) -> dict[str, int]:
        """Every fault a host would act on, summed over the nodes (all 0 when sound)."""
        return {
            "gaps": sum(n.gaps for n in self.nodes.values()),
            "data_before_birth": sum(n.data_unborn for n in self.nodes.values()),
            "unknown_aliases": sum(n.unknown_aliases for n in self.nodes.values()),
            "wrong_bdseq": sum(n.wrong_bdseq for n in self.nodes.values()),
            "unreadable": self.unreadable,
        }


def _bdseq(payload: pb.Payload) -> int | None:
    for metric in payload.metrics:
        if metric.name == "bdSeq":
            return int(metric.long_value)
    return None
