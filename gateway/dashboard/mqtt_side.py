"""The dashboard's client of the broker: a thin loop around the pure `model.Dashboard`.

`BrokerWatch.run()` connects with `[mqtt]`'s broker, credentials and TLS
(`drivers.mqtt.transport.connect`, the gateway's own TLS checks), subscribes to every
rig's `TOPICS` (``rodfeed/+/status``, ``rodfeed/+/state``, …) and hands each message to
the model (a payload above `fields.THREAD_PARSE_BYTES` parsed in a thread, off the event
loop; one the model cannot take logged once a minute per rig and topic, and shown on
the page); what the model says changed goes to `on_change` (the page's hub). A lost
broker is recorded (`model.set_broker`, shown on the page), logged once per distinct
failure and retried with `[mqtt]`'s backoff (`drivers.backoff`, as `MqttLink` does); the
broker's retained messages come again on each connection. It publishes nothing: commands
go out through `drivers.mqtt.client.send_command`, on their own connection.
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
                for topic in TOPICS:
                    await client.subscribe(f"rodfeed/+/{topic}", qos=1)
                self.connections += 1
                if self.last_error is not None:
                    log.info("dashboard: MQTT: connected to %s again", self.url)
                self.last_error = None
                self._say(True, None)
                async for message in client.messages:
                    payload = message.payload
                    data = bytes(payload) if isinstance(payload, bytes | bytearray) else b""
                    await self.take(str(message.topic), data)
                raise MqttConnectionLostError(f"connection to {self.url} lost: stream ended")
        finally:
            with contextlib.suppress(transport.MqttError, OSError):
                await client.__aexit__(None, None, None)
