"""The daemon's Prometheus series (interfaces §11), in a registry of the gateway's own.

The rig's values are the families of its description (`gateway.shared.rig_values`:
one family per entry's `metric`, named in base units as Prometheus' naming guide asks,
one unit per family), read when `/metrics` is asked for from the ``state`` document a
`MetricsSource` gives, in the event loop (`drivers.http`): nothing is copied or updated
while nobody scrapes. Numbers are gauges (converted to the base unit: mm → metres, ° →
radians, ms → seconds); booleans are 0/1; an enumeration is a state set (one series per
option, 1 for the current one); texts are the labels of an ``_info`` family. A value
that is absent (no PDO yet, no telegram) has no series, never a 0 that would look real.
For example::

    rodfeed_state{state}                        1 for the current state, 0 for the others
    rodfeed_sensor_position_meters{sensor}      the lift and translation sensors
    rodfeed_sensor_angle_radians{sensor}        the platform angle
    rodfeed_sensor_age_seconds{sensor}          since the last position PDO

What happens (a PLC request ends, a target is written, a frame comes) is counted as it
happens, in prometheus-client's own Counter and Histogram: the service's series
(`SERVICE_SERIES`: frames by kind, PLC requests, the feed latency, the MQTT link).
docs/interfaces.md lists every family.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    Metric,
)
from prometheus_client.exposition import generate_latest

from drivers.http import Page
from gateway.shared.rig_values import (
    SERVICE_SERIES,
    Kind,
    RigValue,
    metric_families,
    raw,
    read,
)

_SERIES = {series.name: series for series in SERVICE_SERIES}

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

    def metrics_document(self) -> Mapping[str, Any]:
        """The ``state`` document now (at full precision)."""

    def metrics_can_frames(self) -> Mapping[str, int]: ...

    def metrics_mqtt(self) -> MqttView | None: ...


def _labels(entries: list[RigValue]) -> list[str]:
    return [key for key, _ in entries[0].metric.labels] if entries[0].metric else []


def _family(name: str, entries: list[RigValue], document: Mapping[str, Any]) -> Metric:
    """One family of the rig's values, from the document."""
    first = entries[0]
    assert first.metric is not None
    help_text = first.metric.help or first.description
    labels = _labels(entries)
    if first.kind is Kind.TEXT:
        info = InfoMetricFamily(name.removesuffix("_info"), help_text)
        if all(raw(document, v) is not None for v in entries):
            info.add_metric([], {v.segments[-1]: read(document, v) for v in entries})
        return info
    if first.kind is Kind.ENUM:
        # A state set as a gauge whose label is named as the entry (`state`, `health`):
        # prometheus-client's StateSet would name it after the family in the text format.
        states = GaugeMetricFamily(name, help_text, labels=[*labels, first.segments[-1]])
        for value in entries:
            current = read(document, value)
            if current is not None:
                own = [v for _, v in value.metric.labels] if value.metric else []
                for option in value.options:
                    states.add_metric([*own, option], 1.0 if option == current else 0.0)
        return states
    gauge = GaugeMetricFamily(name, help_text, labels=labels)
    for value in entries:
        got = read(document, value)
        if got is None:
            continue
        number = float(got)
        if value.unit is not None:
            number *= value.unit.to_base
        if math.isfinite(number):
            gauge.add_metric([v for _, v in value.metric.labels] if value.metric else [], number)
    return gauge


class _StateCollector:
    """The series read from the source at each scrape."""

    def __init__(self, source: MetricsSource, values: tuple[RigValue, ...]) -> None:
        self._source = source
        self._families = metric_families(values)

    def collect(self) -> Iterator[Metric]:
        source = self._source
        document = source.metrics_document()
        for name, entries in self._families.items():
            yield _family(name, entries, document)

        frames = CounterMetricFamily(
            _SERIES["rodfeed_can_frames_total"].name.removesuffix("_total"),
            _SERIES["rodfeed_can_frames_total"].help,
            labels=list(_SERIES["rodfeed_can_frames_total"].labels),
        )
        for kind, count in sorted(source.metrics_can_frames().items()):
            frames.add_metric([kind], float(count))
        yield frames

        mqtt = source.metrics_mqtt()
        connected = GaugeMetricFamily(
            "rodfeed_mqtt_connected", _SERIES["rodfeed_mqtt_connected"].help
        )
        buffered = GaugeMetricFamily(
            "rodfeed_mqtt_buffered_events", _SERIES["rodfeed_mqtt_buffered_events"].help
        )
        if mqtt is not None:
            connected.add_metric([], 1.0 if mqtt.connected else 0.0)
            buffered.add_metric([], float(mqtt.buffered_events))
        yield connected
        yield buffered


class GatewayMetrics:
    """The registry of one gateway; `page()` is what `/metrics` serves."""

    def __init__(self, source: MetricsSource, values: tuple[RigValue, ...]) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_StateCollector(source, values))
        requests = _SERIES["rodfeed_plc_requests_total"]
        self._requests = Counter(
            requests.name.removesuffix("_total"),
            requests.help,
            list(requests.labels),
            registry=self.registry,
        )
        latency = _SERIES["rodfeed_feed_latency_seconds"]
        self._latency = Histogram(
            latency.name,
            latency.help,
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )

    def plc_request(self, command: str, outcome: str) -> None:
        self._requests.labels(command=command, outcome=outcome).inc()

    def feed_latency(self, seconds: float) -> None:
        self._latency.observe(seconds)

    def page(self) -> Page:
        return Page(generate_latest(self.registry), CONTENT_TYPE_LATEST)
