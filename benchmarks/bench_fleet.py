"""A fleet on one broker: N rigs replaying a real gateway's recorded stream against one
Mosquitto, watched by one `rodfeed dashboard` process (and, with ``--sparkplug``, by a
Sparkplug host application).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_fleet.py [--rigs 200] [--seconds 30]
        [--watch 4] [--sparkplug] [--profile FILE]

The rigs are tests/support/fleet.py's light publishers (one paho client per rig, its
own retained status and state, its will `offline`; the recording of
tests/fixtures/fleet/stream.jsonl looped, each rig from its own offset: state every
second and on its changes, sensors at 10 Hz, events with `seq`, a feed every 5 s). The
dashboard is started once the fleet is on the broker, as a control room's would be
after a restart; `--watch` pages (server-sent event streams) follow one rig each, the
first of them reading the list of rigs too. ``PYTHONPATH=.``: the dashboard process is
the `rodfeed` script, which imports the installed tree unless told otherwise.

Prints one JSON object:

* ``rigs``, ``messages_per_s`` (what the fleet published), ``listed_all_s`` (from the
  dashboard's first line on stdout to a page's list holding every rig);
* ``dashboard_cpu_percent``: the dashboard process's user + system time over the replay
  (``/proc/<pid>/stat``), in % of one core; ``broker_cpu_percent`` the broker's, and
  ``fleet_and_pages_cpu_percent`` this process's (publishers, pages, host);
* ``page_delay_ms``: published ``time`` → the page's chunk that carried it, p50/p95/max:
  the watched rigs' states and sensors, and every rig's change of state in the list;
* ``updates``: of those, how many the pages were sent, `coalesced` (a newer one of the
  same rig came within two coalescing times, 0.2 s: the page is sent the newest) and
  `missed` (dropped: never sent, nothing newer came);
* ``latest_shown``: after the replay a page opened on each rig in turn: `stale` rigs
  whose page shows an older state than the newest they published, `list_wrong` rigs
  whose entry in the list does not show their newest state;
* ``load_average_1m``: the machine's, before and after (other work inflates CPU);
* ``sparkplug`` (with ``--sparkplug``): the host's births, deaths, NDATA, faults (gaps
  in `seq`, data before a birth, unknown aliases, a death's wrong `bdSeq`) and delay
  (an NDATA's timestamp → the host reading it).

Asserts nothing (tests/system/test_fleet.py checks what must hold).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import aiohttp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.dashboard.server import COALESCE_S
from tests.support.broker import Broker
from tests.support.cli import RODFEED
from tests.support.dashboard_browser import dashboard_config, dashboard_running
from tests.support.fleet import (
    DASHBOARD,
    Fleet,
    Judged,
    Watch,
    cpu_seconds,
    latest_states,
    list_judged,
    quantile,
)


def _ms(values: list[float] | tuple[float, ...]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "max": None, "n": 0}
    return {
        "p50": round(quantile(values, 0.5) * 1e3, 1),
        "p95": round(quantile(values, 0.95) * 1e3, 1),
        "max": round(max(values) * 1e3, 1),
        "n": len(values),
    }


@dataclass(frozen=True)
class Options:
    rigs: int = 200
    seconds: float = 30.0
    watched: int = 4
    profile: Path | None = None
    sparkplug: bool = False


async def bench(options: Options) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        broker = Broker(root / "broker")
        broker.start()
        try:
            return await _with_broker(root, broker, options)
        finally:
            broker.kill()


def _judged(fleet: Fleet, watches: list[Watch], since: float) -> dict[str, Judged]:
    window_s = 2 * COALESCE_S  # what a page's send every 0.1 s (and its own time) may fold
    out = {
        topic: Judged.total(
            Judged.of(fleet.records[w.rig].section(topic), w.seen.markers[topic], window_s, since)
            for w in watches
        )
        for topic in ("state", "sensors")
    }
    entries = watches[0].seen.entries
    out["list"] = Judged.total(
        list_judged(
            fleet.records[name].changes,
            [(at, e) for at, e in entries if e["rig"] == name],
            window_s,
            since,
        )
        for name in fleet.names
    )
    return out


async def _with_broker(root: Path, broker: Broker, options: Options) -> dict[str, Any]:
    command = [RODFEED]
    if options.profile is not None:
        profiled = ["-m", "cProfile", "-o", str(options.profile), "-m", "gateway.cli"]
        command = [sys.executable, *profiled]
    async with contextlib.AsyncExitStack() as sparkplug:
        host = await _sparkplug_host(sparkplug, broker, options)
        figures = await _with_fleet(root, broker, options, command)
    if host is not None:
        figures["sparkplug"] = _host_figures(host)
    return figures


async def _sparkplug_host(
    stack: contextlib.AsyncExitStack, broker: Broker, options: Options
) -> Any:
    """With --sparkplug, the host application, subscribed before any node is born."""
    if not options.sparkplug:
        return None
    from tests.support.fleet_sparkplug import FleetHost  # noqa: PLC0415 - loads protobuf

    return await stack.enter_async_context(FleetHost(broker.host, broker.port))


def _host_figures(host: Any) -> dict[str, Any]:
    nodes = host.nodes.values()
    return {
        "edge_nodes": len(host.nodes),
        "births": sum(n.births for n in nodes),
        "deaths": sum(n.deaths for n in nodes),
        "ndata": sum(n.data for n in nodes),
        "faults": host.faults(),
        "host_delay_ms": _ms(host.delays_s),
    }


# Longer than a screen: one run in order (fleet, dashboard, pages, replay, checks), its
# figures read at the steps where they are true.
async def _with_fleet(
    root: Path, broker: Broker, options: Options, command: list[str]
) -> dict[str, Any]:
    async with (
        Fleet(broker.host, broker.port, options.rigs) as fleet,
        contextlib.AsyncExitStack() as edges,  # left first: each node's death, then the rigs'
    ):
        if options.sparkplug:
            from tests.support.fleet_sparkplug import SparkplugFleet  # noqa: PLC0415

            await edges.enter_async_context(SparkplugFleet(fleet))
        config = dashboard_config(root, broker, extra=DASHBOARD)
        async with (
            dashboard_running(config, command) as dashboard,
            aiohttp.ClientSession() as session,
            contextlib.AsyncExitStack() as pages,
        ):
            started = time.time()
            names = fleet.names
            step = max(1, len(names) // max(1, options.watched))
            watches = [
                await pages.enter_async_context(Watch(session, dashboard.url, rig, rigs=i == 0))
                for i, rig in enumerate(names[::step][: options.watched])
            ]
            listed = await watches[0].wait(
                lambda s: len(s.listed) >= options.rigs, 30.0, f"{options.rigs} rigs listed"
            )
            await asyncio.sleep(1.0)  # the retained messages read, the pages settled
            load0 = round(os.getloadavg()[0], 2)
            cpu0, wall0, sent0 = cpu_seconds(dashboard.pid), time.monotonic(), fleet.published
            own0, broker0 = time.process_time(), cpu_seconds(broker.pid or 0)
            since = time.time()
            await fleet.play(options.seconds)
            cpu1, wall1, sent1 = cpu_seconds(dashboard.pid), time.monotonic(), fleet.published
            own1, broker1 = time.process_time(), cpu_seconds(broker.pid or 0)
            await asyncio.sleep(1.0)  # what is on its way arrives
            await pages.aclose()
            shown = await latest_states(session, dashboard.url, names)
    judged = _judged(fleet, watches, since)
    stale = [n for n in names if shown[n].get("time") != fleet.records[n].markers["state"][-1][0]]
    listed_now = watches[0].seen.listed
    wrong = [n for n in names if listed_now[n].get("state") != fleet.records[n].last_state]
    wall = wall1 - wall0
    return {
        "rigs": options.rigs,
        "seconds": options.seconds,
        "messages_per_s": round((sent1 - sent0) / wall),
        "listed_all_s": round(listed - started, 3),
        "dashboard_cpu_percent": round(100 * (cpu1 - cpu0) / wall, 1),
        "broker_cpu_percent": round(100 * (broker1 - broker0) / wall, 1),
        "fleet_and_pages_cpu_percent": round(100 * (own1 - own0) / wall, 1),
        "page_delay_ms": {topic: _ms(j.delays_s) for topic, j in judged.items()},
        "updates": {
            topic: {
                "published": j.published,
                "seen": j.seen,
                "coalesced": j.coalesced,
                "missed": j.missed,
            }
            for topic, j in judged.items()
        },
        "watched_rigs": len(watches),
        # Other processes share the cores: a loaded machine inflates every CPU figure.
        "load_average_1m": {"before": load0, "after": round(os.getloadavg()[0], 2)},
        "latest_shown": {"rigs": len(shown), "stale": len(stale), "list_wrong": len(wrong)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rigs", type=int, default=200)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--watch", type=int, default=4, help="pages following one rig each")
    parser.add_argument("--profile", type=Path, help="run the dashboard under cProfile, to this")
    parser.add_argument(
        "--sparkplug", action="store_true", help="the rigs as Sparkplug edge nodes too, a host"
    )
    args = parser.parse_args()
    if args.watch < 1 or args.rigs < 1:
        parser.error("--rigs and --watch must be at least 1 (the first page reads the list)")
    figures = asyncio.run(
        bench(Options(args.rigs, args.seconds, args.watch, args.profile, args.sparkplug))
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
