"""HTTP listeners in the event loop (aiohttp), with their connections bounded: `rodfeed
run`'s `/metrics` (`HttpEndpoint`) and `rodfeed dashboard`'s page (`GuardedSite`).

In the loop rather than in a thread of its own (prometheus-client's `start_http_server`)
so that a page is made from the gateway's state as the loop sees it, between two of its
steps, with no lock and no copy. A handler is a plain function from nothing to a
response body; the endpoint owns the socket.

Every listener holds at most `HttpLimits.max_connections` connections, and at most
`max_connections_per_address` from one client address (an IPv6 client by its /64, which
one host may hold whole). A connection that is not in a request (one that has not sent a
whole request head yet, one kept alive between requests, one whose response is not
being read) is closed after `idle_timeout_s`; a request's body must come within that
time too. A new connection beyond a limit is let in for `GRACE_S`, time to send its
request; then the connections beyond the limits that are not in a request are closed,
those idle the longest first (so that a scrape gets through a crowd of idle connections
from its own address, which it would not if the newest were refused, nor if the newest
could be closed before its request was read). Connections in a request are never closed
to make room; at `OVERFLOW` times the limit in all, with none idle, a new one is refused
(closed at once). The count is of TCP connections, before TLS: a handshake that never
comes is idle too. The listen backlog is the limit as well (asyncio accepts a backlog's
worth at once, before any of them is counted), so a listener's file descriptors are at
most `OVERFLOW` + 1 times `max_connections` at any moment. Without these a listener held
every connection a client opened, for an hour (aiohttp's keep-alive default), and 1100
idle connections under ``ulimit -n 1024`` took every file descriptor of the process,
systemd's notify socket included.

The mechanism: each accepted connection is a `_Connection`, a protocol of our own that
counts and times it and hands the bytes to aiohttp's own protocol (the TLS layer, when
there is one, between the two: `loop.start_tls`); `ConnectionGuard.middleware`, the
application's first middleware, says when a request begins and ends.

Errors::

    HttpError (OSError)   the address cannot be bound (in use, not ours, no permission)
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import ssl
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from typing import Any

from aiohttp import web
from aiohttp.http_exceptions import HttpProcessingError

from drivers.lifecycle import AsyncLifecycle
from drivers.repeats import Repeats

log = logging.getLogger("rodfeed.http")

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
# Bytes a TLS connection may bring before its request handler is in place (at most what
# the TLS layer reads at once).
_EARLY_BYTES = 256 * 1024
# A new connection may be beyond the limits this long, time to send its request: a LAN's
# round trip is a millisecond, a loaded loop's turn some more.
GRACE_S = 0.1
# ... but never more than this many times max_connections in all.
OVERFLOW = 2


class HttpError(OSError):
    pass


@dataclass(frozen=True)
class HttpLimits:
    """The bounds of one listener (see the module docstring)."""

    max_connections: int = 16
    max_connections_per_address: int = 8
    idle_timeout_s: float = 10.0


def client_key(address: str | None) -> str:
    """The address per-address limits count: IPv4 as it is (also when mapped into IPv6),
    IPv6 by its /64."""
    if not address:
        return "?"
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return address
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


class _Connection(asyncio.Protocol):
    """One accepted TCP connection: counted, timed, and passed on to aiohttp's protocol
    (`make_inner`), through TLS when the listener has a context."""

    def __init__(
        self,
        guard: ConnectionGuard,
        make_inner: Callable[[], asyncio.Protocol],
        tls: ssl.SSLContext | None,
    ) -> None:
        self._guard = guard
        self._make_inner = make_inner
        self._tls = tls
        self._loop = asyncio.get_running_loop()
        self._tcp: asyncio.Transport | None = None
        self._inner: asyncio.Protocol | None = None
        self._early: list[bytes] = []
        self._early_eof = False
        self._timer: asyncio.TimerHandle | None = None
        self._handshake: asyncio.Task[None] | None = None
        self.address = "?"
        self.busy = 0
        self.idle_since_s = 0.0
        self.app_transport: asyncio.BaseTransport | None = None
        self.gone = False

    # -- the TCP side --------------------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._tcp = transport
        peer = transport.get_extra_info("peername")
        self.address = client_key(peer[0] if isinstance(peer, tuple) and peer else None)
        self.idle_since_s = self._guard.now()
        if not self._guard.admit(self):
            self.gone = True
            transport.abort()
            return
        self._arm()
        if self._tls is None:
            self.app_transport = transport
            return
        # Not a byte to anyone until the TLS layer is in place (start_tls pauses too, but
        # only when its task runs).
        transport.pause_reading()
        self._handshake = self._loop.create_task(self._start_tls(transport, self._tls))

    async def _start_tls(self, tcp: asyncio.Transport, context: ssl.SSLContext) -> None:
        try:
            tls = await self._loop.start_tls(
                tcp,
                self,
                context,
                server_side=True,
                ssl_handshake_timeout=self._guard.limits.idle_timeout_s,
            )
        except Exception as exc:  # whatever the handshake did, the peer goes
            log.debug(
                "http %s: TLS handshake with %s failed: %r", self._guard.name, self.address, exc
            )
            tcp.abort()
            self._forget()
            return
        if tls is None or self.gone:
            tcp.abort()
            return
        self.app_transport = tls
        if self._early:
            self._start()

    def _start(self) -> None:
        """aiohttp's protocol, made when the first byte comes: a connection that never
        sends one (a crowd of idle ones, closed to make room) costs no more than this."""
        transport = self.app_transport
        assert transport is not None
        self._guard.by_transport[transport] = self
        inner = self._inner = self._make_inner()
        inner.connection_made(transport)
        early, self._early = self._early, []
        for data in early:
            inner.data_received(data)
        if self._early_eof:
            inner.eof_received()

    def data_received(self, data: bytes) -> None:
        if self._inner is not None:
            self._inner.data_received(data)
            return
        self._early.append(data)
        if self.app_transport is not None:
            self._start()
        elif sum(map(len, self._early)) > _EARLY_BYTES:
            self.drop()

    def eof_received(self) -> bool | None:
        if self._inner is not None:
            return self._inner.eof_received()
        self._early_eof = True
        return None

    def pause_writing(self) -> None:
        if self._inner is not None:
            self._inner.pause_writing()

    def resume_writing(self) -> None:
        if self._inner is not None:
            self._inner.resume_writing()

    def connection_lost(self, exc: Exception | None) -> None:
        self._forget()
        inner, self._inner = self._inner, None
        if inner is not None:
            inner.connection_lost(exc)

    # -- what the guard does to it -------------------------------------------------------

    def _forget(self) -> None:
        self.gone = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._guard.forget(self)

    def _arm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = self._loop.call_later(self._guard.limits.idle_timeout_s, self._expire)

    def _expire(self) -> None:
        self._timer = None
        if not self.busy and not self.gone:
            self._guard.timed_out += 1
            self.drop()

    def drop(self) -> None:
        """Closed at once, what is still to send or not (`abort`, not `close`: a peer that
        does not read would keep a closed connection's buffer, and its descriptor)."""
        self.gone = True
        if self._tcp is not None:
            self._tcp.abort()

    def begin(self) -> None:
        self.busy += 1
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def end(self) -> None:
        self.busy = max(0, self.busy - 1)
        if not self.busy and not self.gone:
            self.idle_since_s = self._guard.now()
            self._arm()


class ConnectionGuard:
    """The connections of one listener, and the limits they are held to."""

    def __init__(
        self, limits: HttpLimits, name: str, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.limits = limits
        self.name = name
        self.now = clock
        self.connections: set[_Connection] = set()
        self.by_transport: dict[asyncio.BaseTransport, _Connection] = {}
        self._by_address: dict[str, set[_Connection]] = {}
        self._said = Repeats()
        self._trim_timer: asyncio.TimerHandle | None = None
        self.refused = 0
        self.evicted = 0
        self.timed_out = 0
        self.body_timed_out = 0

    def protocol_factory(
        self, inner: Callable[[], asyncio.Protocol], tls: ssl.SSLContext | None = None
    ) -> Callable[[], asyncio.Protocol]:
        return lambda: _Connection(self, inner, tls)

    def admit(self, conn: _Connection) -> bool:
        """Count `conn` in; False when it is to be closed at once. Beyond the limits it is
        let in for `GRACE_S` (to send its request: a scrape among a crowd of idle
        connections from its own address is not closed before its request is read),
        after which the idle connections beyond the limits are closed, those idle the
        longest first (`_trim`). Never more than `OVERFLOW` times `max_connections` in
        all: there the longest idle goes at once, and with none idle `conn` is refused."""
        limits = self.limits
        full = len(self.connections) >= OVERFLOW * limits.max_connections
        if full and not self._evict(self.connections, "in all"):
            return self._refuse(conn, "in all")
        self.connections.add(conn)
        mine = self._by_address.setdefault(conn.address, set())
        mine.add(conn)
        over = len(self.connections) > limits.max_connections
        if over or len(mine) > limits.max_connections_per_address:
            self._trim_later()
        return True

    def _trim_later(self) -> None:
        if self._trim_timer is None:
            loop = asyncio.get_running_loop()
            self._trim_timer = loop.call_later(GRACE_S, self._trim)

    def _trim(self) -> None:
        """Down to the limits, closing idle connections (the longest idle first): what is
        in a request stays, and ends in its own time."""
        self._trim_timer = None
        limits = self.limits
        for mine in list(self._by_address.values()):
            while len(mine) > limits.max_connections_per_address:
                if not self._evict(mine, "from one address"):
                    break
        while len(self.connections) > limits.max_connections:
            if not self._evict(self.connections, "in all"):
                break

    def _evict(self, among: set[_Connection], which: str) -> bool:
        idle = [c for c in among if not c.busy and not c.gone]
        if not idle:
            return False
        oldest = min(idle, key=lambda c: c.idle_since_s)
        self.evicted += 1
        self._say("evicted", f"closed idle connections to make room (limit {which})", oldest)
        oldest.drop()
        self.forget(oldest)
        return True

    def _refuse(self, conn: _Connection, which: str) -> bool:
        self.refused += 1
        self._say(
            "refused", f"refused connections: every one is in a request (limit {which})", conn
        )
        return False

    def _say(self, kind: str, text: str, conn: _Connection) -> None:
        if self._said.occurred(kind, self.now()) is not None:
            limits = self.limits
            log.warning(
                "http %s: %s, e.g. from %s (%d evicted, %d refused so far; at most %d "
                "connections, %d per address; said at most once a minute)",
                self.name,
                text,
                conn.address,
                self.evicted,
                self.refused,
                limits.max_connections,
                limits.max_connections_per_address,
            )

    def forget(self, conn: _Connection) -> None:
        self.connections.discard(conn)
        mine = self._by_address.get(conn.address)
        if mine is not None:
            mine.discard(conn)
            if not mine:
                del self._by_address[conn.address]
        if conn.app_transport is not None:
            self.by_transport.pop(conn.app_transport, None)

    def per_address(self, address: str) -> int:
        return len(self._by_address.get(address, ()))

    def drop_all(self) -> None:
        if self._trim_timer is not None:
            self._trim_timer.cancel()
            self._trim_timer = None
        for conn in list(self.connections):
            conn.drop()
            self.forget(conn)

    @web.middleware
    async def middleware(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        """A request's begin and end, and its body within the idle timeout. First among
        an application's middlewares (or after those that only look at headers)."""
        transport = request.transport
        conn = None if transport is None else self.by_transport.get(transport)
        if conn is None:
            return await handler(request)
        conn.begin()
        try:
            if request.can_read_body:
                try:
                    async with asyncio.timeout(self.limits.idle_timeout_s):
                        # Read whole (up to the application's client_max_size) and kept:
                        # the handler's `request.json()` takes it from there.
                        await request.read()
                except TimeoutError:
                    self.body_timed_out += 1
                    conn.drop()
                    raise web.HTTPRequestTimeout(
                        reason="the request body came too slowly"
                    ) from None
            return await handler(request)
        finally:
            conn.end()


class GuardedSite(web.BaseSite):
    """aiohttp's TCPSite with a `ConnectionGuard` between the socket and the server."""

    __slots__ = ("_guard", "_host", "_port")

    def __init__(
        self,
        runner: web.BaseRunner,
        host: str,
        port: int,
        guard: ConnectionGuard,
        *,
        ssl_context: ssl.SSLContext | None = None,
    ) -> None:
        # The backlog is the limit too: asyncio accepts up to its backlog at once before
        # any of them is counted, so a listener holds at most twice its limit of file
        # descriptors for a moment (a backlog of 128 under a limit of 64 descriptors was
        # the process out of them). What the kernel holds beyond waits for a SYN retry.
        super().__init__(runner, ssl_context=ssl_context, backlog=guard.limits.max_connections)
        self._host = host
        self._port = port
        self._guard = guard

    @property
    def name(self) -> str:
        scheme = "https" if self._ssl_context else "http"
        return f"{scheme}://{self._host}:{self._port}"

    async def start(self) -> None:
        await super().start()
        loop = asyncio.get_running_loop()
        server = self._runner.server
        assert server is not None
        # TLS is the guard's (start_tls per connection), not create_server's: a connection
        # is counted from its accept, not from the end of its handshake.
        self._server = await loop.create_server(
            self._guard.protocol_factory(server, self._ssl_context),
            self._host,
            self._port,
            backlog=self._backlog,
            reuse_address=True,
        )

    async def stop(self) -> None:
        await super().stop()
        # Handshakes still under way are no request of aiohttp's: they go here.
        for conn in list(self._guard.connections):
            if conn.app_transport is None:
                conn.drop()
                self._guard.forget(conn)


@dataclass(frozen=True)
class Page:
    body: bytes
    content_type: str


class HttpEndpoint(AsyncLifecycle):
    """Serves `pages` (path → function making the page) at host:port while entered."""

    def __init__(
        self,
        host: str,
        port: int,
        pages: Mapping[str, Callable[[], Page]],
        limits: HttpLimits | None = None,
        name: str = "endpoint",
    ) -> None:
        self.host = host
        self.port = port
        self._pages = dict(pages)
        self.guard = ConnectionGuard(limits or HttpLimits(), name)
        self._runner: web.AppRunner | None = None

    @property
    def bound_port(self) -> int:
        """The port listened on (the one the OS chose for port 0)."""
        if self._runner is None or not self._runner.addresses:
            raise HttpError("the endpoint is not serving")
        address = self._runner.addresses[0]
        return int(address[1])

    async def open(self) -> None:
        app = web.Application(middlewares=[self.guard.middleware], client_max_size=1024)
        for path, make in self._pages.items():
            app.router.add_get(path, _handler(make))
        runner = make_runner(app, self.guard.limits)
        await runner.setup()
        try:
            await GuardedSite(runner, self.host, self.port, self.guard).start()
        except OSError as exc:
            await runner.cleanup()
            raise HttpError(f"cannot serve http://{self.host}:{self.port}: {exc}") from exc
        self._runner = runner

    async def close(self) -> None:
        runner, self._runner = self._runner, None
        if runner is not None:
            await runner.cleanup()
        self.guard.drop_all()

    async def _on_enter(self) -> None:
        await self.open()

    async def _on_exit(self) -> None:
        await self.close()


class ServerErrors(logging.Filter):
    """aiohttp's server log (``aiohttp.server``), said as a repeated error should be: a
    request that does not parse (a NUL in its path, a bad request line) is the client's
    fault, one line without a traceback; and each kind once a minute, with a count."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self._repeats = Repeats()
        self._clock = clock

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        text = record.getMessage()
        kind = (text.split(" from ", 1)[0], type(exc).__name__)
        unsaid = self._repeats.occurred(kind, self._clock())
        if unsaid is None:
            return False
        if isinstance(exc, HttpProcessingError) and 400 <= (exc.code or 500) < 500:
            what = (exc.message or "").strip().splitlines() or [type(exc).__name__]
            text = f"{text}: bad request ({exc.code}): {what[0].rstrip(':')}"
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info, record.exc_text = None, None
        if unsaid:
            text += f" ({unsaid} more like it since this was last said)"
        record.msg, record.args = text, None
        return True


def quiet_server_errors(logger: logging.Logger | None = None) -> None:
    """Put a `ServerErrors` filter on aiohttp's server log, once."""
    target = logger or logging.getLogger("aiohttp.server")
    if not any(isinstance(f, ServerErrors) for f in target.filters):
        target.addFilter(ServerErrors())


def make_runner(app: web.Application, limits: HttpLimits, **kwargs: Any) -> web.AppRunner:
    """aiohttp's runner for a guarded listener: no access log (a scrape every 15 s would
    be a line every 15 s in the journal), aiohttp's own keep-alive no longer than the
    guard's idle time, a second for requests in progress at shutdown, and its error log
    quietened (`ServerErrors`)."""
    quiet_server_errors()
    return web.AppRunner(
        app,
        access_log=None,
        handle_signals=False,
        keepalive_timeout=limits.idle_timeout_s,
        shutdown_timeout=1.0,
        **kwargs,
    )


def _handler(make: Callable[[], Page]) -> Handler:
    async def handle(request: web.Request) -> web.StreamResponse:
        page = make()
        # As given, parameters and all: Prometheus reads the format's version from it.
        return web.Response(body=page.body, headers={"Content-Type": page.content_type})

    return handle
