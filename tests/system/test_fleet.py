"""A fleet on one broker: 200 rigs replaying a real gateway's recorded stream
(tests/support/fleet.py) against one Mosquitto, and `rodfeed dashboard` as a process of
its own reading them all.

What must hold, whatever the machine's load: every rig listed, online, and updated in
the list as its state changes; a page on a rig is sent that rig's states and live
sensors; once the rigs stop, a page opened on any rig shows the newest state that rig
published, and the list shows its newest state name. How fast and at what cost (CPU,
page delay, coalesced updates) is benchmarks/bench_fleet.py's to print: on a loaded CI
machine a timed bound would fail for the machine's sake. The test prints them too.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiohttp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.dashboard.server import COALESCE_S
from tests.support import deadline
from tests.support.broker import Broker
from tests.support.dashboard_browser import browser, dashboard_config, dashboard_running
from tests.support.fleet import (
    DASHBOARD,
    Fleet,
    Judged,
    Seen,
    Template,
    Watch,
    cpu_seconds,
    iso,
    latest_states,
    quantile,
)
from tests.support.fleet_stream import Recorded, check, load

STREAM = load()
RIGS = 200
# Of the recording's five seconds: its start, a feed, a move; the rigs spread over it.
PLAY_S = 6.0
WATCHED = 4


@pytest.mark.timeout(120)
async def test_a_dashboard_lists_and_follows_200_rigs_on_one_broker(
    tmp_path: Path, broker: Broker
) -> None:
    async with Fleet(broker.host, broker.port, RIGS) as fleet:
        config = dashboard_config(tmp_path, broker, extra=DASHBOARD)
        async with (
            dashboard_running(config) as dashboard,
            aiohttp.ClientSession() as session,
            contextlib.AsyncExitStack() as pages,
        ):
            chosen = fleet.names[:: RIGS // WATCHED]
            watches = [
                await pages.enter_async_context(Watch(session, dashboard.url, rig, rigs=i == 0))
                for i, rig in enumerate(chosen)
            ]
            listing = watches[0]
            await listing.wait(
                lambda s: (
                    len(s.listed) == RIGS
                    and all(e["status"] == "online" and e["state"] for e in s.listed.values())
                ),
                30.0,
                f"{RIGS} rigs listed online with their retained state",
            )
            assert sorted(listing.seen.listed) == sorted(fleet.names)
            entries_before = len(listing.seen.entries)
            cpu_before, started = cpu_seconds(dashboard.pid), time.monotonic()
            since = time.time()
            await fleet.play(PLAY_S)
            cpu_s, wall_s = cpu_seconds(dashboard.pid) - cpu_before, time.monotonic() - started

            # The list followed every rig's changes of state, to its newest.
            def newest_listed(seen: Seen) -> bool:
                return all(
                    seen.listed[n]["state"] == fleet.records[n].last_state for n in fleet.names
                )

            await listing.wait(newest_listed, 20.0, "the list showing each rig's newest state")
            updated = {e["rig"] for _, e in listing.seen.entries[entries_before:]}
            assert updated == set(fleet.names), "rigs whose entry never changed in the list"

            # Each page was sent its rig's states and live sensors, to the newest.
            for w in watches:
                record = fleet.records[w.rig]
                for topic in ("state", "sensors"):
                    newest = record.section(topic)[-1][0]

                    def shows(seen: Seen, t: str = topic, m: str = newest) -> bool:
                        return bool(seen.markers[t]) and seen.markers[t][-1][0] == m

                    await w.wait(
                        shows,
                        20.0,
                        f"the page of {w.rig} showing its newest {topic} ({newest})",
                    )
                    own = {m for m, _ in record.markers[topic]}  # its topic's, not a state's
                    sent = [m for m, _ in w.seen.markers[topic] if m in own]
                    assert len(sent) > 1, f"{w.rig}: {topic} never updated live"
            judged = {
                topic: Judged.total(
                    Judged.of(
                        fleet.records[w.rig].section(topic),
                        w.seen.markers[topic],
                        2 * COALESCE_S,
                        since,
                    )
                    for w in watches
                )
                for topic in ("state", "sensors")
            }
            await pages.aclose()  # the pages closed: their places free for the check

            # Once the rigs stopped, a page opened on any rig shows its newest state.
            shown = await latest_states(session, dashboard.url, fleet.names)
    stale = {
        name: (shown[name].get("time"), fleet.records[name].markers["state"][-1][0])
        for name in fleet.names
        if shown[name].get("time") != fleet.records[name].markers["state"][-1][0]
    }
    assert not stale, f"rigs whose page shows an older state (shown, newest): {stale}"
    figures = {
        "rigs": RIGS,
        "messages_per_s": round(fleet.published / wall_s),
        "dashboard_cpu_percent": round(100 * cpu_s / wall_s, 1),
        "page_delay_ms_p95": {
            t: round(quantile(j.delays_s, 0.95) * 1e3) for t, j in judged.items()
        },
        "updates_published_seen_coalesced_missed": {
            t: (j.published, j.seen, j.coalesced, j.missed) for t, j in judged.items()
        },
    }
    print(json.dumps(figures))


@pytest.mark.timeout(120)
async def test_the_page_lists_200_rigs_and_shows_each_ones_newest_state(
    tmp_path: Path, broker: Broker, chromium: str
) -> None:
    from playwright.async_api import expect  # noqa: PLC0415

    expect.set_options(timeout=30_000)
    async with Fleet(broker.host, broker.port, RIGS) as fleet:
        config = dashboard_config(tmp_path, broker)
        async with dashboard_running(config) as dashboard, browser(chromium) as launched:
            page = await launched.new_page(viewport={"width": 1600, "height": 1000})
            await page.goto(f"{dashboard.url}#rig={fleet.names[7]}")
            await expect(page.locator(".rig-btn")).to_have_count(RIGS)
            await fleet.play(PLAY_S / 2)
            newest = {name: fleet.records[name].last_state for name in fleet.names}

            script = "bs => bs.map(b => [b.dataset.rig, b.querySelector('.sub').textContent])"
            until = time.monotonic() + 30.0
            while (shown := dict(await page.eval_on_selector_all(".rig-btn", script))) != newest:
                wrong = {n: (shown.get(n), s) for n, s in newest.items() if shown.get(n) != s}
                assert time.monotonic() < until, f"buttons (shown, newest): {wrong}"
                await asyncio.sleep(0.2)
            # The rig the page shows: its newest state, in words.
            await expect(page.locator("#state-word")).to_have_text(newest[fleet.names[7]] or "")
            # The sticky bar keeps to two rows of rigs (its list scrolls): 200 buttons had
            # covered the page they lead to.
            bar = await page.locator("header.bar").bounding_box()
            assert bar is not None
            assert bar["height"] < 140, bar
            # DASHBOARD_SCREENSHOTS=DIR: the page of a fleet, to look at (as the dashboard's
            # own screenshots, tests/gateway/dashboard/test_dashboard_http.py).
            if shots := os.environ.get("DASHBOARD_SCREENSHOTS"):
                await page.screenshot(path=str(Path(shots) / "dashboard-fleet-200.png"))


@pytest.mark.timeout(120)
async def test_a_sparkplug_host_sees_200_edge_nodes_born_and_their_seq_unbroken(
    broker: Broker,
) -> None:
    from tests.support.fleet_sparkplug import FleetHost, SparkplugFleet  # noqa: PLC0415

    async with FleetHost(broker.host, broker.port) as host:
        async with Fleet(broker.host, broker.port, RIGS) as fleet, SparkplugFleet(fleet) as edges:
            await host_sees(host, lambda n: n.births == 1, "every node born once")
            await fleet.play(PLAY_S)
            sent = {name: edge.seq for name, edge in edges.edges.items()}
            await host_sees(
                host,
                lambda n: n.data > 0 and n.seq == sent[n.name],
                "every node's last NDATA",
            )
        # A clean stop: each node's NDEATH, with the bdSeq of its birth.
        await host_sees(host, lambda n: n.deaths == 1, "every node's death")
    assert sorted(host.nodes) == sorted(fleet.names)
    assert host.faults() == dict.fromkeys(host.faults(), 0)
    assert all(n.births == 1 and n.deaths == 1 for n in host.nodes.values())
    delays = host.delays_s
    figures = {
        "edge_nodes": len(host.nodes),
        "ndata": sum(n.data for n in host.nodes.values()),
        "host_delay_ms_p95": round(quantile(delays, 0.95) * 1e3),
    }
    print(json.dumps(figures))


async def host_sees(host: Any, holds: Callable[[Any], bool], what: str) -> None:
    """Until every rig's node, as the host knows it, `holds` (a generous deadline)."""
    await deadline.eventually(
        lambda: len(host.nodes) == RIGS and all(holds(n) for n in host.nodes.values()),
        30.0,
        what,
        poll_s=0.05,
    )


def test_the_recorded_stream_is_what_a_gateway_publishes() -> None:
    assert check(STREAM) == []
    assert {m.topic for m in STREAM} == {"status", "state", "sensors", "events", "target"}
    assert [m.qos for m in STREAM if m.topic == "events"] == [1] * sum(
        m.topic == "events" for m in STREAM
    )
    assert all(m.retain for m in STREAM if m.topic in ("status", "state", "target"))
    assert not any(m.retain for m in STREAM if m.topic in ("sensors", "events"))
    # Held, fed one rod, moved on: every step of the feed is in it.
    kinds = [m.body()["event"] for m in STREAM if m.topic == "events"]
    for step in ("requested", "sent", "accepted", "placed"):
        assert step in kinds
    # What check refuses: a gap in the events' seq.
    events = [m for m in STREAM if m.topic == "events"]
    gap = tuple(m for m in STREAM if m is not events[1])
    assert any("seq" in problem for problem in check(gap))


@settings(max_examples=100, deadline=None)
@given(
    index=st.integers(min_value=0, max_value=len(STREAM) - 1),
    wall_s=st.floats(min_value=0, max_value=4e9, allow_nan=False),
    seq=st.integers(min_value=0, max_value=2**40),
)
def test_a_replayed_message_is_the_recorded_one_with_its_own_time_and_seq(
    index: int, wall_s: float, seq: int
) -> None:
    message: Recorded = STREAM[index]
    replayed = Template.of(message).render(iso(wall_s), seq)
    if message.topic == "status":
        assert replayed == message.payload
        return
    body, recorded = json.loads(replayed), message.body()
    assert body["time"] == iso(wall_s)
    expected = {**recorded, "time": iso(wall_s)}
    if message.topic == "events":
        expected["seq"] = seq
    assert body == expected
