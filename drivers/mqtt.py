"""`MqttLink`: the gateway's MQTT link to the dashboards (interfaces §6).

All aiomqtt imports of the project live in this module.

One task (`run()`, or the task started by ``async with``) owns the connection. Each attempt
builds a fresh `aiomqtt.Client` (inside the running loop, as aiomqtt v2 requires) with the
last will ``rodfeed/<rig>/status`` = ``offline`` (retained, QoS 1). On every (re)connect it

1. subscribes ``rodfeed/<rig>/cmd/+``,
2. publishes retained ``online`` (retained too, or late subscribers would see the will),
3. re-publishes the latest payload of every retained topic (``state``, ``target``, ...) so a
   broker restarted without persistence gets them back,
4. flushes the events buffered while the broker was away, oldest first,

then runs two tasks until the link breaks: a publisher draining the outbox, and a reader
of ``client.messages`` (which is also what notices a dead link: a client that only
publishes would not see it until its next publish). A broken link is recorded in
`last_error` and retried after an exponential backoff with full jitter (each wait drawn
uniformly from ``[0, min(backoff_max_s, backoff_initial_s · 2ⁿ)]``); n resets once a
connection got through its connect sequence.

Publishing (`publish_retained`, `publish`, `publish_event`, `answer`) never blocks and
never raises because the broker is away: it only puts a message into the outbox, the one
bounded queue the publisher task consumes, sequentially (many concurrent QoS 1 publishes
time out in aiomqtt). The outbox holds

* one slot per retained topic: the latest payload wins, older unsent ones are superseded;
* events, bounded by ``event_buffer``: kept while the broker is away, the oldest dropped
  (and counted in `events_dropped`) when full, delivered at QoS 1 in order;
* other messages (telemetry, command results), bounded by ``queue_size``: telemetry is
  dropped while offline (counted in `dropped`), results are kept for the next connection.

Commands come out of ``async for command in link.commands()`` as validated `Command`
values. A payload that breaks §6 (not JSON, not an object, no usable ``id``, an unknown
command or field, a wrong type, a motion command that is not allowed) is answered at once
on ``cmd/<name>/result`` with ``{"id": <id or null>, "ok": false, "error": "..."}`` and
never reaches the gateway.

`close()` (or leaving the context) publishes retained ``offline`` before the clean
disconnect, because the broker sends no will on a clean disconnect. Cancelling `run()`
does the same on a best-effort basis, then re-raises the cancellation.

MQTT trouble is state here, never an exception out of `run()`, and this module knows
nothing of the CAN side: a broker going away can never tear anything else down.

Error tree (what `last_error` holds; all derive from `MqttLinkError`)::

    MqttLinkError
    ├── MqttConnectError             could not connect: refused, unreachable, TLS failed,
    │                                CONNACK refused (bad credentials, not authorised)
    └── MqttConnectionLostError      the link broke after connecting: the broker went
                                     away, a publish or subscribe was not acknowledged

aiomqtt's `MqttError` and `OSError` are translated into these at this edge with
``raise ... from``. Bad arguments (a topic suffix with wildcards, a payload that is not
JSON-serialisable, ``answer(ok=False)`` without an error) are plain `ValueError`.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import random
import ssl
import uuid
from collections import deque
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Annotated, Any, Literal, Self

import aiomqtt
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from config.schema import MqttConfig

_log = logging.getLogger(__name__)

__all__ = [
    "COMMAND_NAMES",
    "MOTION_COMMANDS",
    "Command",
    "MqttConnectError",
    "MqttConnectionLostError",
    "MqttLink",
    "MqttLinkError",
    "MqttLinkStats",
    "backoff_delay_s",
    "parse_command",
]

Payload = str | bytes | Mapping[str, Any]
CommandId = str | int | float

STATUS_ONLINE = "online"
STATUS_OFFLINE = "offline"
MOTION_COMMANDS = frozenset({"feed", "unload"})
COMMAND_NAMES = frozenset({"feed", "unload", "abort", "teach", "zero", "reload"})
# A dashboard has no business sending more; refusing early keeps a bad client from making
# us parse megabytes.
MAX_COMMAND_BYTES = 64 * 1024
MAX_ID_CHARS = 128


# -- errors ------------------------------------------------------------------------------


class MqttLinkError(Exception):
    """Root of the MQTT link's errors."""


class MqttConnectError(MqttLinkError):
    """Connecting to the broker failed."""


class MqttConnectionLostError(MqttLinkError):
    """An established connection broke."""


# -- commands ----------------------------------------------------------------------------


class _Fields(BaseModel):
    # strict: "3" is not a rod number and true is not 1; extra="forbid": a misspelt field
    # must not be silently ignored on a command that moves a robot.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class _MotionFields(_Fields):
    rod: Annotated[int, Field(ge=0)] | None = None


class _NoFields(_Fields):
    pass


class _TeachFields(_Fields):
    label: Annotated[str, Field(max_length=64)] | None = None
    refit: bool | None = None


class _ZeroFields(_Fields):
    sensor: Literal["lift", "translation", "angle"]
    value: Annotated[float, Field(allow_inf_nan=False)]


_FIELDS: dict[str, type[_Fields]] = {
    "feed": _MotionFields,
    "unload": _MotionFields,
    "abort": _NoFields,
    "teach": _TeachFields,
    "zero": _ZeroFields,
    "reload": _NoFields,
}


@dataclass(frozen=True)
class Command:
    """A validated command. `payload` holds every field of the command (not `id`), optional
    ones as None when the request left them out:

    * feed, unload: ``rod`` (int ≥ 0 or None)
    * abort, reload: nothing
    * teach: ``label`` (str ≤ 64 chars or None), ``refit`` (bool or None)
    * zero: ``sensor`` ("lift" | "translation" | "angle"), ``value`` (finite float)
    """

    name: str
    id: CommandId
    payload: dict[str, Any]


@dataclass(frozen=True)
class _Refusal:
    """A command payload that breaks §6; answered on `cmd/<name>/result`, nothing else."""

    name: str
    id: CommandId | None
    error: str


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not JSON")


def _describe(error: ValidationError) -> str:
    parts = []
    for item in error.errors():
        where = ".".join(str(part) for part in item["loc"])
        if item["type"] == "extra_forbidden":
            parts.append(f"unknown field {where!r}")
        elif item["type"] == "missing":
            parts.append(f"missing field {where!r}")
        else:
            parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


def parse_command(
    name: str,
    raw: bytes,
    *,
    allow_motion: bool,
    has_credentials: bool,
    retained: bool = False,
) -> Command | _Refusal:
    """Validate one message on ``cmd/<name>``: a `Command`, or the refusal to answer."""
    if len(raw) > MAX_COMMAND_BYTES:
        return _Refusal(name, None, f"payload larger than {MAX_COMMAND_BYTES} bytes")
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        return _Refusal(name, None, f"payload is not JSON: {exc}")
    if not isinstance(data, dict):
        return _Refusal(name, None, f"payload must be a JSON object, got {type(data).__name__}")
    if "id" not in data:
        return _Refusal(name, None, "missing field 'id'")
    command_id = data.pop("id")
    # bool is an int to Python but not an id to anyone; a huge int is fine (no float()).
    valid_id = (
        (isinstance(command_id, str) and len(command_id) <= MAX_ID_CHARS)
        or (isinstance(command_id, int) and not isinstance(command_id, bool))
        or (isinstance(command_id, float) and math.isfinite(command_id))
    )
    if not valid_id:
        return _Refusal(
            name, None, f"id must be a string of at most {MAX_ID_CHARS} chars or a number"
        )
    if name not in COMMAND_NAMES:
        known = ", ".join(sorted(COMMAND_NAMES))
        return _Refusal(name, command_id, f"unknown command {name!r}; expected one of {known}")
    if retained:
        # A retained command would be re-delivered, and re-executed, on every reconnect.
        return _Refusal(name, command_id, "retained commands are refused; publish with retain=0")
    if name in MOTION_COMMANDS:
        if not allow_motion:
            return _Refusal(
                name,
                command_id,
                f"motion command {name!r} refused: disabled (mqtt.allow_motion_commands)",
            )
        if not has_credentials:
            return _Refusal(
                name,
                command_id,
                f"motion command {name!r} refused over a connection without credentials "
                "(mqtt.username is empty)",
            )
    try:
        fields = _FIELDS[name].model_validate(data)
    except ValidationError as exc:
        return _Refusal(name, command_id, _describe(exc))
    return Command(name, command_id, fields.model_dump())


# -- backoff -----------------------------------------------------------------------------


def backoff_delay_s(attempt: int, initial_s: float, max_s: float, rng: random.Random) -> float:
    """Full jitter: uniform in [0, min(max_s, initial_s · 2^attempt)]; attempt counts from 0.

    Full rather than partial jitter so a fleet of rigs behind one broker that restarts does
    not come back in lock step."""
    cap = min(max_s, initial_s * 2.0 ** min(attempt, 60))
    return cap * rng.random()


# -- the outbox --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Message:
    kind: Literal["retained", "event", "other"]
    suffix: str
    payload: bytes
    qos: int
    retain: bool


class _Outbox:
    """The one bounded queue between the publishing API and the publisher task."""

    def __init__(self, queue_size: int, event_buffer: int) -> None:
        self.retained: dict[str, bytes] = {}
        self._dirty: dict[str, None] = {}  # an ordered set of retained suffixes to send
        self._events: deque[_Message] = deque()
        self._other: deque[_Message] = deque()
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

    def put_event(self, message: _Message) -> None:
        if len(self._events) >= self._event_buffer:
            self._events.popleft()
            self.events_dropped += 1
        self._events.append(message)
        self._ready.set()

    def put_other(self, message: _Message) -> None:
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

    def take(self) -> _Message | None:
        """Retained state first (dashboards want the present), then events, then the rest."""
        if self._dirty:
            suffix = next(iter(self._dirty))
            del self._dirty[suffix]
            return _Message("retained", suffix, self.retained[suffix], 1, True)
        if self._events:
            return self._events.popleft()
        if self._other:
            return self._other.popleft()
        self._ready.clear()
        return None

    async def get(self) -> _Message:
        while (message := self.take()) is None:
            await self._ready.wait()
        return message

    def put_back(self, message: _Message) -> None:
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


# -- the link ----------------------------------------------------------------------------


@dataclass(frozen=True)
class MqttLinkStats:
    """The link's state at one moment, for the gateway's `state` topic and diagnostics."""

    connected: bool
    published: int
    events_dropped: int
    dropped: int
    reconnects: int
    pending: int
    last_error: str | None


def _encode(payload: Payload) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, str):
        return payload.encode("utf-8")
    try:
        return json.dumps(payload, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"payload is not JSON-serialisable: {exc}") from exc


class MqttLink:
    """The MQTT link; an async context manager, or `run()` in the caller's TaskGroup."""

    def __init__(
        self,
        config: MqttConfig,
        rig_id: str,
        *,
        queue_size: int = 256,
        event_buffer: int = 1000,
        command_queue_size: int = 32,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 30.0,
        client_id: str | None = None,
        rng: random.Random | None = None,
        tls_context: ssl.SSLContext | None = None,
        keepalive_s: int = 15,
        timeout_s: float = 5.0,
        close_timeout_s: float = 2.0,
    ) -> None:
        if not rig_id or any(c in rig_id for c in "/+#"):
            raise ValueError(f"rig_id {rig_id!r} must be a non-empty topic level")
        if queue_size < 1 or event_buffer < 1 or command_queue_size < 1:
            raise ValueError("queue_size, event_buffer and command_queue_size must be ≥ 1")
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ValueError("need 0 < backoff_initial_s <= backoff_max_s")
        self._config = config
        self.base_topic = f"rodfeed/{rig_id}"
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        # Stable across reconnects, so the broker replaces a half-open old session of ours.
        self.client_id = client_id or f"rodfeed-{rig_id}-{uuid.uuid4().hex[:8]}"
        self._rng = rng if rng is not None else random.Random()
        self._keepalive_s = keepalive_s
        self._timeout_s = timeout_s
        self._close_timeout_s = close_timeout_s
        self._tls_context = tls_context
        self.has_credentials = bool(config.username)
        self._outbox = _Outbox(queue_size, event_buffer)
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
        self.recent_backoffs_s: deque[float] = deque(maxlen=32)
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
        )

    # -- publishing API (never blocks, never raises for the broker's sake) ---------------

    def _check_suffix(self, suffix: str) -> None:
        if not suffix or any(c in suffix for c in "+#") or suffix.startswith("/"):
            raise ValueError(f"bad topic suffix {suffix!r}")
        if suffix in {"status", "cmd"} or suffix.startswith("cmd/"):
            raise ValueError(f"topic suffix {suffix!r} is reserved for the link itself")

    def publish_retained(self, suffix: str, payload_json: Payload) -> None:
        """Set the retained payload of ``<base>/<suffix>``; kept and re-sent on reconnect."""
        self._check_suffix(suffix)
        self._outbox.put_retained(suffix, _encode(payload_json))

    def publish(self, suffix: str, payload: Payload, qos: int = 0) -> None:
        """Non-retained publish; dropped (and counted) while the broker is away."""
        self._check_suffix(suffix)
        if qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, got {qos}")
        data = _encode(payload)
        if not self.connected:
            self._outbox.dropped += 1
            return
        self._outbox.put_other(_Message("other", suffix, data, qos, False))

    def publish_event(self, payload: Payload) -> None:
        """An event on ``<base>/events`` at QoS 1; buffered while the broker is away."""
        self._outbox.put_event(_Message("event", "events", _encode(payload), 1, False))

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
        self._outbox.put_other(_Message("other", f"cmd/{name}/result", _encode(body), 1, False))

    # -- commands ------------------------------------------------------------------------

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

    def _on_message(self, message: aiomqtt.Message) -> None:
        topic = str(message.topic)
        name = topic.removeprefix(f"{self.base_topic}/cmd/")
        raw = bytes(message.payload) if isinstance(message.payload, bytes | bytearray) else b""
        parsed = parse_command(
            name,
            raw,
            allow_motion=self._config.allow_motion_commands,
            has_credentials=self.has_credentials,
            retained=bool(message.retain),
        )
        if isinstance(parsed, _Refusal):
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

    async def __aenter__(self) -> Self:
        if self._own_task is not None or self._run_task is not None:
            raise RuntimeError("MqttLink is already running")
        self._own_task = asyncio.create_task(self.run(), name="mqtt-link")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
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
        if not task.done():
            task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait((task,))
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
        attempt = 0
        try:
            while not self._closing.is_set():
                try:
                    if await self._session():
                        attempt = 0
                except MqttLinkError as exc:
                    self.last_error = exc
                except Exception as exc:
                    # A bug here must not take the gateway (and its CAN side) down with it:
                    # log it loudly, record it, and keep trying like for any MQTT failure.
                    _log.exception("MQTT link session failed unexpectedly")
                    self.last_error = MqttLinkError(f"internal error: {exc!r}")
                    self.last_error.__cause__ = exc
                if self._closing.is_set():
                    break
                delay = backoff_delay_s(
                    attempt, self._backoff_initial_s, self._backoff_max_s, self._rng
                )
                attempt += 1
                self.recent_backoffs_s.append(delay)
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(delay):
                        await self._closing.wait()
        finally:
            self.connected = False
            self._run_task = None
            self._stopped.set()

    def _client(self) -> aiomqtt.Client:
        status = f"{self.base_topic}/status"
        tls = None
        if self._config.tls:
            tls = self._tls_context if self._tls_context is not None else _default_tls()
        return aiomqtt.Client(
            self._config.host,
            self._config.port,
            username=self._config.username or None,
            password=(self._config.password or None) if self._config.username else None,
            identifier=self.client_id,
            will=aiomqtt.Will(status, STATUS_OFFLINE, qos=1, retain=True),
            clean_session=True,
            keepalive=self._keepalive_s,
            timeout=self._timeout_s,
            tls_context=tls,
        )

    async def _session(self) -> bool:
        """One connection, from connect to loss or close. True if it got fully connected.

        Raises `MqttConnectError` / `MqttConnectionLostError` for the caller to record."""
        client = self._client()  # fresh per attempt: aiomqtt's state is per connection
        established = False
        try:
            try:
                await client.__aenter__()
            except (aiomqtt.MqttError, OSError) as exc:
                raise MqttConnectError(f"cannot connect to {self._where()}: {exc}") from exc
            try:
                await client.subscribe(f"{self.base_topic}/cmd/+", qos=1)
                await self._send(client, "status", STATUS_ONLINE.encode(), retain=True)
                self._outbox.mark_all_retained()
                established = True
                self.connected = True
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
                with contextlib.suppress(aiomqtt.MqttError, OSError):
                    await client.__aexit__(None, None, None)
        except (aiomqtt.MqttError, OSError) as exc:
            raise MqttConnectionLostError(f"connection to {self._where()} lost: {exc}") from exc
        return established

    async def _serve(self, client: aiomqtt.Client) -> None:
        """Publisher and reader until one fails (raised) or `close()` (clean offline)."""
        publisher = asyncio.create_task(self._publisher(client), name="mqtt-publisher")
        reader = asyncio.create_task(self._reader(client), name="mqtt-reader")
        closing = asyncio.create_task(self._closing.wait(), name="mqtt-closing")
        tasks = (publisher, reader, closing)
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        for task in (publisher, reader):
            if task.done() and not task.cancelled() and (exc := task.exception()) is not None:
                raise exc
        # Closing: give what is queued (events of a last feed, say) a short chance first.
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(self._close_timeout_s):
                while (message := self._outbox.take()) is not None:
                    await self._publish_message(client, message)
        await self._send(client, "status", STATUS_OFFLINE.encode(), retain=True)

    async def _publisher(self, client: aiomqtt.Client) -> None:
        while True:
            message = await self._outbox.get()
            await self._publish_message(client, message)

    async def _publish_message(self, client: aiomqtt.Client, message: _Message) -> None:
        try:
            await self._send(
                client, message.suffix, message.payload, qos=message.qos, retain=message.retain
            )
        except BaseException:
            self._outbox.put_back(message)
            raise

    async def _send(
        self,
        client: aiomqtt.Client,
        suffix: str,
        payload: bytes,
        *,
        qos: int = 1,
        retain: bool = False,
        timeout_s: float | None = None,
    ) -> None:
        await client.publish(
            f"{self.base_topic}/{suffix}",
            payload,
            qos=qos,
            retain=retain,
            timeout=timeout_s if timeout_s is not None else self._timeout_s,
        )
        self.published += 1

    async def _reader(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            self._on_message(message)
        raise aiomqtt.MqttError("message stream ended")

    async def _say_offline(self, client: aiomqtt.Client) -> None:
        """Best effort while being cancelled: a clean disconnect sends no will."""
        with contextlib.suppress(aiomqtt.MqttError, OSError):
            await self._send(
                client,
                "status",
                STATUS_OFFLINE.encode(),
                retain=True,
                timeout_s=self._close_timeout_s,
            )

    def _where(self) -> str:
        return f"mqtt://{self._config.host}:{self._config.port}"


@functools.cache
def _default_tls() -> ssl.SSLContext:
    # Loading the system CA store reads files; once per process is enough.
    return ssl.create_default_context()
