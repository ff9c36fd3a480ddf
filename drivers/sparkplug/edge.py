"""`SparkplugEdge`: one Sparkplug B 3.0 edge node's MQTT session (its own, beside the
gateway's MQTT link).

One task (`run()`, or the task ``async with`` starts) owns the session and its retry
loop. Each connect attempt takes the next ``bdSeq`` (0..255, wrapping; kept in memory,
not on disk: see below) and builds a fresh client (`drivers.mqtt.transport`, which also
builds the TLS context and translates aiomqtt's errors) whose will is the NDEATH with
that ``bdSeq`` (QoS 1, not retained): a fresh one, because the will is set at CONNECT
and changes with every attempt. Then it

1. subscribes ``spBv1.0/<group>/NCMD/<edge node>`` (QoS 1) and, with a primary host,
   ``spBv1.0/STATE/<host>``;
2. publishes the NBIRTH (QoS 0, ``seq`` 0, the same ``bdSeq``, every metric with its
   current value) at once, or with a primary host once its STATE says online;
3. publishes the changes `update` queued as NDATA (QoS 0, aliases only, ``seq`` one more
   each time, 255 then 0) until the session ends.

A new birth (``seq`` back to 0) follows a ``Node Control/Rebirth`` = true in an NCMD,
a primary host's STATE online newer than the one the last birth waited for (the host
came back), and a full queue of changes (the birth carries every value again). A STATE
offline of the primary host after the birth publishes the NDEATH, disconnects and starts
over: the next session waits for the host's STATE online again (3.0's rule). A clean
stop (`close()`, leaving the context) publishes the NDEATH, then disconnects: a broker
sends no will on a clean disconnect.

`update` never blocks and never raises for the broker's sake: it records the current
values and queues the changed ones (bounded: `pending_limit`), only while a birth is
out. NCMD writes to writable metrics come out of ``async for w in edge.writes()`` as
`payloads.Write` (and `payloads.Refusal` for a write to a writable metric that is not
taken: wrong type, null); ``Node Control/Rebirth`` is handled here. No payload stops the
reader: a bad NCMD or STATE is refused or ignored, counted, and said once a minute.

Trouble with the broker is state (`last_error`, `stats()`), logged once per distinct
failure and retried after `drivers.backoff`'s wait (`[sparkplug] reconnect_*`), never an
exception out of `run()`.

The client id is stable (``rodfeed-spb-<group>-<edge node>``): after a crash, the
restarted node's connect takes the dead session over, and the broker sends that
session's NDEATH before the new birth, in that order. So a ``bdSeq`` that starts again
at 0 after a restart cannot make a host take the old NDEATH for the new birth's; it is
therefore not kept on disk.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import random
import ssl
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from config.links import SparkplugConfig
from drivers.backoff import Backoff, keep_trying
from drivers.lifecycle import AsyncLifecycle, cancel_all
from drivers.mqtt import transport
from drivers.mqtt.errors import MqttLinkError, MqttTlsConfigError, MqttTlsError
from drivers.repeats import Repeats
from drivers.sparkplug.errors import (
    SparkplugConfigError,
    SparkplugConnectError,
    SparkplugConnectionLostError,
    SparkplugError,
)
from drivers.sparkplug.host import HostVerdict, HostWatch
from drivers.sparkplug.payloads import (
    BDSEQ_SPEC,
    MAX_DATA_METRICS,
    REBIRTH_SPEC,
    Change,
    MetricSpec,
    NodeTable,
    Refusal,
    Value,
    Write,
    birth,
    check_value,
    data,
    death,
    next_bdseq,
    next_seq,
    parse_command,
)
from drivers.sparkplug.topics import NodeTopics, state_topic

MAX_PASSWORD_BYTES = 4096
MAX_TEXT_CHARS = 32 * 1024
"""A text value longer than this is cut (ending in "…"): a birth holds every value, and
the broker's packet limit (256 KiB, deploy/mosquitto/rodfeed.conf) disconnects a client
that sends more, at every reconnect again."""
MAX_DATA_BYTES = 64 * 1024
"""About the most one NDATA carries; more changes go out in the next one."""

_log = logging.getLogger(__name__)


def _wall_ms() -> int:
    return time.time_ns() // 1_000_000


@dataclass(frozen=True)
class _Broker:
    """`transport.BrokerSettings` of the session: `[sparkplug]` with the password read."""

    host: str
    port: int
    username: str
    password: str
    tls: bool
    ca_file: str
    cert_file: str
    key_file: str


def read_password(path: str) -> str:
    """The password in `path`: its text without the line end; `SparkplugConfigError`
    naming the file when it cannot be read or is empty."""
    try:
        with Path(path).open("rb") as file:
            raw = file.read(MAX_PASSWORD_BYTES + 1)
    except OSError as exc:
        raise SparkplugConfigError(
            f"[sparkplug] password_file {path}: {exc.strerror or exc}"
        ) from exc
    if len(raw) > MAX_PASSWORD_BYTES:
        raise SparkplugConfigError(
            f"[sparkplug] password_file {path}: more than {MAX_PASSWORD_BYTES} bytes"
        )
    try:
        password = raw.decode("utf-8").rstrip("\r\n")
    except UnicodeDecodeError as exc:
        raise SparkplugConfigError(f"[sparkplug] password_file {path}: not UTF-8") from exc
    if not password:
        raise SparkplugConfigError(f"[sparkplug] password_file {path}: empty")
    return password


@dataclass(frozen=True)
class SparkplugStats:
    """The edge node's session at one moment (diagnostics, the gateway's `state`)."""

    connected: bool
    born: bool
    bdseq: int | None
    seq: int
    births: int
    published: int
    pending: int
    dropped: int
    refused: int
    reconnects: int
    host_online: bool | None
    """The primary host's last STATE in this session; None without a primary host."""
    last_error: str | None
    broker: str
    tls_failure: str | None

    def as_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class SparkplugEdge(AsyncLifecycle):
    """The edge node; an async context manager, or `run()` in the caller's TaskGroup."""

    # Longer than a screen: every piece of the session's state is made here, with what it
    # means, so that what a session resets and what outlives it reads in one place.
    def __init__(
        self,
        config: SparkplugConfig,
        rig_id: str,
        metrics: Iterable[MetricSpec],
        *,
        client_id: str | None = None,
        backoff_initial_s: float | None = None,
        backoff_max_s: float | None = None,
        rng: random.Random | None = None,
        tls_context: ssl.SSLContext | None = None,
        keepalive_s: int = 15,
        timeout_s: float = 5.0,
        close_timeout_s: float = 2.0,
        pending_limit: int = 4096,
        writes_queue_size: int = 32,
        wall_ms: Callable[[], int] = _wall_ms,
    ) -> None:
        if pending_limit < 1 or writes_queue_size < 1:
            raise ValueError("pending_limit and writes_queue_size must be ≥ 1")
        self.table = NodeTable(metrics)
        self.topics = NodeTopics(config.group_id, config.edge_node_id or rig_id)
        self.primary_host_id = config.primary_host_id
        self.state_topic = state_topic(config.primary_host_id) if config.primary_host_id else None
        self.client_id = client_id or (
            f"rodfeed-spb-{self.topics.group_id}-{self.topics.edge_node_id}"
        )
        self._broker = _Broker(
            host=config.host,
            port=config.port,
            username=config.username,
            password=read_password(config.password_file) if config.password_file else "",
            tls=config.tls,
            ca_file=config.ca_file,
            cert_file=config.cert_file,
            key_file=config.key_file,
        )
        try:
            # Built once: a file that cannot be used stops the start instead of failing
            # every attempt.
            self._tls_context = (
                tls_context
                if tls_context is not None
                else transport.build_tls_context(self._broker, "sparkplug")
            )
        except MqttTlsConfigError as exc:
            raise SparkplugConfigError(str(exc)) from exc
        self.broker = transport.broker_url(self._broker)
        self._backoff = Backoff(
            config.reconnect_initial_ms / 1e3 if backoff_initial_s is None else backoff_initial_s,
            config.reconnect_max_ms / 1e3 if backoff_max_s is None else backoff_max_s,
            config.reconnect_jitter,
            rng if rng is not None else random.Random(),
        )
        self._keepalive_s = keepalive_s
        self._timeout_s = timeout_s
        self._close_timeout_s = close_timeout_s
        self._pending_limit = pending_limit
        self._wall_ms = wall_ms
        # The current value of every metric of the table but bdSeq and Rebirth.
        self._values: dict[str, Value] = {
            spec.name: None for spec in self.table.metrics if spec not in (BDSEQ_SPEC, REBIRTH_SPEC)
        }
        self._pending: deque[Change] = deque()
        self._writes: asyncio.Queue[Write | Refusal] = asyncio.Queue(maxsize=writes_queue_size)
        self._wake = asyncio.Event()
        self._closing = asyncio.Event()
        self._stopped = asyncio.Event()
        self._host_left = asyncio.Event()
        self._host = HostWatch()
        self._birth_wanted = False
        self._born_on_ms: int | None = None  # the host STATE the birth waited for
        self._next_bdseq = 0
        self._run_task: asyncio.Task[None] | None = None
        self._own_task: asyncio.Task[None] | None = None
        self._refusals = Repeats()
        self._bad_values: set[str] = set()
        self.connected = False
        """True between the subscriptions of a session and its end."""
        self.born = False
        """True once the session's NBIRTH is out (NDATA may follow)."""
        self.bdseq: int | None = None
        """The ``bdSeq`` of the last connect (its will and its births)."""
        self.seq = 0
        """The ``seq`` of the last NBIRTH or NDATA."""
        self.births = 0
        self.published = 0
        self.dropped = 0
        """Changes not sent as NDATA: a full queue (a birth sent them all again)."""
        self.refused = 0
        """NCMD writes not taken, and STATEs ignored."""
        self.connections = 0
        self.reconnects = 0
        self.host_online: bool | None = None
        self.last_error: SparkplugError | None = None
        self.recent_backoffs_s: deque[float] = self._backoff.recent_s
        """The last waits before reconnecting, in seconds (diagnostics, tests)."""

    # -- values ----------------------------------------------------------------------------

    @property
    def values(self) -> Mapping[str, Value]:
        """The current value of each metric (what the next birth carries)."""
        return dict(self._values)

    def update(self, values: Mapping[str, Value]) -> None:
        """Take new current values; the changed ones go out in the next NDATA. A value
        of the wrong type for its metric is taken as null (said once per metric).
        `ValueError` for a name that is no metric of the table."""
        now_ms = self._wall_ms()
        for name, value in values.items():
            if name not in self._values:
                raise ValueError(f"{name!r} is no metric of this edge node")
            checked = self._checked(name, value)
            old = self._values[name]
            if old == checked and type(old) is type(checked):
                continue
            self._values[name] = checked
            if self.born:
                self._queue(Change(name, checked, now_ms))

    def _checked(self, name: str, value: Value) -> Value:
        try:
            checked = check_value(self.table.by_name[name].datatype, value)
        except ValueError as exc:
            self._say_once(name, f"{exc}; sent as null")
            return None
        if isinstance(checked, str) and len(checked) > MAX_TEXT_CHARS:
            self._say_once(name, f"a text of {len(checked)} characters, cut to {MAX_TEXT_CHARS}")
            return checked[: MAX_TEXT_CHARS - 1] + "…"
        return checked

    def _say_once(self, name: str, what: str) -> None:
        if name not in self._bad_values:
            self._bad_values.add(name)
            _log.error("Sparkplug: metric %s: %s", name, what)

    def _queue(self, change: Change) -> None:
        if len(self._pending) >= self._pending_limit:
            # Far behind the broker: a birth carries every current value at once.
            self.dropped += len(self._pending)
            self._pending.clear()
            self._request_birth()
            return
        self._pending.append(change)
        self._wake.set()

    def rebirth(self) -> None:
        """Publish a new NBIRTH (when the session has one out, or may)."""
        self._request_birth()

    def _request_birth(self) -> None:
        self._birth_wanted = True
        self._wake.set()

    # -- writes ----------------------------------------------------------------------------

    async def writes(self) -> AsyncIterator[Write | Refusal]:
        """NCMD writes to the writable metrics (Rebirth aside), in arrival order; ends
        once the edge is closed."""
        while True:
            if not self._writes.empty():
                yield self._writes.get_nowait()
                continue
            if self._closing.is_set():
                return
            getter = asyncio.ensure_future(self._writes.get())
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
        topic = str(message.topic)
        raw = bytes(message.payload) if isinstance(message.payload, bytes | bytearray) else b""
        if topic == self.topics.ncmd:
            self._on_command(raw, retained=bool(message.retain))
        elif topic == self.state_topic:
            self._on_state(raw)

    def _on_command(self, raw: bytes, *, retained: bool) -> None:
        if retained:
            # It would be carried out again at every connect.
            self._refuse(Refusal("a retained NCMD is refused"))
            return
        for item in parse_command(self.table, raw):
            if isinstance(item, Write) and item.metric is REBIRTH_SPEC:
                if item.value is True:
                    self._request_birth()
                continue
            if isinstance(item, Refusal):
                self._refuse(item)
                if item.metric is None or not item.metric.writable or item.metric is REBIRTH_SPEC:
                    continue
            try:
                self._writes.put_nowait(item)
            except asyncio.QueueFull:
                self._refuse(Refusal("too many writes waiting", item.metric))

    def _refuse(self, refusal: Refusal) -> None:
        self.refused += 1
        # One kind for every refusal: a flood of distinct ones is one line a minute.
        unsaid = self._refusals.occurred("ncmd", time.monotonic())
        if unsaid is not None:
            more = f" ({unsaid} more since the last said)" if unsaid else ""
            _log.warning("Sparkplug: NCMD refused: %s%s", refusal.reason, more)

    def _on_state(self, raw: bytes) -> None:
        verdict = self._host.observe(raw)
        if verdict is HostVerdict.IGNORED:
            self.refused += 1
            return
        self.host_online = verdict is HostVerdict.ONLINE
        if verdict is HostVerdict.ONLINE:
            came_back = (
                self.born
                and self._born_on_ms is not None
                and self._host.last_ms != self._born_on_ms
            )
            if not self.born or came_back:
                self._request_birth()
        elif self.born:
            self._host_left.set()

    def _host_allows_birth(self) -> bool:
        return self.state_topic is None or self._host.online

    # -- lifecycle -------------------------------------------------------------------------

    def stats(self) -> SparkplugStats:
        error = self.last_error
        return SparkplugStats(
            connected=self.connected,
            born=self.born,
            bdseq=self.bdseq,
            seq=self.seq,
            births=self.births,
            published=self.published,
            pending=len(self._pending),
            dropped=self.dropped,
            refused=self.refused,
            reconnects=self.reconnects,
            host_online=self.host_online,
            last_error=None if error is None else str(error),
            broker=self.broker,
            tls_failure=str(error.tls_failure)
            if isinstance(error, SparkplugConnectError) and error.tls_failure is not None
            else None,
        )

    async def _on_enter(self) -> None:
        if self._own_task is not None or self._run_task is not None:
            raise RuntimeError("SparkplugEdge is already running")
        self._own_task = asyncio.create_task(self.run(), name="sparkplug-edge")

    async def _on_exit(self) -> None:
        await self.close()

    async def close(self) -> None:
        """Publish the NDEATH, disconnect cleanly and end `run()`."""
        self._closing.set()
        task = self._run_task
        if task is not None and not task.done():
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
        """Own the session until `close()`; only cancellation ever comes out of it."""
        if self._run_task is not None:
            raise RuntimeError("SparkplugEdge.run() is already running")
        self._run_task = asyncio.current_task()
        self._stopped.clear()
        try:
            await keep_trying(
                self._session,
                backoff=self._backoff,
                closing=self._closing,
                connections=lambda: self.connections,
                expected=SparkplugError,
                failed=self._failed,
                last_error=lambda: self.last_error,
                what="Sparkplug",
                log=_log,
            )
        finally:
            self.connected = False
            self.born = False
            self._run_task = None
            self._stopped.set()

    def _failed(self, error: SparkplugError) -> None:
        self.last_error = error

    async def _session(self) -> None:
        """One session, from CONNECT to its loss, the host's leaving or `close()`."""
        bdseq, self._next_bdseq = self._next_bdseq, next_bdseq(self._next_bdseq)
        will = death(bdseq=bdseq, timestamp_ms=self._wall_ms())
        try:
            client = await transport.connect(
                self._broker,
                self.client_id,
                will=(self.topics.ndeath, will),
                will_retain=False,
                tls_context=self._tls_context,
                keepalive_s=self._keepalive_s,
                timeout_s=self._timeout_s,
                section="sparkplug",
            )
        except MqttTlsError as exc:
            raise SparkplugConnectError(str(exc), exc.failure) from exc
        except MqttLinkError as exc:
            raise SparkplugConnectError(str(exc)) from exc
        self.bdseq = bdseq
        self._host = HostWatch()
        self.host_online = None if self.state_topic is None else False
        self._host_left.clear()
        self._born_on_ms = None
        self._birth_wanted = True
        try:
            try:
                await client.subscribe(self.topics.ncmd, qos=1)
                if self.state_topic is not None:
                    await client.subscribe(self.state_topic, qos=1)
                self.connected = True
                if self.last_error is not None:
                    _log.info("Sparkplug: connected to %s again", self.broker)
                self.connections += 1
                if self.connections > 1:
                    self.reconnects += 1
                if self.state_topic is not None:
                    _log.info("Sparkplug: waiting for %s's STATE online", self.primary_host_id)
                self._wake.set()
                await self._serve(client)
            except asyncio.CancelledError:
                await self._say_dead(client)
                raise
            finally:
                self.connected = False
                self.born = False
                self._pending.clear()
                with contextlib.suppress(transport.MqttError, OSError):
                    await client.__aexit__(None, None, None)
        except (transport.MqttError, OSError) as exc:
            raise SparkplugConnectionLostError(f"session with {self.broker} lost: {exc}") from exc

    async def _serve(self, client: transport.Client) -> None:
        """Writer and reader until one fails (raised), the host leaves or `close()`;
        the last two publish the NDEATH before the disconnect."""
        writer = asyncio.create_task(self._writer(client), name="sparkplug-writer")
        reader = asyncio.create_task(self._reader(client), name="sparkplug-reader")
        closing = asyncio.create_task(self._closing.wait(), name="sparkplug-closing")
        left = asyncio.create_task(self._host_left.wait(), name="sparkplug-host-left")
        tasks = (writer, reader, closing, left)
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_all(tasks)
        for task in (writer, reader):
            if task.done() and not task.cancelled() and (exc := task.exception()) is not None:
                raise exc
        if self._host_left.is_set() and not self._closing.is_set():
            _log.warning(
                "Sparkplug: primary host %s went offline: NDEATH, and connecting again",
                self.primary_host_id,
            )
        await client.publish(
            self.topics.ndeath, self._death(), qos=1, retain=False, timeout=self._close_timeout_s
        )
        self.published += 1

    def _death(self) -> bytes:
        return death(bdseq=self.bdseq or 0, timestamp_ms=self._wall_ms())

    async def _writer(self, client: transport.Client) -> None:
        """The session's births and NDATA, in `seq` order: one task sends both."""
        while True:
            await self._wake.wait()
            self._wake.clear()
            if self._birth_wanted and self._host_allows_birth():
                await self._publish_birth(client)
            while self.born and self._pending:
                batch = self._next_batch()
                self.seq = next_seq(self.seq)
                payload = data(self.table, batch, seq=self.seq, timestamp_ms=self._wall_ms())
                await self._publish(client, self.topics.ndata, payload, qos=0)

    def _next_batch(self) -> list[Change]:
        """The oldest pending changes that fit one NDATA (at least one)."""
        batch: list[Change] = []
        size = 0
        while self._pending and len(batch) < MAX_DATA_METRICS:
            value = self._pending[0].value
            cost = 32 + (len(value.encode("utf-8")) if isinstance(value, str) else 8)
            if batch and size + cost > MAX_DATA_BYTES:
                break
            batch.append(self._pending.popleft())
            size += cost
        return batch

    async def _publish_birth(self, client: transport.Client) -> None:
        self._birth_wanted = False
        # What is pending is in the birth's values; what changes from here on is NDATA,
        # sent by this task after the birth.
        self._pending.clear()
        self.seq = 0
        payload = birth(
            self.table, self._values, bdseq=self.bdseq or 0, timestamp_ms=self._wall_ms()
        )
        self.born = True
        self._born_on_ms = self._host.last_ms
        await self._publish(client, self.topics.nbirth, payload, qos=0)
        self.births += 1

    async def _publish(
        self, client: transport.Client, topic: str, payload: bytes, *, qos: int
    ) -> None:
        await client.publish(topic, payload, qos=qos, retain=False, timeout=self._timeout_s)
        self.published += 1

    async def _reader(self, client: transport.Client) -> None:
        async for message in client.messages:
            try:
                self._on_message(message)
            except Exception:
                # A bug in handling one message must not stop the reader.
                _log.exception("Sparkplug: a message on %s could not be handled", message.topic)
                self.refused += 1
        raise transport.MqttError("message stream ended")

    async def _say_dead(self, client: transport.Client) -> None:
        """Best effort while being cancelled: a clean disconnect sends no will."""
        with contextlib.suppress(transport.MqttError, OSError):
            await client.publish(
                self.topics.ndeath,
                self._death(),
                qos=1,
                retain=False,
                timeout=self._close_timeout_s,
            )
