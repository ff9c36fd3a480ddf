"""The metrics endpoint (interfaces §11): the named series, their values, real HTTP.

The running gateway's `/metrics` is tested in tests/system/test_daemon.py; here the series are
made from a source whose answers the test sets, and read back with prometheus-client's
own parser of the text format, over a real socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import aiohttp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from prometheus_client import CONTENT_TYPE_LATEST
from prometheus_client.parser import text_string_to_metric_families

from config import RodfeedConfig
from config.links import MetricsConfig
from drivers.can.canopen_frames import TpdoPosition
from drivers.can.encoders import EncoderTracker
from drivers.http import HttpEndpoint, HttpError
from gateway.service.state import RobotView, StateView, state_document
from gateway.shared.rig_values import GatewayState, RigValue, rig_values
from gateway.telemetry.metrics import LATENCY_BUCKETS_S, GatewayMetrics, MqttView
from tests.support.deadline import eventually


@dataclass
class Source:
    """The gateway's side of a scrape: its `state` document, made by the gateway's own
    `state_document` from what the test sets."""

    tracker: EncoderTracker
    values: tuple[RigValue, ...]
    now_s: float = 100.0
    state: GatewayState = GatewayState.DEGRADED
    frames: dict[str, int] = field(default_factory=dict)
    mqtt: MqttView | None = None
    last_feed: dict[str, Any] | None = None
    model: dict[str, Any] | None = None

    def metrics_document(self) -> Mapping[str, Any]:
        return state_document(
            StateView(
                state=self.state,
                why=("test",),
                time="2026-12-22T00:00:00+00:00",
                snapshot=self.tracker.snapshot(self.now_s),
                zeroed_at={},
                robot=RobotView(False, None, "no status telegram"),
                can={"bus": "active", "failure": None, "malformed_frames": 0},
                model=self.model,
                warnings={},
                last_feed=self.last_feed,
            )
        )

    def metrics_can_frames(self) -> Mapping[str, int]:
        return self.frames

    def metrics_mqtt(self) -> MqttView | None:
        return self.mqtt


def metrics_of(source: Source) -> GatewayMetrics:
    return GatewayMetrics(source, source.values)


def samples(metrics: GatewayMetrics) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    text = metrics.page().body.decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


@pytest.fixture
def source(config: RodfeedConfig) -> Source:
    return Source(EncoderTracker(config.can, config.sensors), rig_values(config))


def test_state_is_one_hot(source: Source) -> None:
    metrics = metrics_of(source)
    for state in GatewayState:
        source.state = state
        got = samples(metrics)
        values = {s.value: got[("rodfeed_state", (("state", s.value),))] for s in GatewayState}
        assert values == {s.value: float(s is state) for s in GatewayState}


def test_sensor_value_and_age_follow_the_pdos(config: RodfeedConfig, source: Source) -> None:
    metrics = metrics_of(source)
    assert not any(name == "rodfeed_sensor_position_meters" for name, _ in samples(metrics))
    lift, angle = config.sensors.lift, config.sensors.angle
    source.tracker.observe(TpdoPosition(lift.node_id, 2000, 99.75), 99.75)
    got = samples(metrics)
    # Base units, one per family: the lift's millimetres as metres.
    assert got[("rodfeed_sensor_position_meters", (("sensor", "lift"),))] == pytest.approx(
        lift.coefficient * 2000 / 1e3
    )
    assert got[("rodfeed_sensor_age_seconds", (("sensor", "lift"),))] == pytest.approx(0.25)
    # Nothing heard from the others: no value, no age (not 0, which would look fresh).
    assert ("rodfeed_sensor_angle_radians", (("sensor", "angle"),)) not in got
    source.tracker.observe(TpdoPosition(angle.node_id, 1000, 99.9), 99.9)
    got = samples(metrics)
    assert got[("rodfeed_sensor_angle_radians", (("sensor", "angle"),))] == pytest.approx(
        np.radians(angle.coefficient * 1000)
    )


def test_can_frames_and_mqtt(source: Source) -> None:
    metrics = metrics_of(source)
    source.frames = {"pdo": 120, "malformed": 3}
    got = samples(metrics)
    assert got[("rodfeed_can_frames_total", (("kind", "pdo"),))] == 120
    assert got[("rodfeed_can_frames_total", (("kind", "malformed"),))] == 3
    assert ("rodfeed_mqtt_connected", ()) not in got  # MQTT off: no series
    source.mqtt = MqttView(connected=False, buffered_events=7)
    got = samples(metrics)
    assert got[("rodfeed_mqtt_connected", ())] == 0
    assert got[("rodfeed_mqtt_buffered_events", ())] == 7


def test_plc_requests_count_by_command_and_outcome(source: Source) -> None:
    metrics = metrics_of(source)
    for _ in range(3):
        metrics.plc_request("feed", "placed")
    metrics.plc_request("feed", "busy")
    metrics.plc_request("abort", "aborted")
    got = samples(metrics)
    key = "rodfeed_plc_requests_total"
    assert got[(key, (("command", "feed"), ("outcome", "placed")))] == 3
    assert got[(key, (("command", "feed"), ("outcome", "busy")))] == 1
    assert got[(key, (("command", "abort"), ("outcome", "aborted")))] == 1


@given(st.lists(st.floats(0.0, 5.0), max_size=200))
def test_latency_histogram_counts_what_was_observed(
    config: RodfeedConfig, latencies_s: list[float]
) -> None:
    metrics = metrics_of(Source(EncoderTracker(config.can, config.sensors), rig_values(config)))
    for seconds in latencies_s:
        metrics.feed_latency(seconds)
    got = samples(metrics)
    name = "rodfeed_feed_latency_seconds"
    assert got[(name + "_count", ())] == len(latencies_s)
    assert got[(name + "_sum", ())] == pytest.approx(sum(latencies_s))
    observed = np.array(latencies_s)
    for bound in LATENCY_BUCKETS_S:
        le = (("le", str(bound)),)
        assert got[(name + "_bucket", le)] == np.count_nonzero(observed <= bound)
    assert got[(name + "_bucket", (("le", "+Inf"),))] == len(latencies_s)


async def _get(url: str) -> tuple[int, str, str]:
    async with aiohttp.ClientSession() as session, session.get(url) as response:
        return response.status, response.headers["Content-Type"], await response.text()


@pytest.mark.timeout(20)
async def test_served_over_http_in_the_text_format(source: Source) -> None:
    metrics = metrics_of(source)
    metrics.feed_latency(0.003)

    async with HttpEndpoint("127.0.0.1", 0, {"/metrics": metrics.page}) as endpoint:
        base = f"http://127.0.0.1:{endpoint.bound_port}"
        status, content_type, text = await _get(f"{base}/metrics")
        assert status == 200
        assert content_type == CONTENT_TYPE_LATEST
        names = {f.name for f in text_string_to_metric_families(text)}
        assert {"rodfeed_state", "rodfeed_feed_latency_seconds"} <= names
        # Only the pages it was given.
        assert (await _get(f"{base}/other"))[0] == 404
    # Closed: the port no longer answers.
    with pytest.raises(aiohttp.ClientConnectionError):
        await _get(f"{base}/metrics")


@pytest.mark.timeout(20)
async def test_a_port_in_use_is_a_clear_error(source: Source) -> None:
    async def scenario(port: int) -> None:
        endpoint = HttpEndpoint("127.0.0.1", port, {"/metrics": metrics_of(source).page})
        async with endpoint:
            pass

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(HttpError, match=f"cannot serve http://127.0.0.1:{port}"):
            await scenario(port)


# -- the listener's bounds (drivers.http): connections, idle time ----------------------------


def _closed(sock: socket.socket) -> bool:
    """Whether the server has closed `sock` (without waiting)."""
    sock.setblocking(False)
    try:
        return sock.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


async def _connect(sock: socket.socket, port: int) -> None:
    """Connect in the loop (the listener accepts while others wait); a handshake beyond a
    full backlog is the kernel's to retry, and may not end here."""
    sock.setblocking(False)
    with contextlib.suppress(OSError, TimeoutError):
        async with asyncio.timeout(5):
            await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))


def _descriptors() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.timeout(30)
async def test_a_crowd_of_idle_connections_leaves_room_for_a_scrape(source: Source) -> None:
    """More idle connections than the listener holds, from the scraper's own address:
    the scrape is answered, and the endpoint holds no more descriptors than its limit."""
    metrics = metrics_of(source)
    limit = 16  # [metrics] max_connections, as shipped (checked at the end)

    async with HttpEndpoint("127.0.0.1", 0, {"/metrics": metrics.page}) as endpoint:
        port = endpoint.bound_port
        idle = [socket.socket() for _ in range(100)]
        clients = _descriptors()  # the crowd's own sockets, not yet connected
        try:
            await asyncio.gather(*(_connect(sock, port) for sock in idle))
            await asyncio.sleep(0.5)
            status, _, text = await _get(f"http://127.0.0.1:{port}/metrics")
            assert status == 200
            assert "rodfeed_state" in text
            await asyncio.sleep(0.2)
            # What the process holds beyond the crowd is the listener's.
            assert _descriptors() - clients <= limit + 2
            assert len(endpoint.guard.connections) <= limit
            assert MetricsConfig().max_connections == limit
        finally:
            for sock in idle:
                sock.close()


@pytest.mark.timeout(90)
async def test_a_request_head_sent_a_byte_a_second_is_cut_off(source: Source) -> None:
    """Slowloris: at the shipped idle timeout (10 s) a connection whose request head never
    ends is closed, however steadily its bytes come."""
    metrics = metrics_of(source)
    head = b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"s" * 40

    async def scenario() -> int:
        async with HttpEndpoint("127.0.0.1", 0, {"/metrics": metrics.page}) as endpoint:
            reader, writer = await asyncio.open_connection("127.0.0.1", endpoint.bound_port)
            sent = 0
            try:
                for byte in head:
                    writer.write(bytes([byte]))
                    await writer.drain()
                    sent += 1
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(1.0):
                            if await reader.read(1) == b"":
                                return sent
            except ConnectionError:
                return sent
            finally:
                writer.close()
            return sent

    sent = await scenario()
    assert sent < len(head), "the request head was taken to its end, a byte a second"
    assert sent <= MetricsConfig().idle_timeout_s + 3


@pytest.mark.timeout(20)
async def test_a_request_body_that_does_not_come_is_cut_off(source: Source) -> None:
    from drivers.http import HttpLimits  # noqa: PLC0415

    metrics = metrics_of(source)
    limits = HttpLimits(idle_timeout_s=0.5)

    async with HttpEndpoint("127.0.0.1", 0, {"/metrics": metrics.page}, limits) as endpoint:
        reader, writer = await asyncio.open_connection("127.0.0.1", endpoint.bound_port)
        writer.write(b"GET /metrics HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\nabc")
        await writer.drain()
        async with asyncio.timeout(10):
            answer = await reader.read()
        writer.close()
    # Closed, with or without a 408 first; never the page.
    assert b"rodfeed_state" not in answer


@pytest.mark.timeout(30)
async def test_connections_in_a_request_are_never_closed_to_make_room() -> None:
    """Beyond the limit, idle connections are closed, never one that is in a request: with
    every other connection busy, the new one (idle) goes, and the busy ones finish."""
    from aiohttp import web  # noqa: PLC0415

    from drivers.http import ConnectionGuard, GuardedSite, HttpLimits, make_runner  # noqa: PLC0415

    release = asyncio.Event()

    async def slow(_request: web.Request) -> web.Response:
        await release.wait()
        return web.Response(text="done")

    guard = ConnectionGuard(HttpLimits(max_connections=2, max_connections_per_address=2), "t")
    app = web.Application(middlewares=[guard.middleware])
    app.router.add_get("/", slow)
    runner = make_runner(app, guard.limits)
    await runner.setup()
    site = GuardedSite(runner, "127.0.0.1", 0, guard)
    await site.start()
    port = runner.addresses[0][1]
    try:
        busy = [asyncio.create_task(_get_text(f"http://127.0.0.1:{port}/")) for _ in range(2)]
        await eventually(lambda: sum(c.busy for c in guard.connections) == 2, 5.0, "busy")
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        async with asyncio.timeout(5):
            assert await reader.read() == b""  # closed: the one not in a request
        writer.close()
        assert guard.evicted == 1
        assert all(c.busy for c in guard.connections)
        release.set()
        assert await asyncio.gather(*busy) == ["done", "done"]
    finally:
        await runner.cleanup()


async def _get_text(url: str) -> str:
    async with aiohttp.ClientSession() as session, session.get(url) as response:
        return await response.text()
