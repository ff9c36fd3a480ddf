"""A Sparkplug host's view of a test broker: a paho `Observer` on ``spBv1.0/#`` whose
messages are read with the generated protobuf class itself (`sparkplug_b_pb2.Payload`),
never with `drivers.sparkplug.payloads`' readers, so the tests do not judge the encoder
with its own idea of the schema; and the NCMD and STATE a host publishes, made the same
way. `edge_config` is `[sparkplug]` for a `Broker`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from config.links import SparkplugConfig
from drivers.sparkplug import sparkplug_b_pb2 as pb
from tests.support.broker import Broker, Observer, Received

GROUP = "rodfeed"
NODE = "rig-test"
PREFIX = f"spBv1.0/{GROUP}"


def topic(kind: str, node: str = NODE) -> str:
    return f"{PREFIX}/{kind}/{node}"


def edge_config(broker: Broker, **overrides: Any) -> SparkplugConfig:
    values: dict[str, Any] = {"enabled": True, "host": broker.host, "port": broker.port}
    if broker.tls is not None:
        values["tls"], values["ca_file"] = True, str(broker.tls.ca)
    values.update(overrides)
    return SparkplugConfig(**values)


@dataclass(frozen=True)
class Seen:
    """One Sparkplug message: its kind (NBIRTH, ...), the MQTT message, the payload."""

    kind: str
    message: Received
    payload: pb.Payload

    def metrics(self) -> dict[str, pb.Payload.Metric]:
        return {m.name: m for m in self.payload.metrics}

    def bdseq(self) -> int:
        return int(self.metrics()["bdSeq"].long_value)


def value_of(metric: pb.Payload.Metric) -> Any:
    if metric.is_null:
        return None
    field = metric.WhichOneof("value")
    return None if field is None else getattr(metric, field)


class SparkplugHost:
    """What a host sees of node `node` (its NBIRTH, NDATA, NDEATH), and what it says."""

    def __init__(self, broker: Broker, node: str = NODE, **observer: Any) -> None:
        self.node = node
        self.observer = Observer(broker, **observer)

    def connect(self) -> SparkplugHost:
        self.observer.connect("spBv1.0/#")
        return self

    def close(self) -> None:
        self.observer.close()

    def __enter__(self) -> SparkplugHost:
        return self.connect()

    def __exit__(self, *_: object) -> None:
        self.close()

    def seen(self, kind: str | None = None) -> list[Seen]:
        out = []
        for message in list(self.observer.messages):
            parts = message.topic.split("/")
            if len(parts) != 4 or parts[0] != "spBv1.0" or parts[3] != self.node:
                continue
            if kind is not None and parts[2] != kind:
                continue
            out.append(Seen(parts[2], message, pb.Payload.FromString(message.payload)))
        return out

    async def wait(
        self,
        kind: str,
        count: int = 1,
        timeout_s: float = 10.0,
        where: Callable[[Seen], bool] = lambda _: True,
    ) -> list[Seen]:
        wanted = topic(kind, self.node)

        def enough(messages: list[Received]) -> bool:
            found = [m for m in messages if m.topic == wanted]
            return (
                sum(where(Seen(kind, m, pb.Payload.FromString(m.payload))) for m in found) >= count
            )

        await self.observer.wait_for(enough, timeout_s, f"{count} {kind}")
        return [s for s in self.seen(kind) if where(s)]

    # -- what a host publishes -----------------------------------------------------------

    def command(
        self, *metrics: dict[str, Any], raw: bytes | None = None, retain: bool = False
    ) -> None:
        """An NCMD of `metrics` (each the fields of a `Payload.Metric`), or `raw` bytes."""
        if raw is None:
            payload = pb.Payload(timestamp=1)
            for fields in metrics:
                payload.metrics.add(**fields)
            raw = payload.SerializeToString()
        self.observer.publish(topic("NCMD", self.node), raw, retain=retain)

    def rebirth(self) -> None:
        self.command(
            {"name": "Node Control/Rebirth", "datatype": pb.Boolean, "boolean_value": True}
        )

    def state(
        self, host_id: str, online: bool, timestamp_ms: int, *, raw: bytes | None = None
    ) -> None:
        """A STATE (3.0), retained as a host keeps it."""
        body = (
            raw
            if raw is not None
            else json.dumps({"online": online, "timestamp": timestamp_ms}).encode()
        )
        self.observer.publish(f"spBv1.0/STATE/{host_id}", body, retain=True)
