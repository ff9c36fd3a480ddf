"""The `rodfeed dashboard` process: the broker watch and the web server in one loop.

`serve(config, host, port)` runs until SIGTERM or SIGINT. Once it listens it prints one
JSON line on stdout, ``{"dashboard": "http://host:port/", "commands": bool, "broker": …}``
(``https://`` with ``[dashboard] cert_file``; with ``--port 0`` the port the system
chose), and logs the same on stderr. The broker is `[mqtt]`'s (host, port, credentials,
TLS), whether or not `[mqtt] enabled` turns the gateway's own link on; a broker that is
away is retried, never a reason to stop. The listener's connections are bounded
(`drivers.http`, ``[dashboard] max_connections`` …), and the loop says a repeated error
once a minute with a count (`drivers.repeats`).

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
import ssl
import sys
import time
from typing import Any, TextIO

from config.links import DashboardConfig
from config.schema import RodfeedConfig
from drivers.http import ConnectionGuard, GuardedSite, HttpLimits, make_runner
from drivers.mqtt.link import load_command_key
from drivers.mqtt.transport import build_tls_context
from drivers.repeats import LoopErrors
from gateway.dashboard import actions
from gateway.dashboard.model import Dashboard
from gateway.dashboard.mqtt_side import BrokerWatch
from gateway.dashboard.server import DashboardServer, Hub

log = logging.getLogger("rodfeed.dashboard")

SWEEP_S = 1.0


class PasswordInputError(ValueError):
    pass


class DashboardTlsError(ValueError):
    """`[dashboard] cert_file` / `key_file` that cannot be used (exit 2)."""


def server_tls(config: DashboardConfig) -> ssl.SSLContext | None:
    """The HTTPS context of `[dashboard] cert_file` and `key_file`, None without them."""
    if not config.cert_file:
        return None
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        context.load_cert_chain(config.cert_file, config.key_file)
    except FileNotFoundError as exc:
        raise DashboardTlsError(
            f"[dashboard] cert_file or key_file: {exc.filename}: no such file"
        ) from None
    except (OSError, ssl.SSLError) as exc:
        reason = getattr(exc, "reason", None) or getattr(exc, "strerror", None) or exc
        raise DashboardTlsError(
            f"[dashboard] cert_file {config.cert_file} with key_file {config.key_file}: "
            f"cannot be used ({reason})"
        ) from None
    return context


def limits(config: DashboardConfig) -> HttpLimits:
    return HttpLimits(
        max_connections=config.max_connections,
        max_connections_per_address=config.max_connections_per_address,
        idle_timeout_s=config.idle_timeout_s,
    )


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
    key, `DashboardTlsError` for an unusable certificate, `OSError` when the address
    cannot be bound."""
    tls = build_tls_context(config.mqtt)
    https = server_tls(config.dashboard)
    key = load_command_key(config.mqtt.command_key_file) if config.mqtt.command_key_file else None
    model = Dashboard(state_period_s=config.service.state_period_ms / 1e3)
    hub = Hub()
    dashboard = config.dashboard.model_copy(update={"host": host})
    server = DashboardServer(
        dashboard,
        model,
        hub,
        actions.broker_sender(config.mqtt, tls),
        command_key=key,
        layout=layout(config),
        tls=https is not None,
    )
    watch = BrokerWatch(config.mqtt, model, hub.changed, tls_context=tls)
    hub.follower = watch
    guard = ConnectionGuard(limits(config.dashboard), "dashboard")
    runner = make_runner(server.app(guard), guard.limits)
    await runner.setup()
    try:
        site = GuardedSite(runner, host, port, guard, ssl_context=https)
        await site.start()
        bound = runner.addresses[0]
        scheme = "https" if https is not None else "http"
        url = f"{scheme}://{host if ':' not in host else f'[{host}]'}:{bound[1]}/"
        line = {"dashboard": url, "commands": config.dashboard.allow_commands, "broker": watch.url}
        print(json.dumps(line), flush=True)
        log.info(
            "dashboard: serving %s (%s), broker %s; answers to %s",
            url,
            "commands for a logged-in operator" if config.dashboard.allow_commands else "read-only",
            watch.url,
            server.hosts.described(),
        )
        tasks = [
            asyncio.create_task(watch.run(), name="dashboard-mqtt"),
            asyncio.create_task(sweep(model, hub), name="dashboard-sweep"),
        ]
        try:
            await stop.wait()
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
    finally:
        hub.closing.set()
        for stream in hub.streams:
            stream.wake.set()
        await runner.cleanup()
        guard.drop_all()


async def sweep(model: Dashboard, hub: Hub, period_s: float = SWEEP_S) -> None:
    """Tell the pages when a rig's state or sensors go stale (model.sweep)."""
    while True:
        await asyncio.sleep(period_s)
        hub.changed(model.sweep(time.monotonic()))


def serve(config: RodfeedConfig, host: str, port: int) -> None:
    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        errors = LoopErrors()
        errors.install(loop)
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        try:
            await run(config, host, port, stop)
        finally:
            errors.flush()

    asyncio.run(main())
