"""`rodfeed dashboard`'s web server (aiohttp): the page, its live updates, the login.

Routes::

    GET  /                    the page (static/index.html)
    GET  /static/<file>       its CSS and JS (package data, no build step, no CDN)
    GET  /events?rig=<rig>    server-sent events: every section once, then what changes
    GET  /api/session         {"commands": bool, "logged_in": bool, "csrf": str | null}
    GET  /api/layout          the working range and sector grid of the plot (the config's)
    POST /api/login           {"password": …}   (only with allow_commands)
    POST /api/logout
    POST /api/command/<name>  {"rig": …, "fields": {…}}: abort, feed, unload, teach

Every request must name one of the dashboard's hosts in its Host header (`hosts`:
``[dashboard] allowed_hosts``), else 421; every POST must come from the page itself
(Origin: the request's own scheme, host and port), else 403: a page that rebinds its
name to the dashboard's address can neither read it nor post to it.

Each browser's event stream carries the list of rigs and the broker link for all, and
the sections of the one rig it asked for (`model.SECTIONS`); changes are coalesced per
stream (`COALESCE_S`), so a slow browser is sent the newest of each section, never a
backlog. The list of rigs is sent whole once (``event: rigs``), then only the entries
of the rigs that changed since the last send (``event: rig-updates``, merged by the
page): on a broker of 200 rigs whose states change every few seconds, the whole list
(~50 kB) ten times a second would be most of what the dashboard does, and of what a
browser parses. Streams are limited in all and per client address (``max_streams``,
``max_streams_per_address``); one whose browser takes nothing for
``stream_send_timeout_s`` (its buffers full) is closed, and one whose browser went away
ends within `GONE_CHECK_S`, its place freed.

Read-only unless ``[dashboard] allow_commands``: then every POST but the login and
`abort` needs the session cookie (HttpOnly, SameSite=Strict, Secure under HTTPS) and its
CSRF token in the ``X-CSRF-Token`` header, and bodies must be JSON (which a cross-site
form cannot send). `abort` needs no login: stopping is never behind a password or a
lockout (the gateway always accepts it, interfaces §14); Host, Origin and JSON still
keep it from other sites. Logins are counted per address before the hash is checked
(`auth.LoginLimiter`), and at most `auth.MAX_CONCURRENT_CHECKS` hashes are computed at
once, off the event loop, each in constant time.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import re
import socket
import time
from collections.abc import Awaitable, Callable
from importlib import resources
from typing import Any, Protocol

from aiohttp import web

from compensation.finite_json import dumps
from config.links import DashboardConfig
from drivers.http import ConnectionGuard, client_key
from drivers.repeats import Repeats
from gateway.dashboard import actions, auth, hosts
from gateway.dashboard.model import GLOBAL_SECTIONS, RIGS, SECTIONS, Changes, Dashboard

log = logging.getLogger("rodfeed.dashboard")

COOKIE = "rodfeed_session"
CSRF_HEADER = "X-CSRF-Token"
COALESCE_S = 0.1
RIG_UPDATES = "rig-updates"
KEEPALIVE_S = 15.0
# A closed page's stream is ended within this even when nothing changes: aiohttp does not
# cancel a handler whose client went away, and the place it holds is one of
# `max_streams_per_address` (eight reloads of a quiet page would find them all taken).
GONE_CHECK_S = 1.0
MAX_BODY_BYTES = 16 * 1024
STATIC_TYPES = {".html": "text/html", ".css": "text/css", ".js": "text/javascript"}
STATIC_NAME = re.compile(r"[a-z][a-z0-9_-]{0,63}\.(html|css|js)")
SECURITY_HEADERS = {
    # Everything from this origin, nothing inline, no frames: the page cannot be framed
    # by another site (clickjacking a "feed" button) or run a script injected into data.
    "Content-Security-Policy": (
        "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
    ),
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


def static_file(name: str) -> bytes | None:
    """A file of the page (package data), None for any name that is not one: only plain
    names of the page's kinds are looked up at all (a NUL, a slash, a dot first…)."""
    if STATIC_NAME.fullmatch(name) is None:
        return None
    path = resources.files("gateway.dashboard").joinpath("static", name)
    try:
        return path.read_bytes()
    except (OSError, ValueError):
        return None


class Stream:
    """One browser's event stream: its rig, the sections changed since it was sent, and
    the rigs whose entry of the list changed (None: the whole list is to be sent)."""

    def __init__(self, rig: str, client: str = "?") -> None:
        self.rig = rig
        self.client = client
        self.dirty: set[str] = {RIGS, *GLOBAL_SECTIONS, *SECTIONS}
        self.rigs_changed: set[str] | None = None
        self.wake = asyncio.Event()
        self.wake.set()

    def mark(self, changes: Changes) -> None:
        for rig, section in changes:
            if section in GLOBAL_SECTIONS or rig == self.rig:
                self.dirty.add(section)
            if section == RIGS and self.rigs_changed is not None:
                if rig:
                    self.rigs_changed.add(rig)
                else:
                    self.rigs_changed = None
        if self.dirty:
            self.wake.set()


class Follower(Protocol):
    """Who is told which rigs the open pages show (`mqtt_side.BrokerWatch`: it reads
    their live sensors)."""

    def follow(self, rig: str) -> None: ...

    def unfollow(self, rig: str) -> None: ...


class Hub:
    """The open streams; `changed` is the MQTT side's `on_change`; `follower` is told of
    each stream's rig as it opens and closes."""

    def __init__(self, follower: Follower | None = None) -> None:
        self.streams: set[Stream] = set()
        self.follower = follower
        self.closing = asyncio.Event()
        self.dropped_slow = 0
        """Streams closed because their browser took nothing for the send timeout."""

    def of(self, client: str) -> int:
        return sum(1 for stream in self.streams if stream.client == client)

    def open(self, stream: Stream) -> None:
        self.streams.add(stream)
        if self.follower is not None:
            self.follower.follow(stream.rig)

    def close(self, stream: Stream) -> None:
        if stream in self.streams:
            self.streams.discard(stream)
            if self.follower is not None:
                self.follower.unfollow(stream.rig)

    def changed(self, changes: Changes) -> None:
        if changes:
            for stream in self.streams:
                stream.mark(changes)


def _json(body: object, status: int = 200, **headers: str) -> web.Response:
    return web.json_response(body, status=status, headers=headers)


def _error(status: int, message: str, **headers: str) -> web.Response:
    return _json({"ok": False, "error": message}, status, **headers)


def _client(request: web.Request) -> str:
    """The address per-address limits count (drivers.http.client_key: IPv6 by /64)."""
    return client_key(request.remote)


class DashboardServer:
    def __init__(
        self,
        config: DashboardConfig,
        model: Dashboard,
        hub: Hub,
        sender: actions.Sender,
        *,
        command_key: bytes | None = None,
        layout: dict[str, Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
        tls: bool = False,
        host_policy: hosts.HostPolicy | None = None,
    ) -> None:
        self.config = config
        self.tls = tls
        self.hosts = host_policy or hosts.policy_for(
            config.host, config.allowed_hosts, socket.gethostname()
        )
        self.model = model
        self.hub = hub
        self._send_command = sender
        self._key = command_key
        self._layout = layout or {}
        self._clock = clock
        self._wall = wall
        self._hash = (
            auth.parse_hash(config.operator_password_hash)
            if config.operator_password_hash
            else None
        )
        self.sessions = auth.Sessions()
        self.limiter = auth.LoginLimiter()
        self._checks = asyncio.Semaphore(auth.MAX_CONCURRENT_CHECKS)
        self._said = Repeats()

    # -- the application ---------------------------------------------------------------

    def app(self, connections: ConnectionGuard | None = None) -> web.Application:
        """The application; with `connections`, its listener's guard sees each request
        (after the Host check: a request for another host is not worth its body)."""
        middlewares = [self._guard] + ([connections.middleware] if connections else [])
        app = web.Application(middlewares=middlewares, client_max_size=MAX_BODY_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/events", self._events)
        app.router.add_get("/api/session", self._session)
        app.router.add_get("/api/layout", self._layout_json)
        app.router.add_post("/api/login", self._login)
        app.router.add_post("/api/logout", self._logout)
        app.router.add_post("/api/command/{name}", self._command)
        app.on_shutdown.append(self._on_shutdown)
        return app

    async def _on_shutdown(self, _app: web.Application) -> None:
        self.hub.closing.set()
        for stream in self.hub.streams:
            stream.wake.set()

    @web.middleware
    async def _guard(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        response: web.StreamResponse | None = self._refusal(request)
        if response is None:
            try:
                response = await handler(request)
            except web.HTTPException as exc:
                response = _error(exc.status, exc.reason)
        for name, value in SECURITY_HEADERS.items():
            response.headers.setdefault(name, value)
        return response

    def _refusal(self, request: web.Request) -> web.Response | None:
        """What a request that may not reach its handler gets, None for one that may."""
        header = request.headers.get("Host")
        host = hosts.host_of(header)
        if not self.hosts.allows(host):
            self._log_once(
                "host",
                "dashboard: refused requests for a host that is not its own (%r, from %s); "
                "its names: %s ([dashboard] allowed_hosts)",
                header,
                _client(request),
                self.hosts.described(),
            )
            shown = (header or "")[:64].encode("ascii", "replace").decode()
            return _error(
                421,
                f"this dashboard is not served as {shown!r}: open it by one of its own "
                "names, or add this one to [dashboard] allowed_hosts",
            )
        if request.method in {"GET", "HEAD"}:
            return None
        if not self.config.allow_commands:
            return _error(403, "read-only: [dashboard] allow_commands is false")
        if not hosts.same_origin(request.headers.get("Origin"), header, self._secure(request)):
            self._log_once(
                "origin",
                "dashboard: refused a POST from another origin (%r, from %s)",
                request.headers.get("Origin"),
                _client(request),
            )
            return _error(403, "a POST must come from the dashboard's own page (Origin)")
        if request.content_type != "application/json":
            return _error(415, "send JSON (Content-Type: application/json)")
        return None

    def _secure(self, request: web.Request) -> bool:
        return self.tls or request.secure

    def _log_once(self, kind: str, message: str, *args: object) -> None:
        if self._said.occurred(kind, self._clock()) is not None:
            log.warning(message + " (said at most once a minute)", *args)

    # -- the page ----------------------------------------------------------------------

    async def _index(self, _request: web.Request) -> web.Response:
        return await self._file("index.html")

    async def _static(self, request: web.Request) -> web.Response:
        return await self._file(request.match_info["name"])

    async def _file(self, name: str) -> web.Response:
        body = static_file(name)
        kind = STATIC_TYPES.get(name[name.rfind(".") :]) if "." in name else None
        if body is None or kind is None:
            return _error(404, f"no such file: {name}")
        return web.Response(body=body, content_type=kind, charset="utf-8")

    async def _layout_json(self, _request: web.Request) -> web.Response:
        return _json(self._layout)

    # -- live updates ------------------------------------------------------------------

    def _sections(self, stream: Stream) -> list[tuple[str, Any]]:
        now = self._clock()
        dirty, stream.dirty = stream.dirty, set()
        changed, stream.rigs_changed = stream.rigs_changed, set()
        order = [RIGS, *sorted(GLOBAL_SECTIONS - {RIGS}), *SECTIONS]
        out = []
        for section in order:
            if section not in dirty:
                continue
            if section == RIGS and changed is not None:
                out.append((RIG_UPDATES, self.model.rigs_json(now, only=changed)))
            else:
                out.append((section, self.model.section(stream.rig, section, now)))
        return out

    async def _events(self, request: web.Request) -> web.StreamResponse:
        config = self.config
        client = _client(request)
        if len(self.hub.streams) >= config.max_streams:
            return _error(503, "too many open dashboards", **{"Retry-After": "10"})
        if self.hub.of(client) >= min(config.max_streams_per_address, config.max_streams):
            return _error(
                429,
                f"too many open dashboards from {client} (at most "
                f"{config.max_streams_per_address}): close a tab",
                **{"Retry-After": "10"},
            )
        stream = Stream(request.query.get("rig", "")[:64], client)
        response = web.StreamResponse(
            headers={
                "Content-Type": "text/event-stream",
                "Cache-Control": "no-store",
                "X-Accel-Buffering": "no",
            }
        )
        await response.prepare(request)
        self.hub.open(stream)
        try:
            await self._send(request, response, b"retry: 2000\n\n")
            quiet_s = 0.0
            while not self.hub.closing.is_set():
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(GONE_CHECK_S):
                        await stream.wake.wait()
                if self.hub.closing.is_set() or _gone(request):
                    break
                if not stream.wake.is_set():
                    quiet_s += GONE_CHECK_S
                    if quiet_s >= KEEPALIVE_S:
                        quiet_s = 0.0
                        await self._send(request, response, b": keepalive\n\n")
                    continue
                quiet_s = 0.0
                await asyncio.sleep(COALESCE_S)
                stream.wake.clear()
                chunks = [
                    f"event: {section}\ndata: {dumps(data)}\n\n"
                    for section, data in self._sections(stream)
                ]
                await self._send(request, response, "".join(chunks).encode())
        except (ConnectionResetError, ConnectionError, _StalledError):
            pass
        finally:
            self.hub.close(stream)
        return response

    async def _send(self, request: web.Request, response: web.StreamResponse, data: bytes) -> None:
        """One write of a stream, that may wait for the browser to take what was sent
        before for `stream_send_timeout_s`; beyond, the connection is closed (at once:
        what it holds is never taken) and `_StalledError` ends the stream."""
        try:
            async with asyncio.timeout(self.config.stream_send_timeout_s):
                await response.write(data)
        except TimeoutError:
            self.hub.dropped_slow += 1
            self._log_once(
                "stalled",
                "dashboard: closed event streams whose browser took nothing for %.0f s "
                "(e.g. %s; %d so far)",
                self.config.stream_send_timeout_s,
                _client(request),
                self.hub.dropped_slow,
            )
            if request.transport is not None:
                request.transport.abort()
            raise _StalledError from None

    # -- login and commands ------------------------------------------------------------

    def _current(self, request: web.Request) -> auth.Session | None:
        return self.sessions.get(request.cookies.get(COOKIE), self._clock())

    async def _session(self, request: web.Request) -> web.Response:
        session = self._current(request) if self.config.allow_commands else None
        return _json(
            {
                "commands": self.config.allow_commands,
                "logged_in": session is not None,
                "csrf": None if session is None else session.csrf,
            }
        )

    async def _body(self, request: web.Request) -> dict[str, Any]:
        try:
            body = await request.json()
        except (ValueError, UnicodeDecodeError):
            raise web.HTTPBadRequest(reason="the body is not JSON") from None
        if not isinstance(body, dict):
            raise web.HTTPBadRequest(reason="the body is not a JSON object")
        return body

    async def _login(self, request: web.Request) -> web.Response:
        client = _client(request)
        password = (await self._body(request)).get("password")
        stored = self._hash
        if stored is None or not isinstance(password, str):
            return _error(400, "give the operator's password")
        # Counted before the hash is computed: attempts that come together are counted
        # together (checked first and counted after, sixty at once were all checked).
        wait_s = self.limiter.reserve(client, self._clock())
        if wait_s > 0:
            return _error(
                429,
                f"too many failed logins from {client}: try again in {wait_s:.0f} s",
                **{"Retry-After": str(max(1, round(wait_s)))},
            )
        async with self._checks:
            good = await asyncio.to_thread(auth.check_password, password, stored)
        if not good:
            log.warning("dashboard: failed operator login from %s", client)
            return _error(401, "wrong password")
        self.limiter.succeeded(client)
        session = self.sessions.open(self._clock())
        log.info("dashboard: operator logged in from %s", client)
        response = _json({"ok": True, "csrf": session.csrf})
        response.set_cookie(
            COOKIE,
            session.token,
            httponly=True,
            samesite="Strict",
            secure=self._secure(request),
            path="/",
            max_age=int(self.sessions.lifetime_s),
        )
        return response

    def _authorised(self, request: web.Request) -> auth.Session | web.Response:
        session = self._current(request)
        if session is None:
            return _error(401, "log in as the operator first")
        if not self.sessions.valid_csrf(session, request.headers.get(CSRF_HEADER)):
            return _error(403, "missing or wrong CSRF token (reload the page)")
        return session

    async def _logout(self, request: web.Request) -> web.Response:
        session = self._authorised(request)
        if isinstance(session, web.Response):
            return session
        self.sessions.close(session.token)
        response = _json({"ok": True})
        response.del_cookie(COOKIE, path="/")
        return response

    async def _command(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name == "abort":
            # Never behind a login or a lockout; Host, Origin and JSON were checked.
            session: auth.Session | web.Response | None = self._current(request)
        else:
            session = self._authorised(request)
            if isinstance(session, web.Response):
                return session
        body = await self._body(request)
        try:
            rig, payload = actions.build(
                name, body.get("rig"), body.get("fields"), self._key, self._wall()
            )
        except actions.ActionError as exc:
            return _error(400, str(exc))
        who = "operator" if session is not None else "not logged in"
        log.info("dashboard: %s (%s) sends %s to %s", who, _client(request), name, rig)
        result = await self._send_command(rig, name, payload)
        return _json(result)


def _gone(request: web.Request) -> bool:
    """Whether the browser of a request closed its connection."""
    transport = request.transport
    return transport is None or transport.is_closing()


class _StalledError(Exception):
    """An event stream whose browser took nothing for the send timeout."""
