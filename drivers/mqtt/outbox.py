"""The outbox: the one bounded queue between the link's publishing API and its publisher.

It holds

* one slot per retained topic: the latest payload wins, older unsent ones are superseded;
* events, bounded by ``event_buffer``: kept while the broker is away, the oldest dropped
  (and counted in `events_dropped`) when full, delivered at QoS 1 in order;
* other messages (telemetry, command results), bounded by ``queue_size``: telemetry is
  dropped while offline (counted in `dropped`), results are kept for the next connection.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Message:
    kind: Literal["retained", "event", "other"]
    suffix: str
    payload: bytes
    qos: int
    retain: bool


class Outbox:
    """The one bounded queue between the publishing API and the publisher task."""

    def __init__(self, queue_size: int, event_buffer: int) -> None:
        self.retained: dict[str, bytes] = {}
        self._dirty: dict[str, None] = {}  # an ordered set of retained suffixes to send
        self._events: deque[Message] = deque()
        self._other: deque[Message] = deque()
        self._queue_size = queue_size
        self._event_buffer = event_buffer
        self._ready = asyncio.Event()
        self.events_dropped = 0
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._dirty) + len(self._events) + len(self._other)

    def put_retained(self, suffix: str, payload: bytes) -> None:
        self.retained[suffix] = payload
        self._dirty[suffix] = None
        self._ready.set()

    def mark_all_retained(self) -> None:
        for suffix in self.retained:
            self._dirty[suffix] = None
        if self._dirty:
            self._ready.set()

    def put_event(self, message: Message) -> None:
        if len(self._events) >= self._event_buffer:
            self._events.popleft()
            self.events_dropped += 1
        self._events.append(message)
        self._ready.set()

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
            suffix = next(iter(self._dirty))
            del self._dirty[suffix]
            return Message("retained", suffix, self.retained[suffix], 1, True)
        if self._events:
            return self._events.popleft()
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
            self._dirty[message.suffix] = None  # sends the latest payload, which may be newer
        elif message.kind == "event":
            if len(self._events) >= self._event_buffer:
                self.events_dropped += 1  # it is the oldest: the one to drop
                return
            self._events.appendleft(message)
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
