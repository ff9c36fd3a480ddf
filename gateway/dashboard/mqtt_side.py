"""The dashboard's client of the broker: a thin loop around the pure `model.Dashboard`.

`BrokerWatch.run()` connects with `[mqtt]`'s broker, credentials and TLS
(`drivers.mqtt.transport.connect`, the gateway's own TLS checks), subscribes to every
rig's `EVERY_RIG` topics (``rodfeed/+/status``, ``rodfeed/+/state``, …) and to the live
`FOLLOWED` topics (``rodfeed/<rig>/sensors``) of the rigs an open page shows
(`follow` / `unfollow`, told by the page's hub), and hands each message to the model (a
payload above `fields.THREAD_PARSE_BYTES` parsed in a thread, off the event loop; one
the model cannot take logged once a minute per rig and topic, and shown on the page);
what the model says changed goes to `on_change` (the page's hub).

Why the sensors only of the rigs on a page: a gateway publishes them at up to 10 Hz, and
on a broker of a few hundred rigs they would be two thirds of what the dashboard reads
(each message costs its client ~0.1 ms: 200 rigs' sensors alone are a fifth of a core),
for values no page shows. Every rig's `state` brings its sensors too (every
`[service] state_period_ms`), so a rig no page shows is current to that period, and the
page opened on it is sent the live values from its subscription on.

A lost broker is recorded (`model.set_broker`, shown on the page), logged once per
distinct failure and retried with `[mqtt]`'s backoff (`drivers.backoff`, as `MqttLink`
does); the broker's retained messages come again on each connection, and the followed
rigs are subscribed again. It publishes nothing: commands go out through
`drivers.mqtt.client.send_command`, on their own connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import ssl
import time
import uuid
from collections.abc import Callable

from config.links import MqttConfig
from drivers.backoff import Backoff
from drivers.mqtt import transport
from drivers.mqtt.errors import MqttConnectionLostError, MqttLinkError
from drivers.repeats import Repeats
from gateway.dashboard import fields
from gateway.dashboard.model import TOPICS, Changes, Dashboard

log = logging.getLogger("rodfeed.dashboard")

FOLLOWED = ("sensors",)
EVERY_RIG = tuple(topic for topic in TOPICS if topic not in FOLLOWED)
_NOT_IN_A_LEVEL = frozenset("/+#\0")


def followable(rig: str) -> bool:
    """Whether `rig` can be one level of a topic filter: no wildcard may come from a page
    (``rig=+`` would subscribe every rig's sensors)."""
    if not rig or len(rig) > 64 or not _NOT_IN_A_LEVEL.isdisjoint(rig):
        return False
    try:
        rig.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


class BrokerWatch:
    def __init__(
        self,
        config: MqttConfig,
        model: Dashboard,
        on_change: Callable[[Changes], None],
        *,
        tls_context: ssl.SSLContext | None = None,
        clock: Callable[[], float] = time.monotonic,
        rng: random.Random | None = None,
    ) -> None:
        self._config = config
        self._model = model
        self._on_change = on_change
        self._clock = clock
        self._tls = tls_context if tls_context is not None else transport.build_tls_context(config)
        self._backoff = Backoff(
            config.reconnect_initial_ms / 1e3,
            config.reconnect_max_ms / 1e3,
            config.reconnect_jitter,
            rng if rng is not None else random.Random(),
        )
        self.url = transport.broker_url(config)
        self.client_id = f"rodfeed-dashboard-{uuid.uuid4().hex[:8]}"
        self.connections = 0
        self.last_error: str | None = None
        self._unreadable = Repeats()
        self.followed: dict[str, int] = {}
        """The rigs open pages show, each with its count of pages."""
        self._follow_changed = asyncio.Event()

    def follow(self, rig: str) -> None:
        """A page opened on `rig`: its live topics are read while one is open."""
        if followable(rig):
            self.followed[rig] = self.followed.get(rig, 0) + 1
            self._follow_changed.set()

    def unfollow(self, rig: str) -> None:
        count = self.followed.get(rig, 0) - 1
        if count > 0:
            self.followed[rig] = count
        elif self.followed.pop(rig, None) is not None:
            self._follow_changed.set()

    def _say(self, connected: bool, error: str | None) -> None:
        self._on_change(self._model.set_broker(connected, self.url, error))

    async def run(self) -> None:
        """Watch the broker until cancelled; never raises for the broker's sake."""
        logged: str | None = None
        while True:
            connections = self.connections
            try:
                await self._session()
            except MqttLinkError as exc:
                self.last_error = str(exc)
            except Exception as exc:
                log.exception("dashboard: MQTT session failed unexpectedly")
                self.last_error = f"internal error: {exc!r}"
            if self.connections != connections:
                self._backoff.reset()
                logged = None
            self._say(False, self.last_error)
            delay = self._backoff.next_s()
            if self.last_error != logged:
                logged = self.last_error
                log.warning("dashboard: MQTT: %s; retrying (next in %.1f s)", logged, delay)
            await asyncio.sleep(delay)

    async def take(self, topic: str, data: bytes) -> None:
        """One message into the model (in order: the next waits for a parse in a thread)."""
        read: fields.Read | None = None  # a status is text, read by the model
        if not topic.endswith("/status"):
            if len(data) > fields.THREAD_PARSE_BYTES:
                read = await asyncio.to_thread(fields.read_json, data)
            else:
                read = fields.read_json(data)
        if read is not None and read.problem is not None and data:
            unsaid = self._unreadable.occurred(topic, self._clock())
            if unsaid is not None:
                more = f" ({unsaid} more since it was last said)" if unsaid else ""
                log.warning("dashboard: %s: %s; shown on the page%s", topic, read.problem, more)
        self._on_change(self._model.apply(topic, data, self._clock(), read))

    async def _session(self) -> None:
        client = await transport.connect(self._config, self.client_id, tls_context=self._tls)
        try:
            with transport.mqtt_errors(MqttConnectionLostError, f"connection to {self.url} lost"):
                # QoS 0: the dashboard only reads, on a clean session: what QoS 1 would
                # add (the broker's resend) ends with the connection anyway, and its
                # PUBACK for each state and event cost nearly half the dashboard's time on a
                # fleet (benchmarks/bench_fleet.py). An event lost with a connection
                # shows as a gap in its rig's `seq` (counted as missed).
                for topic in EVERY_RIG:
                    await client.subscribe(f"rodfeed/+/{topic}", qos=0)
                self.connections += 1
                if self.last_error is not None:
                    log.info("dashboard: MQTT: connected to %s again", self.url)
                self.last_error = None
                self._say(True, None)
                following = asyncio.create_task(self._follow(client), name="dashboard-follow")
                try:
                    async for message in client.messages:
                        payload = message.payload
                        data = bytes(payload) if isinstance(payload, bytes | bytearray) else b""
                        await self.take(str(message.topic), data)
                finally:
                    following.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await following
                raise MqttConnectionLostError(f"connection to {self.url} lost: stream ended")
        finally:
            with contextlib.suppress(transport.MqttError, OSError):
                await client.__aexit__(None, None, None)

    async def _follow(self, client: transport.Client) -> None:
        """Keep the session's subscriptions to the followed rigs' live topics in step
        with `followed`. A subscription that fails is tried again at the next change;
        a connection that broke ends the session's message loop, and the next session
        subscribes them all again."""
        subscribed: set[str] = set()
        while True:
            self._follow_changed.clear()
            wanted = set(self.followed)
            with contextlib.suppress(transport.MqttError):
                for rig in sorted(wanted - subscribed):
                    for topic in FOLLOWED:
                        await client.subscribe(f"rodfeed/{rig}/{topic}", qos=0)
                    subscribed.add(rig)
                for rig in sorted(subscribed - wanted):
                    for topic in FOLLOWED:
                        await client.unsubscribe(f"rodfeed/{rig}/{topic}")
                    subscribed.discard(rig)
            await self._follow_changed.wait()
