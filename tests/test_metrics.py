"""The metrics endpoint (interfaces §11): the named series, their values, real HTTP.

The running gateway's `/metrics` is tested in tests/test_daemon.py; here the series are
made from a source whose answers the test sets, and read back with prometheus-client's
own parser of the text format, over a real socket.
"""

from __future__ import annotations

import socket
from collections.abc import Mapping
from dataclasses import dataclass, field

import aiohttp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from prometheus_client import CONTENT_TYPE_LATEST
from prometheus_client.parser import text_string_to_metric_families

from config import RodfeedConfig
from drivers.can.encoders import EncoderTracker, SensorSnapshot
from drivers.can.frames import TpdoPosition
from drivers.http import HttpEndpoint, HttpError
from gateway.metrics import LATENCY_BUCKETS_S, GatewayMetrics, MqttView
from gateway.state import GatewayState
from tests.deadline import run


@dataclass
class Source:
    tracker: EncoderTracker
    now_s: float = 100.0
    state: GatewayState = GatewayState.DEGRADED
    frames: dict[str, int] = field(default_factory=dict)
    mqtt: MqttView | None = None

    def metrics_state(self) -> GatewayState:
        return self.state

    def metrics_sensors(self) -> SensorSnapshot:
        return self.tracker.snapshot(self.now_s)

    def metrics_can_frames(self) -> Mapping[str, int]:
        return self.frames

    def metrics_mqtt(self) -> MqttView | None:
        return self.mqtt


def samples(metrics: GatewayMetrics) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    text = metrics.page().body.decode()
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


@pytest.fixture
def source(config: RodfeedConfig) -> Source:
    return Source(EncoderTracker(config.can, config.sensors))


def test_state_is_one_hot(source: Source) -> None:
    metrics = GatewayMetrics(source)
    for state in GatewayState:
        source.state = state
        got = samples(metrics)
        values = {s.value: got[("rodfeed_state", (("state", s.value),))] for s in GatewayState}
        assert values == {s.value: float(s is state) for s in GatewayState}


def test_sensor_value_and_age_follow_the_pdos(config: RodfeedConfig, source: Source) -> None:
    metrics = GatewayMetrics(source)
    assert not any(name == "rodfeed_sensor_value" for name, _ in samples(metrics))
    lift = config.sensors.lift
    source.tracker.observe(TpdoPosition(lift.node_id, 2000, 99.75), 99.75)
    got = samples(metrics)
    assert got[("rodfeed_sensor_value", (("sensor", "lift"),))] == pytest.approx(
        lift.coefficient * 2000
    )
    assert got[("rodfeed_sensor_age_seconds", (("sensor", "lift"),))] == pytest.approx(0.25)
    # Nothing heard from the others: no value, no age (not 0, which would look fresh).
    assert ("rodfeed_sensor_value", (("sensor", "angle"),)) not in got


def test_can_frames_and_mqtt(source: Source) -> None:
    metrics = GatewayMetrics(source)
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
    metrics = GatewayMetrics(source)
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
    metrics = GatewayMetrics(Source(EncoderTracker(config.can, config.sensors)))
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


def test_served_over_http_in_the_text_format(source: Source) -> None:
    metrics = GatewayMetrics(source)
    metrics.feed_latency(0.003)

    async def scenario() -> None:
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

    run(scenario(), 20.0)


def test_a_port_in_use_is_a_clear_error(source: Source) -> None:
    async def scenario(port: int) -> None:
        endpoint = HttpEndpoint("127.0.0.1", port, {"/metrics": GatewayMetrics(source).page})
        async with endpoint:
            pass

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(HttpError, match=f"cannot serve http://127.0.0.1:{port}"):
            run(scenario(port), 20.0)
