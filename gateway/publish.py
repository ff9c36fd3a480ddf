"""What the service says: events (a log line, and QoS 1 on MQTT), the retained `state`
and `target` topics, the rate-limited `sensors` topic, and systemd's STATUS= line.

Every event carries `time` (ISO 8601 UTC) and `seq`, which grows by one per event, so a
dashboard sees a lost or repeated event. Nothing here blocks or raises for the broker's
sake: the MQTT link only queues (drivers.mqtt.link).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from collections.abc import Callable
from typing import Any

from drivers.can.encoders import SensorSnapshot
from drivers.mqtt import MqttLink
from drivers.systemd import Notifier
from gateway.state import GatewayState

log = logging.getLogger("rodfeed.gateway")


def status_line(state: GatewayState, why: tuple[str, ...]) -> str:
    """systemd's STATUS=: the state and, when not ready, why."""
    return f"rodfeed {state.value}" + (f": {'; '.join(why)}" if why else "")


class Publisher:
    def __init__(
        self,
        mqtt: MqttLink | None,
        notifier: Notifier,
        wall_clock: Callable[[], dt.datetime],
    ) -> None:
        self._mqtt = mqtt
        self._notifier = notifier
        self._wall = wall_clock
        self._seq = 0
        self._last: tuple[GatewayState, tuple[str, ...]] | None = None

    def now_text(self) -> str:
        return self._wall().isoformat(timespec="milliseconds")

    def event(self, kind: str, **fields: Any) -> None:
        self._seq += 1
        payload = {"event": kind, "seq": self._seq, "time": self.now_text(), **fields}
        text = json.dumps(payload, default=str)
        log.info("%s", text)
        if self._mqtt is not None:
            self._mqtt.publish_event(text)

    def state(self, state: GatewayState, why: tuple[str, ...], document: dict[str, Any]) -> None:
        """The retained state; on a change of state or reasons, an event and STATUS=."""
        if self._last != (state, why):
            previous = self._last
            self._last = (state, why)
            if previous is not None and previous[0] is not state:
                self.event("state", previous=previous[0].value, state=state.value, why=why)
            self._notifier.status(status_line(state, why))
        if self._mqtt is not None:
            self._mqtt.publish_retained("state", json.dumps(document, default=str))

    def target(self, payload: dict[str, Any]) -> None:
        if self._mqtt is not None:
            self._mqtt.publish_retained("target", json.dumps({"time": self.now_text(), **payload}))

    def sensors(self, snapshot: SensorSnapshot) -> None:
        if self._mqtt is None:
            return
        payload: dict[str, Any] = {"time": self.now_text()}
        for r in snapshot.readings:
            payload[r.name] = {
                "value": r.value,
                "count": r.count,
                "age_ms": r.age_ms,
                "health": r.health.value,
            }
        self._mqtt.publish("sensors", json.dumps(payload))
