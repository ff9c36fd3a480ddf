"""The outbox: the one bounded queue between the link's publishing API and its publisher.

It holds

* one slot per retained topic: the latest payload wins, older unsent ones are superseded;
  a topic is a suffix of the link's base topic, or (``absolute``) a whole topic of its own
  (Home Assistant's discovery configs, under the discovery prefix);
* events, bounded by ``event_buffer``: kept while the broker is away, delivered at QoS 1
  in order; when full, the oldest event of the lowest `Priority` held is dropped (and
  counted in `events_dropped`), so chatter never pushes out an event that matters (the
  gateway's table of which is which: `gateway.telemetry.publish.EVENT_PRIORITY`);
* other messages (telemetry, command results), bounded by ``queue_size``: telemetry is
  dropped while offline (counted in `dropped`), results are kept for the next connection.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Literal

from compensation.finite_json import dumps

Payload = str | bytes | Mapping[str, Any]


class Priority(IntEnum):
    """How hard an event is kept while the broker is away: a full buffer drops the
    oldest event of the lowest priority it holds (the new one, when that is it)."""

    LOW = 0
    NORMAL = 1
    HIGH = 2


@dataclass(frozen=True)
class Message:
    kind: Literal["retained", "event", "other"]
    suffix: str
    payload: bytes
    qos: int
    retain: bool
    absolute: bool = False
    """`suffix` is a whole topic, not one under the link's base topic."""
    priority: Priority = Priority.NORMAL
    """An event's: what a full buffer drops first."""


def check_suffix(suffix: str) -> None:
    """`ValueError` unless `suffix` is a topic under the base topic the link may publish."""
    if not suffix or any(c in suffix for c in "+#") or suffix.startswith("/"):
        raise ValueError(f"bad topic suffix {suffix!r}")
    if suffix in {"status", "cmd"} or suffix.startswith("cmd/"):
        raise ValueError(f"topic suffix {suffix!r} is reserved for the link itself")


def check_discovery_topic(topic: str, prefix: str) -> None:
    """`ValueError` unless `topic` is ``<prefix>/<component>/.../config``-shaped: at least
    two levels under a non-empty `prefix`, none empty, no wildcards."""
    if not prefix:
        raise ValueError("discovery is off: [mqtt] discovery_prefix is empty")
    levels = topic.split("/")
    if (
        not topic.startswith(f"{prefix}/")
        or any(c in topic for c in "+#")
        or "" in levels
        or len(levels) < prefix.count("/") + 3
    ):
        raise ValueError(f"bad discovery topic {topic!r}: not {prefix}/<component>/...")


# A retained slot: (suffix or whole topic, absolute). Two keys, so that a suffix can never
# stand for a whole topic or the other way round.
RetainedKey = tuple[str, bool]


class Outbox:
    """The one bounded queue between the publishing API and the publisher task."""

    def __init__(self, queue_size: int, event_buffer: int) -> None:
        self.retained: dict[RetainedKey, bytes] = {}
        self._dirty: dict[RetainedKey, None] = {}  # an ordered set of retained slots to send
        # One queue per priority, each in order; the number is the event's place in the
        # order of all (a put-back one goes before everything).
        self._events: dict[Priority, deque[tuple[int, Message]]] = {p: deque() for p in Priority}
        self._held = 0
        self._last_order = 0
        self._first_order = 0
        self._other: deque[Message] = deque()
        self._queue_size = queue_size
        self._event_buffer = event_buffer
        self._ready = asyncio.Event()
        self.events_dropped = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._dirty) + self._held + len(self._other)

    def events(self) -> list[Message]:
        """The events held, in the order they go out."""
        held = [entry for queue in self._events.values() for entry in queue]
        return [message for _, message in sorted(held, key=lambda entry: entry[0])]

    def put_retained(self, suffix: str, payload: bytes, *, absolute: bool = False) -> None:
        key = (suffix, absolute)
        self.retained[key] = payload
        self._dirty[key] = None
        self._ready.set()

    def mark_all_retained(self) -> None:
        for key in self.retained:
            self._dirty[key] = None
        if self._dirty:
            self._ready.set()

    def put_event(self, message: Message) -> None:
        self._last_order += 1
        self._events[message.priority].append((self._last_order, message))
        self._held += 1
        self._bound_events()
        self._ready.set()

    def _bound_events(self) -> None:
        while self._held > self._event_buffer:
            lowest = next(queue for queue in self._events.values() if queue)
            lowest.popleft()
            self._held -= 1
            self.events_dropped += 1

    def _take_event(self) -> Message | None:
        first: deque[tuple[int, Message]] | None = None
        for queue in self._events.values():
            if queue and (first is None or queue[0][0] < first[0][0]):
                first = queue
        if first is None:
            return None
        self._held -= 1
        return first.popleft()[1]

    def put_other(self, message: Message) -> None:
        if len(self._other) >= self._queue_size:
            # Prefer losing old telemetry over losing a command result or the newest sample.
            stale = next((m for m in self._other if m.qos == 0), None)
            if stale is None:
                self.dropped += 1
                return
            self._other.remove(stale)
            self.dropped += 1
        self._other.append(message)
        self._ready.set()

    def take(self) -> Message | None:
        """Retained state first (dashboards want the present), then events, then the rest."""
        if self._dirty:
            key = next(iter(self._dirty))
            del self._dirty[key]
            suffix, absolute = key
            return Message("retained", suffix, self.retained[key], 1, True, absolute)
        if self._held:
            return self._take_event()
        if self._other:
            return self._other.popleft()
        self._ready.clear()
        return None

    async def get(self) -> Message:
        while (message := self.take()) is None:
            await self._ready.wait()
        return message

    def put_back(self, message: Message) -> None:
        """A message whose publish failed: it goes out first on the next connection."""
        if message.kind == "retained":
            # Sends the latest payload, which may be newer.
            self._dirty[(message.suffix, message.absolute)] = None
        elif message.kind == "event":
            # The oldest of all: dropped first if the buffer is full and it is the lowest.
            self._first_order -= 1
            self._events[message.priority].appendleft((self._first_order, message))
            self._held += 1
            self._bound_events()
        elif message.qos > 0:
            self._other.appendleft(message)
        else:
            self.dropped += 1
            return
        self._ready.set()

    def drop_telemetry(self) -> None:
        """Telemetry from before a disconnect is stale by the time the link is back."""
        kept = deque(m for m in self._other if m.qos > 0)
        self.dropped += len(self._other) - len(kept)
        self._other = kept


@dataclasses.dataclass(frozen=True)
class MqttLinkStats:
    """The link's state at one moment, for the gateway's `state` topic and diagnostics."""

    connected: bool
    published: int
    events_dropped: int
    dropped: int
    reconnects: int
    pending: int
    last_error: str | None
    broker: str = ""
    """``mqtt://host:port``, or ``mqtts://`` with TLS."""
    tls: bool = False
    tls_failure: str | None = None
    """`TlsFailure` of `last_error` when the TLS handshake failed (``expired``, ...)."""

    def as_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def encode(payload: Payload) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, str):
        return payload.encode("utf-8")
    try:
        # NaN and infinity go out as null (compensation.finite_json), never dropped.
        return dumps(payload, separators=(",", ":")).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"payload is not JSON-serialisable: {exc}") from exc
