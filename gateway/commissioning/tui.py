"""The terminal side of `rodfeed commission` (see `gateway.commissioning.session`): the broker
connection, the operator's Enter key, the rich Live panel or the JSON lines, and the
retained ``commissioning`` topic."""

from __future__ import annotations

import asyncio
import contextlib
import sys
import uuid
from collections.abc import Callable
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from compensation.finite_json import dumps
from config.schema import RodfeedConfig
from drivers.mqtt import transport
from drivers.mqtt.errors import MqttConnectionLostError, MqttLinkError
from gateway.commissioning.session import (
    STATE_TIMEOUT_S,
    TICK_S,
    GuideError,
    GuideOptions,
    Session,
    load,
    step_key,
)

# (the progress document, whether it is a new step)
Emit = Callable[[dict[str, Any], bool], None]
# The retained progress goes out at most this often while only the distance changes.
PUBLISH_PERIOD_S = 0.5


def _axis_row(doc: dict[str, Any], key: str, unit: str) -> list[str | Text]:
    nxt, dist, tol = doc["next"], doc["distance"], doc["tolerance"][key]
    axis = key.split("_", maxsplit=1)[0]
    target = "-" if nxt is None else f"{nxt[key]:.2f} {unit}"
    if dist is None:
        return [axis, target, "-", f"±{tol:g}"]
    off = dist[key]
    style = "green" if abs(off) <= tol else "yellow"
    return [
        key.split("_", maxsplit=1)[0],
        target,
        Text(f"{off:+.2f} {unit}", style=style),
        f"±{tol:g}",
    ]


def render(doc: dict[str, Any]) -> Panel:
    head = Table.grid(padding=(0, 2))
    head.add_row(
        f"plan {doc['plan']} ({doc['plan_id']})",
        f"phase: [bold]{doc['phase']}[/]",
        f"{doc['k']} of {doc['n']} poses",
    )
    bar = ProgressBar(total=max(doc["n"], 1), completed=doc["k"], width=60)
    axes = Table(show_edge=False)
    for column in ("axis", "planned", "live − planned", "tolerance"):
        axes.add_column(column, justify="right")
    for key, unit in (("height_mm", "mm"), ("translation_mm", "mm"), ("angle_deg", "°")):
        axes.add_row(*_axis_row(doc, key, unit))
    nxt = doc["next"]
    if nxt is None:
        where = Text("no pose to drive to")
    else:
        where = Text(f"next: pose {nxt['index']} ({nxt['kind']}) {nxt['label']}")
    if doc["within_tolerance"]:
        action = "auto-teach once still" if doc["auto"] else "press Enter to teach"
        status = Text(f"WITHIN TOLERANCE (still {doc['still_s']:.1f} s): {action}", "bold green")
    else:
        status = Text("drive the rig to the pose", "yellow") if nxt else Text("")
    parts: list[Any] = [head, bar, where, axes, status, Text(doc["message"], "dim")]
    verdict = doc["verdict"]
    if verdict is not None:
        style = "bold green" if verdict["ready"] else "bold red"
        parts.append(Text(verdict["line"], style))
    return Panel(Group(*parts), title="rodfeed commissioning")


async def _read(client: Any, session: Session) -> None:
    async for message in client.messages:
        payload = message.payload
        if isinstance(payload, bytes | bytearray):
            session.on_message(str(message.topic), bytes(payload))
    raise MqttConnectionLostError("the broker closed the connection")


def _watch_enter(session: Session) -> Callable[[], None]:
    """Enter on stdin asks to teach; returns how to stop watching."""
    loop = asyncio.get_running_loop()
    fd = sys.stdin.fileno()

    def readable() -> None:
        line = sys.stdin.readline()
        if not line:  # end of input: no more Enter
            loop.remove_reader(fd)
            return
        session.live.enter = True

    loop.add_reader(fd, readable)

    def stop() -> None:
        loop.remove_reader(fd)

    return stop


async def _guide(session: Session, emit: Emit) -> dict[str, Any]:
    config, base = session.config, session.base
    where = transport.broker_url(config.mqtt)
    client = await transport.connect(
        config.mqtt, f"rodfeed-commission-{uuid.uuid4().hex[:8]}", tls_context=session.tls
    )
    try:
        with transport.mqtt_errors(MqttConnectionLostError, f"connection to {where} lost"):
            for topic in ("state", "sensors"):
                await client.subscribe(f"{base}/{topic}", qos=0)
            reader = asyncio.create_task(_read(client, session), name="commission-reader")
            try:
                return await _loop(session, client, reader, emit)
            finally:
                reader.cancel()
                with contextlib.suppress(BaseException):
                    await reader
    finally:
        with contextlib.suppress(transport.MqttError, OSError):
            await client.__aexit__(None, None, None)


async def _loop(
    session: Session, client: Any, reader: asyncio.Task[None], emit: Emit
) -> dict[str, Any]:
    base = session.base
    loop = asyncio.get_running_loop()
    waited_s = 0.0
    while session.live.state is None:
        if reader.done():
            reader.result()
        if waited_s > STATE_TIMEOUT_S:
            raise GuideError(
                f"no state on {base}/state within {STATE_TIMEOUT_S:g} s "
                f"(is rodfeed run serving rig {session.config.rig_id!r}?)"
            )
        await asyncio.sleep(TICK_S)
        waited_s += TICK_S
    if not isinstance(session.live.state.get("teaching"), dict):
        raise GuideError("the gateway's state holds no teaching summary: update rodfeed run")
    last_key: tuple[Any, ...] | None = None
    published_at = -1.0
    while True:
        if reader.done():
            reader.result()  # the connection's error
        await session.step()
        doc = session.snapshot()
        key = step_key(doc)
        now = loop.time()
        if key != last_key or now - published_at >= PUBLISH_PERIOD_S:
            await client.publish(f"{base}/commissioning", dumps(doc).encode(), qos=1, retain=True)
            published_at = now
        emit(doc, key != last_key)
        last_key = key
        if doc["verdict"] is not None:
            return doc
        await asyncio.sleep(TICK_S)


def run_commission(config: RodfeedConfig, options: GuideOptions) -> tuple[int, str | None]:
    """(exit status, the error line for stderr). Bad input raises BadInputError."""
    session = load(config, options)
    interactive = sys.stdout.isatty()
    console = Console()
    live: Live | None = None

    def emit(doc: dict[str, Any], new_step: bool) -> None:
        if live is not None:
            live.update(render(doc))  # every tick: the live distance moves
        elif new_step:
            print(dumps(doc, ensure_ascii=False), flush=True)

    async def main() -> dict[str, Any]:
        stop_enter = _watch_enter(session) if sys.stdin.isatty() or not options.auto else None
        try:
            return await _guide(session, emit)
        finally:
            if stop_enter is not None:
                stop_enter()

    try:
        if interactive:
            with Live(console=console, refresh_per_second=8) as live:
                doc = asyncio.run(main())
        else:
            doc = asyncio.run(main())
    except (MqttLinkError, GuideError) as exc:
        return 1, f"rodfeed commission: {exc}; start it again to resume where it was"
    line = doc["verdict"]["line"]
    if interactive:
        console.print(line)
    else:
        print(dumps({"verdict": doc["verdict"], "line": line}, ensure_ascii=False))
    return 0, None
