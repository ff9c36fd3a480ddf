"""What the service says: events (a log line, and QoS 1 on MQTT), the retained `state`
and `target` topics, the rate-limited `sensors` topic, and systemd's STATUS= line.

Every event carries `time` (ISO 8601 UTC) and `seq`, which grows by one per event, so a
dashboard sees a lost or repeated event. Every payload is JSON without NaN or infinity
(`compensation.finite_json`: such a number goes out as null). What is published is
rounded to what it means
(`gateway.telemetry.payloads.tidy`: 0.001 mm, 0.001°, 1 ms) and names its units (a sensor's
``value_mm``/``value_deg``); the gateway's own values stay at full precision. Home
Assistant's discovery configs (`gateway.telemetry.discovery`) go out once, retained; the
link re-sends them after every reconnect. Nothing here blocks or raises for the broker's
sake: the MQTT link only queues (drivers.mqtt.link). docs/mqtt.md shows every payload.

While the broker is away, events wait in the link's bounded buffer; when it is full, the
oldest event of the lowest priority goes first (`EVENT_PRIORITY`, the one table of which
kind is which): a flood of device or link chatter never pushes out a feed or safety event.

The state's ``teaching`` summary (up to 2000 taught positions, `gateway.service.taught`) is the
same object until the teaching file changes: its JSON is made once per object, not on
every state publish, which also comes at the start of each feed.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from collections.abc import Callable
from typing import Any

from compensation.finite_json import dumps
from drivers.can.encoders import SensorSnapshot
from drivers.mqtt import MqttLink
from drivers.mqtt.outbox import Priority
from drivers.systemd import Notifier
from gateway.shared.rig_values import GatewayState
from gateway.telemetry.payloads import tidy, value_key

log = logging.getLogger("rodfeed.gateway")

STATUS_CHARS = 2048
"""The longest STATUS= rodfeed sends systemd."""

# Each event kind's priority in the buffer while the broker is away (docs/mqtt.md):
#   HIGH    the feed: a request and each of its answers, an abort, a stuck handshake
#   NORMAL  safety and the rig's record: faults, emergencies raised and cleared, floods,
#           two senders, a wrong device, commissioning (taught, zeroed, model), warnings;
#           a kind not in the table
#   LOW     chatter, whose present is in the retained `state` anyway: state and robot
#           changes, the bus state, retransmissions, identification reports
EVENT_PRIORITY: dict[str, Priority] = {
    "requested": Priority.HIGH,
    "sent": Priority.HIGH,
    "accepted": Priority.HIGH,
    "placed": Priority.HIGH,
    "refused": Priority.HIGH,
    "abort": Priority.HIGH,
    "handshake-abandoned": Priority.HIGH,
    "fault": Priority.NORMAL,
    "emergency": Priority.NORMAL,
    "emergency-flood": Priority.NORMAL,
    "two-senders": Priority.NORMAL,
    "device-mismatch": Priority.NORMAL,
    "device-error": Priority.NORMAL,
    "device-absent": Priority.NORMAL,
    "taught": Priority.NORMAL,
    "teach-refused": Priority.NORMAL,
    "zeroed": Priority.NORMAL,
    "model": Priority.NORMAL,
    "calibration-warning": Priority.NORMAL,
    "model-warning": Priority.NORMAL,
    "state": Priority.LOW,
    "robot": Priority.LOW,
    "can-bus": Priority.LOW,
    "retransmission": Priority.LOW,
    "device-identified": Priority.LOW,
    "device-config-failed": Priority.LOW,
}


def status_line(state: GatewayState, why: tuple[str, ...], link: str | None = None) -> str:
    """systemd's STATUS=: the state and, when not ready, why; then what is wrong with the
    MQTT link, if anything (`link`), which does not change the state."""
    line = f"rodfeed {state.value}" + (f": {'; '.join(why)}" if why else "")
    line = line if link is None else f"{line} ({link})"
    # One datagram to systemd, and a line `systemctl status` shows: never a novel.
    return line if len(line) <= STATUS_CHARS else line[: STATUS_CHARS - 1] + "…"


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
        self._status: str | None = None
        self._teaching: tuple[object, str] | None = None

    def now_text(self) -> str:
        return self._wall().isoformat(timespec="milliseconds")

    def event(self, kind: str, **fields: Any) -> None:
        self._seq += 1
        payload = {"event": kind, "seq": self._seq, "time": self.now_text(), **fields}
        # default=str first (tuples, dates, paths), then the rounding of §12.
        text = dumps(tidy(json.loads(json.dumps(payload, default=str))))
        log.info("%s", text)
        if self._mqtt is not None:
            self._mqtt.publish_event(text, EVENT_PRIORITY.get(kind, Priority.NORMAL))

    def state(
        self,
        state: GatewayState,
        why: tuple[str, ...],
        document: Callable[[], dict[str, Any]],
        *,
        link: str | None = None,
    ) -> None:
        """The retained state; on a change of state an event; on a change of the state, its
        reasons or the link's trouble (`link`), STATUS=. `document` is made only when
        there is a broker to send it to (it is half a millisecond on the feed path)."""
        if self._last != (state, why):
            previous = self._last
            self._last = (state, why)
            if previous is not None and previous[0] is not state:
                self.event("state", previous=previous[0].value, state=state.value, why=why)
        status = status_line(state, why, link)
        if status != self._status:
            self._status = status
            self._notifier.status(status)
        if self._mqtt is not None:
            self._mqtt.publish_retained("state", self._state_text(document()))

    def _state_text(self, document: dict[str, Any]) -> str:
        teaching = document.get("teaching")
        if not isinstance(teaching, dict):
            return dumps(tidy(json.loads(json.dumps(document, default=str))))
        rest = {k: v for k, v in document.items() if k != "teaching"}
        if self._teaching is None or self._teaching[0] is not teaching:
            plain = json.loads(json.dumps(teaching, default=str))
            self._teaching = (teaching, dumps(tidy(plain)))
        text = dumps(tidy(json.loads(json.dumps(rest, default=str))))
        return f'{text[:-1]}{", " if rest else ""}"teaching": {self._teaching[1]}}}'

    def target(self, payload: dict[str, Any]) -> None:
        if self._mqtt is not None:
            document = tidy({"time": self.now_text(), **payload})
            self._mqtt.publish_retained("target", dumps(document))

    def discovery(self, configs: dict[str, dict[str, Any]]) -> None:
        """Home Assistant's discovery configs (topic → config), retained."""
        if self._mqtt is not None:
            for topic, config in configs.items():
                self._mqtt.publish_discovery(topic, dumps(config, ensure_ascii=False))

    def sensors(self, snapshot: SensorSnapshot) -> None:
        if self._mqtt is None:
            return
        payload: dict[str, Any] = {"time": self.now_text()}
        for r in snapshot.readings:
            payload[r.name] = {
                value_key(r.name): r.value,
                "count": r.count,
                "age_ms": r.age_ms,
                "health": r.health.value,
            }
        self._mqtt.publish("sensors", dumps(tidy(payload)))
