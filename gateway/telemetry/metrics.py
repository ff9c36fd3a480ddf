"""The daemon's Prometheus series (interfaces §11), in a registry of the gateway's own.

What is a state (the gateway's state, the sensors, the CAN frame counts, the MQTT link)
is read when `/metrics` is asked for, from a `MetricsSource`, in the event loop
(`drivers.http`): nothing is copied or updated while nobody scrapes. What happens (a
PLC request ends, a target is written) is counted as it happens, in prometheus-client's
own Counter and Histogram.

    rodfeed_state{state}                       1 for the current state, 0 for the others
    rodfeed_sensor_value{sensor}               corrected value, mm or ° (absent: none yet)
    rodfeed_sensor_age_seconds{sensor}         since the last position PDO
    rodfeed_can_frames_total{kind}             frames received, by kind
    rodfeed_plc_requests_total{command,outcome} PLC requests by their last answer
    rodfeed_feed_latency_seconds               request frame to mailbox write (histogram)
    rodfeed_mqtt_connected                     1 connected, 0 not (absent: MQTT off)
    rodfeed_mqtt_buffered_events               events held for the broker
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.exposition import generate_latest

from drivers.can.encoders import SensorSnapshot
from drivers.http import Page
from gateway.service.state import GatewayState

# Request to write is ~2-5 ms on the rig's PC (benchmarks/bench_gateway.py); the
# buckets resolve that, and a slow robot link up to its connect timeout.
LATENCY_BUCKETS_S = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.02,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
)


@dataclass(frozen=True)
class MqttView:
    connected: bool
    buffered_events: int


class MetricsSource(Protocol):
    """What the gateway shows at a scrape (gateway.service.Gateway)."""

    def metrics_state(self) -> GatewayState: ...

    def metrics_sensors(self) -> SensorSnapshot: ...

    def metrics_can_frames(self) -> Mapping[str, int]: ...

    def metrics_mqtt(self) -> MqttView | None: ...


class _StateCollector:
    """The series read from the source at each scrape."""

    def __init__(self, source: MetricsSource) -> None:
        self._source = source

    def collect(self) -> Iterator[Metric]:
        source = self._source
        state = GaugeMetricFamily(
            "rodfeed_state", "The gateway's state: 1 for the current one", labels=["state"]
        )
        current = source.metrics_state()
        for each in GatewayState:
            state.add_metric([each.value], 1.0 if each is current else 0.0)
        yield state

        value = GaugeMetricFamily(
            "rodfeed_sensor_value", "Corrected sensor value, mm or degrees", labels=["sensor"]
        )
        age = GaugeMetricFamily(
            "rodfeed_sensor_age_seconds",
            "Seconds since the sensor's last position PDO",
            labels=["sensor"],
        )
        for reading in source.metrics_sensors().readings:
            if reading.value is not None:
                value.add_metric([reading.name], reading.value)
            if reading.age_ms is not None:
                age.add_metric([reading.name], reading.age_ms / 1e3)
        yield value
        yield age

        frames = CounterMetricFamily(
            "rodfeed_can_frames", "CAN frames received, by kind", labels=["kind"]
        )
        for kind, count in sorted(source.metrics_can_frames().items()):
            frames.add_metric([kind], float(count))
        yield frames

        mqtt = source.metrics_mqtt()
        connected = GaugeMetricFamily(
            "rodfeed_mqtt_connected", "1 when connected to the MQTT broker"
        )
        buffered = GaugeMetricFamily(
            "rodfeed_mqtt_buffered_events", "Events held until the broker takes them"
        )
        if mqtt is not None:
            connected.add_metric([], 1.0 if mqtt.connected else 0.0)
            buffered.add_metric([], float(mqtt.buffered_events))
        yield connected
        yield buffered


class GatewayMetrics:
    """The registry of one gateway; `page()` is what `/metrics` serves."""

    def __init__(self, source: MetricsSource) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_StateCollector(source))
        self._requests = Counter(
            "rodfeed_plc_requests",
            "PLC requests, by command and the outcome of their last answer",
            ["command", "outcome"],
            registry=self.registry,
        )
        self._latency = Histogram(
            "rodfeed_feed_latency_seconds",
            "Seconds from a feed or unload request frame to the mailbox write",
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )

    def plc_request(self, command: str, outcome: str) -> None:
        self._requests.labels(command=command, outcome=outcome).inc()

    def feed_latency(self, seconds: float) -> None:
        self._latency.observe(seconds)

    def page(self) -> Page:
        return Page(generate_latest(self.registry), CONTENT_TYPE_LATEST)
