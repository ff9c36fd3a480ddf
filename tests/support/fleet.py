"""A fleet of rigs on one broker, for tests/system/test_fleet.py and
benchmarks/bench_fleet.py: light publishers that replay a real gateway's recorded stream
(tests/support/fleet_stream.py) as N rigs, and what reads the dashboard's side.

**The publishers.** `Fleet` connects one paho client per rig (each rig its own
connection, client id and will: ``rodfeed/<rig>/status`` = ``offline``, retained, as
the gateway's `MqttLink` sets it), all driven by the event loop of the caller (no thread
per client: paho's socket callbacks register each socket's reader and writer with the
loop, as aiomqtt does). `Fleet.play(seconds)` replays the recording on every rig in
turn, from one task that sleeps until the next message is due: each rig starts at its
own offset in the recording (spread over its length, so the rigs do not publish in
step), loops it, and publishes each message with its recorded topic, QoS and retain
flag. What changes from the recording is what a gateway would change:

* ``time`` (state, sensors, events, target) is the moment of publishing, ISO 8601 UTC to
  the millisecond as the gateway writes it; per rig and topic it grows strictly (a state
  due in the same millisecond as the one before gets the next millisecond), so it is
  also the message's **marker**: the dashboard's `state` section carries the state's
  ``time`` and each sensor's ``time`` of the message that brought it, and what the page
  was sent can be matched to what was published;
* ``seq`` of the events grows by one per event and rig over the loops, as a gateway's.

Each rig keeps what it published (`RigRecord`): every state's and sensors' marker with
its wall time, and each change of its state. A publish costs paho ~20 µs; 200 rigs (~2 900
messages/s) and four pages read here take about a third of a core.

**The dashboard's side.** `Watch` reads one ``/events?rig=`` stream (the page's own
server-sent events) and writes down what came when: the list of rigs, the rig's `state`
and `sensors` sections. `latest_states` opens a stream for each rig in turn (within the
dashboard's per-address limit) and reads the state it shows first. `cpu_seconds` is a
process's user + system time from ``/proc/<pid>/stat``.

`Judged` compares what was published with what was seen: page delay (published `time`
→ the stream's chunk that carried it, both wall clock on one host), and for each
published marker whether the page saw it. The dashboard coalesces a stream's changes
(`gateway.dashboard.server.COALESCE_S`): each send carries the newest of each section,
so a marker followed by a newer one of the same rig within that time may never be sent;
that is `coalesced`, by design. A marker that was never sent although nothing newer came
within that time is `missed`: a dropped update.
"""

from __future__ import annotations

import array
import asyncio
import contextlib
import datetime as dt
import fcntl
import heapq
import itertools
import json
import os
import re
import statistics
import termios
import time
from collections.abc import AsyncIterator, Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import aiohttp
import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from tests.support.fleet_stream import Recorded, load

MARKED = ("state", "sensors")
_TIME = re.compile(rb'"time": "[^"]*"')
_SEQ = re.compile(rb'"seq": -?\d+')


# -- the stream as templates -------------------------------------------------------------


@dataclass(frozen=True)
class Template:
    """One recorded message, cut where a replay writes its own `time` and `seq`."""

    at_s: float
    topic: str
    retain: bool
    qos: int
    parts: tuple[bytes, ...]  # text between the holes
    holes: tuple[str, ...]  # "time" or "seq", one between each two parts

    @classmethod
    def of(cls, message: Recorded) -> Template:
        payload = message.payload
        cuts: list[tuple[int, int, str]] = []
        if message.topic != "status":
            found = _TIME.search(payload)
            if found is not None:
                cuts.append((found.start(), found.end(), "time"))
        if message.topic == "events":
            found = _SEQ.search(payload)
            if found is not None:
                cuts.append((found.start(), found.end(), "seq"))
        cuts.sort()
        parts, holes, at = [], [], 0
        for start, end, hole in cuts:
            parts.append(payload[at:start])
            holes.append(hole)
            at = end
        parts.append(payload[at:])
        return cls(
            message.at_s, message.topic, message.retain, message.qos, tuple(parts), tuple(holes)
        )

    def render(self, time_text: str, seq: int) -> bytes:
        fill = {"time": f'"time": "{time_text}"'.encode(), "seq": f'"seq": {seq}'.encode()}
        out = [self.parts[0]]
        for hole, part in zip(self.holes, self.parts[1:], strict=True):
            out += (fill[hole], part)
        return b"".join(out)


def templates(stream: Sequence[Recorded]) -> tuple[tuple[Template, ...], float]:
    """The replayed messages (a rig's status is the fleet's own: online at its start, the
    will at its end) and the loop's length: the recording's, plus one sensor period."""
    replayed = tuple(Template.of(m) for m in stream if m.topic != "status")
    sensors = [m.at_s for m in stream if m.topic == "sensors"]
    period_s = statistics.median(b - a for a, b in itertools.pairwise(sensors))
    return replayed, stream[-1].at_s + period_s


def iso(wall_s: float) -> str:
    """A wall time as the gateway writes one (`Publisher.now_text`)."""
    return dt.datetime.fromtimestamp(wall_s, dt.UTC).isoformat(timespec="milliseconds")


def wall_of(text: str) -> float:
    return dt.datetime.fromisoformat(text).timestamp()


# -- the light publishers ----------------------------------------------------------------


@dataclass
class RigRecord:
    """What one rig published: each marked topic's markers, with their wall times."""

    name: str
    markers: dict[str, list[tuple[str, float]]] = field(
        default_factory=lambda: {topic: [] for topic in MARKED}
    )
    last_state: str | None = None  # the `state` field of its newest state
    # Each change of that field: (marker, the new state), what the list of rigs shows.
    changes: list[tuple[str, str]] = field(default_factory=list)
    events: int = 0
    messages: int = 0

    def section(self, name: str) -> list[tuple[str, float]]:
        """The markers a page's section can show: its topic's, and for `sensors` the
        states' too (a state brings the sensors' values, with its own time)."""
        if name == "sensors":
            return sorted(self.markers["sensors"] + self.markers["state"], key=lambda m: m[1])
        return list(self.markers[name])


def _read_all(client: paho.Client, sock: Any) -> None:
    """Every packet the socket holds now: paho reads one per call, and a subscriber that
    takes one per turn of the loop falls behind publishers that write many."""
    for _ in range(1000):
        client.loop_read()
        waiting = array.array("i", [0])
        try:
            fcntl.ioctl(sock.fileno(), termios.FIONREAD, waiting)
        except (OSError, ValueError):
            return
        if waiting[0] <= 0:
            return


class _LoopClient:
    """A paho client whose socket the caller's event loop watches (no thread)."""

    def __init__(self, client_id: str, loop: asyncio.AbstractEventLoop) -> None:
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=client_id)
        self.connected = asyncio.Event()
        self.refused: str | None = None
        self._loop = loop
        c = self.client

        def opened(client: paho.Client, _u: Any, sock: Any) -> None:
            loop.add_reader(sock, lambda: _read_all(client, sock))

        def closed(_c: paho.Client, _u: Any, sock: Any) -> None:
            loop.remove_reader(sock)

        def writing(client: paho.Client, _u: Any, sock: Any) -> None:
            loop.add_writer(sock, client.loop_write)

        def written(_c: paho.Client, _u: Any, sock: Any) -> None:
            loop.remove_writer(sock)

        c.on_socket_open, c.on_socket_close = opened, closed
        c.on_socket_register_write, c.on_socket_unregister_write = writing, written
        c.on_connect = self._on_connect

    def _on_connect(self, _c: Any, _u: Any, _flags: Any, reason: Any, _p: Any = None) -> None:
        if reason.is_failure:
            self.refused = str(reason)
        self.connected.set()

    def connect(self, host: str, port: int) -> None:
        # A TCP connect on loopback: quick; CONNECT and CONNACK then go through the loop.
        self.client.connect(host, port, keepalive=60)

    def publish(self, topic: str, payload: bytes, qos: int, retain: bool) -> None:
        self.client.publish(topic, payload, qos=qos, retain=retain)

    def pending(self) -> bool:
        return self.client.want_write()

    def close(self) -> None:
        self.client.disconnect()
        # What disconnect queued goes out now: the loop may not run again for this socket.
        while self.client.want_write() and self.client.loop_write() == paho.MQTT_ERR_SUCCESS:
            pass
        sock = self.client.socket()
        if sock is not None:
            with contextlib.suppress(ValueError, OSError):
                self._loop.remove_reader(sock)
                self._loop.remove_writer(sock)


class Fleet:
    """N rigs replaying `stream` against one broker (see the module)."""

    def __init__(
        self,
        host: str,
        port: int,
        rigs: int,
        stream: Sequence[Recorded] | None = None,
        *,
        prefix: str = "fleet",
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.host, self.port = host, port
        self.names = tuple(f"{prefix}-{i:03d}" for i in range(rigs))
        self.templates, self.loop_s = templates(stream if stream is not None else load())
        self.records = {name: RigRecord(name) for name in self.names}
        self._wall = wall
        self._clients: dict[str, _LoopClient] = {}
        self._seq = dict.fromkeys(self.names, 0)
        self._last_marker: dict[tuple[str, str], float] = {}
        self.published = 0
        self.connected_s: float | None = None  # how long connecting every rig took
        self.listeners: list[Callable[[str, Template], None]] = []
        """Told of each replayed message (rig, its template) once it is published: the
        rigs' Sparkplug edge nodes (tests/support/fleet_sparkplug.py)."""

    async def __aenter__(self) -> Fleet:
        loop = asyncio.get_running_loop()
        start = time.monotonic()
        for name in self.names:
            client = _LoopClient(f"rodfeed-fleet-{name}", loop)
            client.client.will_set(f"rodfeed/{name}/status", "offline", qos=1, retain=True)
            client.connect(self.host, self.port)
            self._clients[name] = client
        async with asyncio.timeout(30):
            for name, client in self._clients.items():
                await client.connected.wait()
                if client.refused is not None:
                    raise ConnectionError(f"{name}: the broker refused it: {client.refused}")
        self.connected_s = time.monotonic() - start
        for name, client in self._clients.items():
            client.publish(f"rodfeed/{name}/status", b"online", 1, True)
        # The retained state a dashboard started later finds: the first of the recording.
        first = next(t for t in self.templates if t.topic == "state")
        for name in self.names:
            self._send(name, first)
        await self.drain()
        self._keepalive = asyncio.create_task(self._misc(), name="fleet-keepalive")
        return self

    async def __aexit__(self, *_: object) -> None:
        self._keepalive.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._keepalive
        # A clean stop, as the gateway's: `offline` retained, then disconnect.
        for name, client in self._clients.items():
            client.publish(f"rodfeed/{name}/status", b"offline", 1, True)
        with contextlib.suppress(TimeoutError):
            await self.drain(10.0)
        for client in self._clients.values():
            client.close()

    async def _misc(self) -> None:
        while True:
            await asyncio.sleep(5.0)
            for client in self._clients.values():
                client.client.loop_misc()

    async def drain(self, timeout_s: float = 30.0) -> None:
        """Until every client has written what it queued."""
        async with asyncio.timeout(timeout_s):
            while any(c.pending() for c in self._clients.values()):
                await asyncio.sleep(0.01)

    def _marker(self, name: str, topic: str, now_s: float) -> float:
        """The publish time as a marker: strictly growing per rig and topic, in ms."""
        ms = round(now_s * 1000)
        key = (name, topic)
        ms = max(ms, int(self._last_marker.get(key, -1)) + 1)
        self._last_marker[key] = ms
        return ms / 1000

    def _send(self, name: str, template: Template) -> None:
        record = self.records[name]
        now = self._wall()
        marker_s = self._marker(name, template.topic, now)
        text = iso(marker_s)
        seq = 0
        if template.topic == "events":
            self._seq[name] += 1
            seq = self._seq[name]
            record.events += 1
        payload = template.render(text, seq)
        if template.topic in MARKED:
            record.markers[template.topic].append((text, now))
        if template.topic == "state":
            name_now = _state_name(payload)
            if name_now != record.last_state and name_now is not None:
                record.changes.append((text, name_now))
            record.last_state = name_now
        topic = f"rodfeed/{name}/{template.topic}"
        self._clients[name].publish(topic, payload, template.qos, template.retain)
        record.messages += 1
        self.published += 1
        for listener in self.listeners:
            listener(name, template)

    async def play(self, seconds: float) -> None:
        """Replay the recording on every rig for `seconds` (see the module)."""
        start = time.monotonic()
        end = start + seconds
        count = len(self.names)
        due: list[tuple[float, int, int]] = []  # (when, rig's number, its next message)
        for i in range(count):
            offset = self.loop_s * i / count
            first = next((k for k, t in enumerate(self.templates) if t.at_s >= offset), 0)
            at = start + self.templates[first].at_s - offset
            due.append((at, i, first))
        heapq.heapify(due)
        n = len(self.templates)
        while due:
            at, i, k = due[0]
            if at >= end:
                break
            now = time.monotonic()
            if at > now:
                await asyncio.sleep(at - now)
                continue
            heapq.heappop(due)
            self._send(self.names[i], self.templates[k])
            nxt = k + 1
            step = self.templates[nxt].at_s - self.templates[k].at_s if nxt < n else 0.0
            if nxt >= n:
                nxt = 0
                step = self.loop_s - self.templates[k].at_s + self.templates[0].at_s
            heapq.heappush(due, (at + step, i, nxt))
        await self.drain()


def _state_name(payload: bytes) -> str | None:
    found = re.search(rb'"state": "([^"]*)"', payload)
    return None if found is None else found.group(1).decode()


# -- what the page is sent ---------------------------------------------------------------


@dataclass
class Seen:
    """What one stream brought: sections with the wall time their chunk came; the list
    of rigs as the page merges it (`listed`), and each entry sent with its time."""

    listed: dict[str, dict[str, Any]] = field(default_factory=dict)
    entries: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    markers: dict[str, list[tuple[str, float]]] = field(
        default_factory=lambda: {topic: [] for topic in MARKED}
    )
    sections: dict[str, Any] = field(default_factory=dict)
    chunks: int = 0


async def _events(response: aiohttp.ClientResponse) -> AsyncIterator[tuple[str, bytes]]:
    """The (event, data) pairs of a server-sent event stream, each as it came."""
    buffer = b""
    async for chunk in response.content.iter_any():
        buffer += chunk
        while b"\n\n" in buffer:
            block, buffer = buffer.split(b"\n\n", 1)
            name, data = "message", b""
            for line in block.split(b"\n"):
                if line.startswith(b"event: "):
                    name = line[7:].decode()
                elif line.startswith(b"data: "):
                    data = line[6:]
            if data:
                yield name, data


class Watch:
    """One browser's stream of the dashboard for `rig`, read in a task of its own."""

    def __init__(
        self, session: aiohttp.ClientSession, url: str, rig: str, *, rigs: bool = False
    ) -> None:
        self.session, self.url, self.rig = session, url, rig
        self.seen = Seen()
        self._list = rigs  # whether to read the list of rigs (40 kB a send for 200)
        self.opened = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Watch:
        self._task = asyncio.create_task(self._read(), name=f"watch-{self.rig}")
        return self

    async def __aexit__(self, *_: object) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    async def _read(self) -> None:
        async with self.session.get(f"{self.url}events", params={"rig": self.rig}) as response:
            response.raise_for_status()
            self.opened.set()
            async for name, data in _events(response):
                now = time.time()
                self.seen.chunks += 1
                if name in ("rigs", "rig-updates"):
                    if self._list:
                        self._merge(name == "rigs", json.loads(data), now)
                    continue
                body = json.loads(data)
                self.seen.sections[name] = body
                if name == "state" and isinstance(body, dict) and body.get("time"):
                    self._mark("state", body["time"], now)
                elif name == "sensors" and isinstance(body, list):
                    times = {s.get("time") for s in body if s.get("time")}
                    for marker in sorted(times):
                        self._mark("sensors", marker, now)

    def _mark(self, topic: str, marker: str, now: float) -> None:
        seen = self.seen.markers[topic]
        if not seen or seen[-1][0] != marker:
            seen.append((marker, now))

    def _merge(self, whole: bool, entries: list[dict[str, Any]], now: float) -> None:
        if whole:
            self.seen.listed = {}
        for entry in entries:
            self.seen.listed[entry["rig"]] = entry
            self.seen.entries.append((now, entry))

    def listed(self) -> list[dict[str, Any]]:
        return [self.seen.listed[name] for name in sorted(self.seen.listed)]

    async def wait(self, predicate: Callable[[Seen], bool], timeout_s: float, what: str) -> float:
        """Wait until `predicate` holds for what was seen; the wall time it first held."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self.seen):
            if self._task is not None and self._task.done():
                self._task.result()
                raise AssertionError(f"the stream of {self.rig} ended waiting for {what}")
            if time.monotonic() > deadline:
                raise AssertionError(f"not within {timeout_s} s: {what}")
            await asyncio.sleep(0.01)
        return time.time()


async def shown_state(session: aiohttp.ClientSession, url: str, rig: str) -> dict[str, Any]:
    """The `state` section a page opened now on `rig` is sent first (a 429 or 503 waited
    out: a page closed just before holds its place up to `GONE_CHECK_S`)."""
    while True:
        async with session.get(f"{url}events", params={"rig": rig}) as response:
            if response.status in (429, 503):  # per address, in all: wait for a place
                await asyncio.sleep(0.2)
                continue
            response.raise_for_status()
            try:
                async for name, data in _events(response):
                    if name == "state":
                        return dict(json.loads(data) or {})
            finally:
                response.close()  # as a closed tab: the connection goes, not to a pool
        raise AssertionError(f"the stream of {rig} ended before its state")


# The dashboard's [dashboard] settings of the fleet's runs: room for `latest_states` to
# open a page per rig, many at a time, from one address (a closed page holds its place up
# to a second); four pages follow rigs during the replay.
DASHBOARD = "max_streams_per_address = 64"
AT_ONCE = 24


async def latest_states(
    session: aiohttp.ClientSession, url: str, rigs: Iterable[str], at_once: int = AT_ONCE
) -> dict[str, dict[str, Any]]:
    """Each rig's `state` section as a page opened now shows it (`at_once` streams open
    at a time: within the dashboard's per-address limit, `DASHBOARD`)."""
    names = list(rigs)
    out: dict[str, dict[str, Any]] = {}
    places = asyncio.Semaphore(at_once)

    async def one(rig: str) -> None:
        async with places:
            out[rig] = await shown_state(session, url, rig)

    async with asyncio.timeout(120):
        await asyncio.gather(*(one(rig) for rig in names))
    return out


# -- judging -----------------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    """A process's user + system CPU time so far (``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    # After the name: state is field 3, utime 14 and stime 15 (man 5 proc).
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Judged:
    """What a stream saw of one marked topic of one rig, against what was published."""

    delays_s: tuple[float, ...]  # for each marker seen: seen - published (wall)
    published: int
    seen: int
    coalesced: int  # never sent, a newer one followed within the coalescing time
    missed: int  # never sent, nothing newer within it: dropped

    @classmethod
    def of(
        cls,
        published: Sequence[tuple[str, float]],
        seen: Sequence[tuple[str, float]],
        coalesce_s: float,
        since_s: float = 0.0,
    ) -> Judged:
        """`published` (marker, wall) against `seen` (marker, wall); markers published
        before `since_s` (the stream was opened) are not counted."""
        sent = dict(seen)
        ours = [(m, at) for m, at in published if at >= since_s]
        delays = tuple(sent[m] - wall_of(m) for m, _ in ours if m in sent)
        coalesced = missed = 0
        for (marker, _), following in zip(ours, [*ours[1:], None], strict=True):
            if marker in sent:
                continue
            if following is not None and wall_of(following[0]) - wall_of(marker) <= coalesce_s:
                coalesced += 1
            else:
                missed += 1
        return cls(delays, len(ours), len(ours) - coalesced - missed, coalesced, missed)

    @staticmethod
    def total(parts: Iterable[Judged]) -> Judged:
        parts = list(parts)
        return Judged(
            tuple(d for p in parts for d in p.delays_s),
            sum(p.published for p in parts),
            sum(p.seen for p in parts),
            sum(p.coalesced for p in parts),
            sum(p.missed for p in parts),
        )


def list_judged(
    changes: Sequence[tuple[str, str]],
    entries: Sequence[tuple[float, dict[str, Any]]],
    coalesce_s: float,
    since_s: float = 0.0,
) -> Judged:
    """A rig's changes of state (marker, state) against what a page's list of rigs was
    sent of it ((wall time, entry)): the delay to the first entry showing the new state,
    and the changes never shown (`coalesced` when the next came within `coalesce_s`)."""
    delays, coalesced, missed = [], 0, 0
    ours = [(wall_of(m), state) for m, state in changes if wall_of(m) >= since_s]
    for i, (published, state) in enumerate(ours):
        # An entry showing `state` before the rig changes to it again is this change's.
        again = next((at for at, s in ours[i + 1 :] if s == state), float("inf"))
        seen = next(
            (at for at, e in entries if published <= at < again and e.get("state") == state),
            None,
        )
        following = ours[i + 1][0] if i + 1 < len(ours) else None
        if seen is not None:
            delays.append(seen - published)
        elif following is not None and following - published <= coalesce_s:
            coalesced += 1
        else:
            missed += 1
    return Judged(tuple(delays), len(ours), len(delays), coalesced, missed)


def quantile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    if not ordered:
        return float("nan")
    return ordered[min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))]
