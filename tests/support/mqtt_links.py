"""An MQTT link of the rig `RIG` to a test broker (tests/support/broker.py), quick to
reconnect and to give up, and a bounded wait from inside the event loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from config.links import MqttConfig
from drivers.mqtt import MqttLink
from tests.support import deadline
from tests.support.broker import Broker, free_port

RIG = "rig-test"
BASE = f"rodfeed/{RIG}"


def make_link(b: Broker | None = None, config: dict[str, Any] | None = None, **kw: Any) -> MqttLink:
    cfg = (
        b.mqtt_config(**(config or {}))
        if b is not None
        else MqttConfig(enabled=True, host="127.0.0.1", port=free_port())
    )
    kw.setdefault("backoff_initial_s", 0.05)
    kw.setdefault("backoff_max_s", 0.4)
    kw.setdefault("timeout_s", 2.0)
    return MqttLink(cfg, RIG, **kw)


async def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    await deadline.eventually(predicate, timeout_s, what, poll_s=0.01)
