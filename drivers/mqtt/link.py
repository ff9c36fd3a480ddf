"""`MqttLink`: the gateway's MQTT link to the dashboards (interfaces §6).

One task (`run()`, or the task started by ``async with``) owns the connection. Each attempt
builds a fresh client (`transport.make_client`, inside the running loop, as aiomqtt v2
requires) with the last will ``rodfeed/<rig>/status`` = ``offline`` (retained, QoS 1). On
every (re)connect it

1. subscribes ``rodfeed/<rig>/cmd/+``,
2. publishes retained ``online`` (retained too, or late subscribers would see the will),
3. re-publishes the latest payload of every retained topic (``state``, ``target``, ...) so a
   broker restarted without persistence gets them back,
4. flushes the events buffered while the broker was away, oldest first,

then runs two tasks until the link breaks: a publisher draining the outbox, and a reader
of the client's messages (which is also what notices a dead link: a client that only
publishes would not see it until its next publish). A broken link is recorded in
`last_error` (and `stats()`), logged once per distinct failure, and retried after the
backoff of `drivers.backoff` (`[mqtt] reconnect_*`, full jitter by default); the attempt
count resets once a connection got through its connect sequence.

With ``[mqtt] tls`` the TLS context is built once, here, from ``ca_file``, ``cert_file``
and ``key_file`` (`transport.build_tls_context`; a file that cannot be used is
`MqttTlsConfigError`, which stops the start). The broker's certificate and host name are
always verified; a failed handshake is `MqttTlsError`, whose message says which check
failed and names the broker, and it is retried like any other failure, never bypassed.

Publishing (`publish_retained`, `publish_discovery`, `publish`, `publish_event`, `answer`)
never blocks and never raises because the broker is away: it only puts a message into
the `Outbox`, the one bounded queue the publisher task consumes, sequentially (many
concurrent QoS 1 publishes time out in aiomqtt). A payload over `MAX_PUBLISH_BYTES` is
not sent (counted in `dropped`, logged once per topic; a result becomes an error
answer): the broker would disconnect the gateway for it, on every reconnect.

Commands come out of ``async for command in link.commands()`` as validated `Command`
values; `commands.CommandGate` decides what is a command (interfaces §6, §14). A payload
that it refuses is answered at once on ``cmd/<name>/result`` with
``{"id": <id or null>, "ok": false, "error": "..."}`` and never reaches the gateway. No
payload can stop the reader: whatever handling one message raises is answered as an
error and logged, and the reader goes on.

`close()` (or leaving the context) publishes retained ``offline`` before the clean
disconnect, because the broker sends no will on a clean disconnect. Cancelling `run()`
does the same on a best-effort basis, then re-raises the cancellation.

MQTT trouble is state here, never an exception out of `run()`, and this module knows
nothing of the CAN side: a broker going away can never tear anything else down. Errors
are those of `drivers.mqtt.errors`; bad arguments (a topic suffix with wildcards, a
payload that is not JSON-serialisable, ``answer(ok=False)`` without an error) are plain
`ValueError`.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import random
import ssl
import uuid
from collections import deque
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import Any

from config.links import MqttConfig
from drivers.backoff import Backoff, keep_trying
from drivers.lifecycle import AsyncLifecycle, cancel_all
from drivers.mqtt import transport
from drivers.mqtt.access import CommandKeyError, command_gate, has_credentials, load_command_key
from drivers.mqtt.commands import Command, CommandGate, CommandRefusal, NonceStore
from drivers.mqtt.errors import MqttConnectionLostError, MqttLinkError, MqttTlsError
from drivers.mqtt.nonces import NonceFile
from drivers.mqtt.outbox import (
    Message,
    MqttLinkStats,
    Outbox,
    Payload,
    Priority,
    check_discovery_topic,
    check_suffix,
)
from drivers.mqtt.outbox import encode as _encode

# Kept importable from here, where they were first (gateway.cli, gateway.operator, tests).
__all__ = [
    "CommandKeyError",
    "MqttLink",
    "MqttLinkStats",
    "Payload",
    "command_gate",
    "has_credentials",
    "load_command_key",
]

MAX_PUBLISH_BYTES = 192 * 1024
"""The largest payload the link publishes. The broker's `max_packet_size` (256 KiB,
deploy/mosquitto/rodfeed.conf) disconnects a client that sends more; the largest
message, the `state`, is at most 128 KiB (gateway.state)."""
STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"

_log = logging.getLogger(__name__)


class MqttLink(AsyncLifecycle):
    """The MQTT link; an async context manager, or `run()` in the caller's TaskGroup."""

    def __init__(
        self,
        config: MqttConfig,
        rig_id: str,
        *,
        queue_size: int = 256,
        event_buffer: int = 1000,
        command_queue_size: int = 32,
        backoff_initial_s: float | None = None,
        backoff_max_s: float | None = None,
        client_id: str | None = None,
        rng: random.Random | None = None,
        tls_context: ssl.SSLContext | None = None,
        keepalive_s: int = 15,
        timeout_s: float = 5.0,
        close_timeout_s: float = 2.0,
        gate: CommandGate | None = None,
        wall_clock: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    ) -> None:
        if not rig_id or any(c in rig_id for c in "/+#"):
            raise ValueError(f"rig_id {rig_id!r} must be a non-empty topic level")
        if queue_size < 1 or event_buffer < 1 or command_queue_size < 1:
            raise ValueError("queue_size, event_buffer and command_queue_size must be ≥ 1")
        self._config = config
        self.base_topic = f"rodfeed/{rig_id}"
        # Stable across reconnects, so the broker replaces a half-open old session of ours.
        self.client_id = client_id or f"rodfeed-{rig_id}-{uuid.uuid4().hex[:8]}"
        # The configuration's backoff unless a test gives its own knobs.
        self._backoff = Backoff(
            config.reconnect_initial_ms / 1e3 if backoff_initial_s is None else backoff_initial_s,
            config.reconnect_max_ms / 1e3 if backoff_max_s is None else backoff_max_s,
            config.reconnect_jitter,
            rng if rng is not None else random.Random(),
        )
        self._keepalive_s = keepalive_s
        self._timeout_s = timeout_s
        self._close_timeout_s = close_timeout_s
        # Built once, so that a file that cannot be used stops the start (MqttConfigError)
        # rather than failing every attempt; a renewed certificate needs a restart.
        self._tls_context = (
            tls_context if tls_context is not None else transport.build_tls_context(config)
        )
        self.broker = transport.broker_url(config)
        self.has_credentials = has_credentials(config)
        self._gate = gate if gate is not None else command_gate(config, rig_id)
        self._wall = wall_clock
        self._outbox = Outbox(queue_size, event_buffer)
        self._commands: asyncio.Queue[Command] = asyncio.Queue(maxsize=command_queue_size)
        self._closing = asyncio.Event()
        self._stopped = asyncio.Event()
        self._run_task: asyncio.Task[None] | None = None
        self._own_task: asyncio.Task[None] | None = None
        self.connected = False
        """True between a completed connect sequence and the loss of that connection."""
        self.published = 0
        """Messages the broker accepted (QoS 1: acknowledged), `online`/`offline` included."""
        self.reconnects = 0
        """Connections made after the first one."""
        self.connections = 0
        self.last_error: MqttLinkError | None = None
        self._in_flight: asyncio.Future[None] | None = None  # the publish now out
        self._oversize: set[str] = set()  # topics an oversize message was refused on
        self.recent_backoffs_s: deque[float] = self._backoff.recent_s
        """The last waits before reconnecting, in seconds (for diagnostics and tests)."""

    # -- counters as data ----------------------------------------------------------------

    @property
    def events_dropped(self) -> int:
        return self._outbox.events_dropped

    @property
    def dropped(self) -> int:
        """Telemetry and results discarded: published while offline, or the queue full."""
        return self._outbox.dropped

    @property
    def pending(self) -> int:
        return len(self._outbox)

    def stats(self) -> MqttLinkStats:
        return MqttLinkStats(
            connected=self.connected,
            published=self.published,
            events_dropped=self.events_dropped,
            dropped=self.dropped,
            reconnects=self.reconnects,
            pending=self.pending,
            last_error=None if self.last_error is None else str(self.last_error),
            broker=self.broker,
            tls=self._config.tls,
            tls_failure=str(self.last_error.failure)
            if isinstance(self.last_error, MqttTlsError)
            else None,
        )

    # -- publishing API (never blocks, never raises for the broker's sake) ---------------

    def _fits(self, topic: str, data: bytes) -> bool:
        """Whether `data` may go out: nothing over `MAX_PUBLISH_BYTES` (the broker would
        disconnect the gateway for it, and again after every reconnect). Dropped and
        counted otherwise, said once per topic."""
        if len(data) <= MAX_PUBLISH_BYTES:
            return True
        self._outbox.dropped += 1
        if topic not in self._oversize:
            self._oversize.add(topic)
            _log.error(
                "MQTT: a %d-byte message on %s is not sent (at most %d bytes)",
                len(data),
                topic,
                MAX_PUBLISH_BYTES,
            )
        return False

    def publish_retained(self, suffix: str, payload_json: Payload) -> None:
        """Set the retained payload of ``<base>/<suffix>``; kept and re-sent on reconnect."""
        check_suffix(suffix)
        data = _encode(payload_json)
        if self._fits(suffix, data):
            self._outbox.put_retained(suffix, data)

    def publish_discovery(self, topic: str, payload_json: Payload) -> None:
        """Set the retained payload of `topic`, a whole topic under ``[mqtt]
        discovery_prefix`` (Home Assistant's discovery configs, interfaces §12); kept and
        re-sent on every reconnect like the retained topics under the base topic. The one
        way out of the base topic, and only under that prefix: the broker's ACL grants the
        rig no more (deploy/mosquitto/rodfeed.acl)."""
        check_discovery_topic(topic, self._config.discovery_prefix)
        data = _encode(payload_json)
        if self._fits(topic, data):
            self._outbox.put_retained(topic, data, absolute=True)

    def publish(self, suffix: str, payload: Payload, qos: int = 0) -> None:
        """Non-retained publish; dropped (and counted) while the broker is away."""
        check_suffix(suffix)
        if qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, got {qos}")
        data = _encode(payload)
        if not self.connected:
            self._outbox.dropped += 1
            return
        if self._fits(suffix, data):
            self._outbox.put_other(Message("other", suffix, data, qos, False))

    def publish_event(self, payload: Payload, priority: Priority = Priority.NORMAL) -> None:
        """An event on ``<base>/events`` at QoS 1; buffered while the broker is away, where
        a full buffer drops the oldest event of the lowest `priority` first."""
        data = _encode(payload)
        if self._fits("events", data):
            self._outbox.put_event(Message("event", "events", data, 1, False, priority=priority))

    async def answer(
        self,
        command: Command,
        ok: bool,
        result: Mapping[str, Any] | None = None,
        error: str | None = None,
    ) -> None:
        """The gateway's answer to a command, on ``cmd/<name>/result`` with its id."""
        if ok and error is not None:
            raise ValueError("an answer with ok=True carries no error")
        if not ok and not error:
            raise ValueError("an answer with ok=False needs an error")
        body: dict[str, Any] = {"id": command.id, "ok": ok}
        if ok:
            body["result"] = dict(result) if result is not None else {}
        else:
            body["error"] = error
            if result is not None:
                body["result"] = dict(result)
        self._result(command.name, body)

    def _result(self, name: str, body: Mapping[str, Any]) -> None:
        data = _encode(body)
        if len(data) > MAX_PUBLISH_BYTES:
            # The commander still learns what became of its command.
            error = f"the result is {len(data)} bytes, more than {MAX_PUBLISH_BYTES}: not sent"
            data = _encode({"id": body.get("id"), "ok": False, "error": error})
        self._outbox.put_other(Message("other", f"cmd/{name}/result", data, 1, False))

    # -- commands ------------------------------------------------------------------------

    def keep_nonces(self, path: Path) -> str | None:
        """Keep the nonces of accepted signed commands in `path` too (`nonces.NonceFile`),
        so that a command accepted before a restart is refused after it; blocking (call
        before the link runs). Without a command key, nothing (no file). Returns why the
        file's history was lost (the gate then refuses commands signed before the skew
        has passed), or None."""
        if self._gate.key is None:
            return None
        store = NonceFile.load(
            path, self._wall().timestamp(), max_clock_skew_s=self._gate.max_clock_skew_s
        )
        self._gate.nonces = store
        return store.problem

    @property
    def nonces(self) -> NonceStore:
        """The nonces of the signed commands this link accepted: another face's gate that
        shares them carries out a signed command once, whichever face it came through."""
        return self._gate.nonces

    async def commands(self) -> AsyncIterator[Command]:
        """Validated commands, in arrival order; ends once the link is closed."""
        while True:
            if not self._commands.empty():
                yield self._commands.get_nowait()
                continue
            if self._closing.is_set():
                return
            getter = asyncio.ensure_future(self._commands.get())
            closing = asyncio.ensure_future(self._closing.wait())
            try:
                await asyncio.wait((getter, closing), return_when=asyncio.FIRST_COMPLETED)
            finally:
                closing.cancel()
                if not getter.done():
                    getter.cancel()
            if getter.done() and not getter.cancelled():
                yield getter.result()

    def _on_message(self, message: transport.Message) -> None:
        name = str(message.topic).removeprefix(f"{self.base_topic}/cmd/")
        try:
            self._take(name, message)
        except Exception as exc:
            # A bug in handling one message must not stop the reader (interfaces §14):
            # that message is answered as an error and the next one is read.
            _log.exception("MQTT command on cmd/%s could not be handled", name)
            self._result(name, {"id": None, "ok": False, "error": f"internal error: {exc!r}"})

    def _take(self, name: str, message: transport.Message) -> None:
        raw = bytes(message.payload) if isinstance(message.payload, bytes | bytearray) else b""
        parsed = self._gate.parse(name, raw, retained=bool(message.retain), now=self._wall())
        if isinstance(parsed, CommandRefusal):
            self._result(parsed.name, {"id": parsed.id, "ok": False, "error": parsed.error})
            return
        try:
            self._commands.put_nowait(parsed)
        except asyncio.QueueFull:
            self._result(
                parsed.name,
                {"id": parsed.id, "ok": False, "error": "gateway busy: too many pending commands"},
            )

    # -- lifecycle -----------------------------------------------------------------------

    async def _on_enter(self) -> None:
        if self._own_task is not None or self._run_task is not None:
            raise RuntimeError("MqttLink is already running")
        self._own_task = asyncio.create_task(self.run(), name="mqtt-link")

    async def _on_exit(self) -> None:
        await self.close()

    async def close(self) -> None:
        """Publish retained `offline`, disconnect cleanly and end `run()`."""
        self._closing.set()
        task = self._run_task
        if task is None or task.done():
            return
        # The clean path is bounded by the close and client timeouts; a connect attempt
        # stuck in paho's blocking connect is cut short by cancellation instead.
        limit = self._close_timeout_s * 2 + self._timeout_s * 2
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(limit):
                await self._stopped.wait()
        await cancel_all((task,))
        own, self._own_task = self._own_task, None
        if own is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await own

    async def run(self) -> None:
        """Own the connection until `close()`; only cancellation ever comes out of it."""
        if self._run_task is not None:
            raise RuntimeError("MqttLink.run() is already running")
        self._run_task = asyncio.current_task()
        self._stopped.clear()
        try:
            await keep_trying(
                self._session,
                backoff=self._backoff,
                closing=self._closing,
                connections=lambda: self.connections,
                expected=MqttLinkError,
                failed=self._failed,
                last_error=lambda: self.last_error,
                what="MQTT",
                log=_log,
            )
        finally:
            self.connected = False
            self._run_task = None
            self._stopped.set()

    def _failed(self, error: MqttLinkError) -> None:
        self.last_error = error

    async def _session(self) -> bool:
        """One connection, from connect to loss or close. True if it got fully connected.

        Raises `MqttConnectError` / `MqttConnectionLostError` for the caller to record."""
        # A fresh client per attempt: aiomqtt's state is per connection. A failure here is
        # MqttConnectError, or MqttTlsError saying what was wrong with which certificate.
        client = await transport.connect(
            self._config,
            self.client_id,
            will=(f"{self.base_topic}/status", STATUS_OFFLINE.encode()),
            tls_context=self._tls_context,
            keepalive_s=self._keepalive_s,
            timeout_s=self._timeout_s,
        )
        established = False
        try:
            try:
                await client.subscribe(f"{self.base_topic}/cmd/+", qos=1)
                await self._send(client, "status", STATUS_ONLINE.encode(), retain=True)
                self._outbox.mark_all_retained()
                established = True
                self.connected = True
                if self.last_error is not None:
                    _log.info("MQTT: connected to %s again", self.broker)
                self.connections += 1
                if self.connections > 1:
                    self.reconnects += 1
                await self._serve(client)
            except asyncio.CancelledError:
                await self._say_offline(client)
                raise
            finally:
                self.connected = False
                self._outbox.drop_telemetry()
                with contextlib.suppress(transport.MqttError, OSError):
                    await client.__aexit__(None, None, None)
                await self._end_in_flight()
        except (transport.MqttError, OSError) as exc:
            raise MqttConnectionLostError(f"connection to {self.broker} lost: {exc}") from exc
        return established

    async def _serve(self, client: transport.Client) -> None:
        """Publisher and reader until one fails (raised) or `close()` (clean offline)."""
        publisher = asyncio.create_task(self._publisher(client), name="mqtt-publisher")
        reader = asyncio.create_task(self._reader(client), name="mqtt-reader")
        closing = asyncio.create_task(self._closing.wait(), name="mqtt-closing")
        tasks = (publisher, reader, closing)
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_all(tasks)
        for task in (publisher, reader):
            if task.done() and not task.cancelled() and (exc := task.exception()) is not None:
                raise exc
        # Closing: give what is queued (events of a last feed, say) a short chance first;
        # the message the publisher was sending ends first (put back, it went out twice).
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self._close_timeout_s):
                if self._in_flight is not None:
                    with contextlib.suppress(transport.MqttError, OSError):
                        await self._in_flight
                while (message := self._outbox.take()) is not None:
                    await self._publish_message(client, message)
        await self._send(client, "status", STATUS_OFFLINE.encode(), retain=True)

    async def _end_in_flight(self) -> None:
        """A publish still out when its connection ends fails with it (and is put back
        for the next connection, which is right: nobody knows whether it arrived)."""
        in_flight, self._in_flight = self._in_flight, None
        if in_flight is not None:
            with contextlib.suppress(transport.MqttError, OSError, asyncio.CancelledError):
                await in_flight

    async def _publisher(self, client: transport.Client) -> None:
        """Cancelled while it waits for a message, never while one is out: paho has sent
        the PUBLISH by then, and a cancel would put back (and send again on close) an
        event the broker already has (the same `seq` twice, a field report)."""
        while True:
            message = await self._outbox.get()
            self._in_flight = asyncio.ensure_future(self._publish_message(client, message))
            try:
                await asyncio.shield(self._in_flight)
            finally:
                if self._in_flight.done():
                    self._in_flight = None

    async def _publish_message(self, client: transport.Client, message: Message) -> None:
        try:
            await self._send(
                client,
                message.suffix,
                message.payload,
                qos=message.qos,
                retain=message.retain,
                absolute=message.absolute,
            )
        except BaseException:
            self._outbox.put_back(message)
            raise

    async def _send(
        self,
        client: transport.Client,
        suffix: str,
        payload: bytes,
        *,
        qos: int = 1,
        retain: bool = False,
        timeout_s: float | None = None,
        absolute: bool = False,
    ) -> None:
        await client.publish(
            suffix if absolute else f"{self.base_topic}/{suffix}",
            payload,
            qos=qos,
            retain=retain,
            timeout=timeout_s if timeout_s is not None else self._timeout_s,
        )
        self.published += 1

    async def _reader(self, client: transport.Client) -> None:
        async for message in client.messages:
            self._on_message(message)
        raise transport.MqttError("message stream ended")

    async def _say_offline(self, client: transport.Client) -> None:
        """Best effort while being cancelled: a clean disconnect sends no will."""
        with contextlib.suppress(transport.MqttError, OSError):
            await self._send(
                client,
                "status",
                STATUS_OFFLINE.encode(),
                retain=True,
                timeout_s=self._close_timeout_s,
            )
