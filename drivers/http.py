"""A small HTTP endpoint in the event loop (aiohttp): `rodfeed run`'s `/metrics`.

In the loop rather than in a thread of its own (prometheus-client's `start_http_server`)
so that a page is made from the gateway's state as the loop sees it, between two of its
steps, with no lock and no copy. A handler is a plain function from nothing to a
response body; the endpoint owns the socket.

Errors::

    HttpError (OSError)   the address cannot be bound (in use, not ours, no permission)
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass

from aiohttp import web

from drivers.lifecycle import AsyncLifecycle


class HttpError(OSError):
    pass


@dataclass(frozen=True)
class Page:
    body: bytes
    content_type: str


class HttpEndpoint(AsyncLifecycle):
    """Serves `pages` (path → function making the page) at host:port while entered."""

    def __init__(self, host: str, port: int, pages: Mapping[str, Callable[[], Page]]) -> None:
        self.host = host
        self.port = port
        self._pages = dict(pages)
        self._runner: web.AppRunner | None = None

    @property
    def bound_port(self) -> int:
        """The port listened on (the one the OS chose for port 0)."""
        if self._runner is None or not self._runner.addresses:
            raise HttpError("the endpoint is not serving")
        address = self._runner.addresses[0]
        return int(address[1])

    async def open(self) -> None:
        app = web.Application()
        for path, make in self._pages.items():
            app.router.add_get(path, _handler(make))
        # No access log: a scrape every 15 s would be a line every 15 s in the journal.
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            await web.TCPSite(runner, self.host, self.port).start()
        except OSError as exc:
            await runner.cleanup()
            raise HttpError(f"cannot serve http://{self.host}:{self.port}: {exc}") from exc
        self._runner = runner

    async def close(self) -> None:
        runner, self._runner = self._runner, None
        if runner is not None:
            await runner.cleanup()

    async def _on_enter(self) -> None:
        await self.open()

    async def _on_exit(self) -> None:
        await self.close()


def _handler(make: Callable[[], Page]) -> Callable[[web.Request], Awaitable[web.StreamResponse]]:
    async def handle(request: web.Request) -> web.StreamResponse:
        page = make()
        # As given, parameters and all: Prometheus reads the format's version from it.
        return web.Response(body=page.body, headers={"Content-Type": page.content_type})

    return handle
