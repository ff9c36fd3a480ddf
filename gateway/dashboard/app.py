"""The `rodfeed dashboard` process: the broker watch and the web server in one loop.

`serve(config, host, port)` runs until SIGTERM or SIGINT. Once it listens it prints one
JSON line on stdout, ``{"dashboard": "http://host:port/", "commands": bool, "broker": …}``
(with ``--port 0`` the port the system chose), and logs the same on stderr. The broker is
`[mqtt]`'s (host, port, credentials, TLS), whether or not `[mqtt] enabled` turns the
gateway's own link on; a broker that is away is retried, never a reason to stop.

`read_password` is `--hash-password`'s input: asked twice on a terminal (getpass), else
the first line of stdin.
"""

from __future__ import annotations

import asyncio
import contextlib
import getpass
import json
import logging
import signal
import sys
from typing import Any, TextIO

from aiohttp import web

from config.schema import RodfeedConfig
from drivers.mqtt.link import load_command_key
from drivers.mqtt.transport import build_tls_context
from gateway.dashboard import actions
from gateway.dashboard.model import Dashboard
from gateway.dashboard.mqtt_side import BrokerWatch
from gateway.dashboard.server import DashboardServer, Hub

log = logging.getLogger("rodfeed.dashboard")


class PasswordInputError(ValueError):
    pass


def read_password(stdin: TextIO = sys.stdin) -> str:
    """The operator's new password: typed twice on a terminal, or stdin's first line."""
    if stdin.isatty():
        first = getpass.getpass("operator password: ")
        if getpass.getpass("again: ") != first:
            raise PasswordInputError("the two passwords differ")
        password = first
    else:
        password = stdin.readline().rstrip("\r\n")
    if not password:
        raise PasswordInputError("the password is empty")
    return password


def layout(config: RodfeedConfig) -> dict[str, Any]:
    """What the plot is drawn on: the configuration's working range and sector grid (the
    rigs a dashboard shows are of one type; another type needs its own configuration)."""
    return {
        "working_range": config.working_range.model_dump(mode="json"),
        "sectors": config.sectors.model_dump(mode="json"),
        "exclusions": [e.model_dump(mode="json") for e in config.working_range.exclusions],
    }


async def run(config: RodfeedConfig, host: str, port: int, stop: asyncio.Event) -> None:
    """Serve until `stop` is set. `MqttConfigError` for an unusable TLS file or command
    key, `OSError` when the address cannot be bound."""
    tls = build_tls_context(config.mqtt)
    key = load_command_key(config.mqtt.command_key_file) if config.mqtt.command_key_file else None
    model = Dashboard()
    hub = Hub()
    server = DashboardServer(
        config.dashboard,
        model,
        hub,
        actions.broker_sender(config.mqtt, tls),
        command_key=key,
        layout=layout(config),
    )
    watch = BrokerWatch(config.mqtt, model, hub.changed, tls_context=tls)
    runner = web.AppRunner(server.app(), access_log=None, handle_signals=False)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port, shutdown_timeout=1.0)
        await site.start()
        bound = runner.addresses[0]
        url = f"http://{host if ':' not in host else f'[{host}]'}:{bound[1]}/"
        line = {"dashboard": url, "commands": config.dashboard.allow_commands, "broker": watch.url}
        print(json.dumps(line), flush=True)
        log.info(
            "dashboard: serving %s (%s), broker %s",
            url,
            "commands for a logged-in operator" if config.dashboard.allow_commands else "read-only",
            watch.url,
        )
        task = asyncio.create_task(watch.run(), name="dashboard-mqtt")
        try:
            await stop.wait()
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
    finally:
        hub.closing.set()
        for stream in hub.streams:
            stream.wake.set()
        await runner.cleanup()


def serve(config: RodfeedConfig, host: str, port: int) -> None:
    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        await run(config, host, port, stop)

    asyncio.run(main())
