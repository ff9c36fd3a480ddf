"""`drivers.sparkplug.edge.SparkplugEdge` against a real Mosquitto (tests/support/broker.py).

The host is a paho client whose messages are read with the generated protobuf class
(tests/support/sparkplug_host.py), not with the edge's own code. Each test runs in an
event loop of its own and every wait is bounded.
"""

from __future__ import annotations

import asyncio
import json
import logging
import random
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from config.links import SparkplugConfig
from drivers.mqtt.errors import TlsFailure
from drivers.sparkplug import sparkplug_b_pb2 as pb
from drivers.sparkplug.edge import MAX_DATA_BYTES, MAX_TEXT_CHARS, SparkplugEdge
from drivers.sparkplug.errors import SparkplugConfigError, SparkplugConnectError
from drivers.sparkplug.payloads import Datatype, MetricSpec, Refusal, Write
from tests.support import deadline
from tests.support.broker import Broker, BrokerFactory, BrokerTls
from tests.support.certs import CertificateAuthority
from tests.support.paths import ROOT
from tests.support.sparkplug_host import NODE, SparkplugHost, edge_config, topic, value_of

pytestmark = pytest.mark.timeout(deadline.LINK_DEADLINE_S * 2)

LIFT = MetricSpec("sensors/lift/value", Datatype.DOUBLE, unit="mm", low=0.0, high=2400.0)
ANGLE = MetricSpec("sensors/angle/value", Datatype.DOUBLE, unit="°", low=-30.0, high=30.0)
COUNT = MetricSpec("sensors/lift/count", Datatype.INT64)
TICKS = MetricSpec("ticks", Datatype.UINT32)
READY = MetricSpec("robot/ready", Datatype.BOOLEAN)
STATE = MetricSpec("gateway/state", Datatype.STRING, description="the gateway's state")
FEED = MetricSpec("Command/feed", Datatype.STRING, writable=True)
METRICS = (LIFT, ANGLE, COUNT, TICKS, READY, STATE, FEED)
PRIMARY = "scada"


def make_edge(
    broker: Broker, metrics: tuple[MetricSpec, ...] = METRICS, **config: Any
) -> SparkplugEdge:
    options = {
        k: config.pop(k) for k in ("backoff_initial_s", "backoff_max_s", "rng") if k in config
    }
    options.setdefault("backoff_initial_s", 0.05)
    options.setdefault("backoff_max_s", 0.4)
    return SparkplugEdge(edge_config(broker, **config), NODE, metrics, timeout_s=2.0, **options)


async def until(predicate: Any, what: str, timeout_s: float = 10.0) -> None:
    await deadline.eventually(predicate, timeout_s, what, poll_s=0.01)


# -- birth -----------------------------------------------------------------------------------


async def test_the_birth_names_every_metric_with_datatype_alias_and_unit(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            edge.update({LIFT.name: 812.5, COUNT.name: -4, READY.name: True, STATE.name: "ready"})
            (born,) = await host.wait("NBIRTH")
    assert born.message.retain is False
    assert born.message.qos == 0
    assert born.payload.seq == 0
    assert born.payload.HasField("timestamp")
    metrics = born.metrics()
    assert list(metrics) == ["bdSeq", "Node Control/Rebirth", *(m.name for m in METRICS)]
    assert len({m.alias for m in born.payload.metrics}) == len(born.payload.metrics)
    assert all(m.HasField("alias") and m.HasField("timestamp") for m in born.payload.metrics)
    expected_types = {
        "bdSeq": pb.Int64,
        "Node Control/Rebirth": pb.Boolean,
        LIFT.name: pb.Double,
        ANGLE.name: pb.Double,
        COUNT.name: pb.Int64,
        TICKS.name: pb.UInt32,
        READY.name: pb.Boolean,
        STATE.name: pb.String,
        FEED.name: pb.String,
    }
    assert {name: m.datatype for name, m in metrics.items()} == expected_types
    units = {
        name: dict(
            zip(m.properties.keys, (v.string_value for v in m.properties.values), strict=True)
        ).get("engUnit")
        for name, m in metrics.items()
    }
    assert units[LIFT.name] == "mm"
    assert units[ANGLE.name] == "°"
    assert units[COUNT.name] is None
    lift = metrics[LIFT.name]
    ranges = dict(zip(lift.properties.keys, lift.properties.values, strict=True))
    assert (ranges["engLow"].double_value, ranges["engHigh"].double_value) == (0.0, 2400.0)
    assert value_of(metrics[LIFT.name]) == 812.5
    assert value_of(metrics[COUNT.name]) == 2**64 - 4  # Int64, two's complement
    assert value_of(metrics[READY.name]) is True
    assert value_of(metrics[STATE.name]) == "ready"
    assert value_of(metrics[ANGLE.name]) is None  # not known yet: null
    assert value_of(metrics["Node Control/Rebirth"]) is False
    assert born.bdseq() == 0


async def test_a_clean_stop_publishes_the_ndeath_of_the_births_bdseq(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker):
            (born,) = await host.wait("NBIRTH")
        (dead,) = await host.wait("NDEATH")
    assert dead.message.qos == 1
    assert dead.message.retain is False
    assert not dead.payload.HasField("seq")
    assert [m.name for m in dead.payload.metrics] == ["bdSeq"]
    assert dead.bdseq() == born.bdseq()


# -- data by exception -------------------------------------------------------------------


async def test_data_by_exception_with_seq_wrapping_past_255(broker: Broker) -> None:
    updates = 300
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            edge.update({LIFT.name: 0.0, READY.name: False})
            await host.wait("NBIRTH")
            for n in range(1, updates + 1):
                edge.update({LIFT.name: float(n), READY.name: False})  # READY unchanged
                # One NDATA each (not coalesced), so that seq goes round.
                await host.wait("NDATA", count=n)
            edge.update({LIFT.name: float(updates)})  # unchanged: nothing
            edge.update({READY.name: True})
            data = await host.wait("NDATA", count=updates + 1)
    seqs = [d.payload.seq for d in data]
    assert seqs == [(n + 1) % 256 for n in range(updates + 1)]
    assert 0 in seqs[250:]  # it wrapped
    lift_alias = 3  # bdSeq, Rebirth, then the table's order
    values = [value_of(m) for d in data[:updates] for m in d.payload.metrics]
    assert values == [float(n) for n in range(1, updates + 1)]
    assert all(
        [m.alias for m in d.payload.metrics] == [lift_alias] and not d.payload.metrics[0].name
        for d in data[:updates]
    )
    (last,) = data[updates].payload.metrics
    assert last.alias == 7
    assert last.boolean_value is True
    assert all(not m.HasField("datatype") for d in data for m in d.payload.metrics)


async def test_changes_made_fast_all_arrive_in_order(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            await host.wait("NBIRTH")
            for n in range(1, 1001):
                edge.update({TICKS.name: n})
            await until(
                lambda: sum(len(d.payload.metrics) for d in host.seen("NDATA")) >= 1000, "all"
            )
            data = host.seen("NDATA")
    got = [value_of(m) for d in data for m in d.payload.metrics]
    assert got == list(range(1, 1001))
    assert [d.payload.seq for d in data] == [(n + 1) % 256 for n in range(len(data))]


# -- rebirth -----------------------------------------------------------------------------


async def test_a_rebirth_command_gets_a_new_birth_with_seq_zero(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            edge.update({LIFT.name: 1.0})
            (first,) = await host.wait("NBIRTH")
            edge.update({LIFT.name: 2.0})
            await host.wait("NDATA")
            host.rebirth()
            births = await host.wait("NBIRTH", count=2)
            edge.update({LIFT.name: 3.0})
            data = await host.wait("NDATA", count=2)
    second = births[1]
    assert second.payload.seq == 0
    assert second.bdseq() == first.bdseq()  # the same session
    assert value_of(second.metrics()[LIFT.name]) == 2.0  # the current values
    assert data[-1].payload.seq == 1  # counted again from the birth


async def test_rebirth_false_or_by_alias_does_what_it_says(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            (born,) = await host.wait("NBIRTH")
            rebirth_alias = born.metrics()["Node Control/Rebirth"].alias
            host.command({"alias": rebirth_alias, "boolean_value": False})
            host.command({"alias": rebirth_alias, "boolean_value": True})
            await host.wait("NBIRTH", count=2)
            assert edge.births == 2


# -- the broker and the process going away -------------------------------------------------


async def test_a_broker_restart_gives_a_new_bdseq_and_a_new_birth(broker: Broker) -> None:
    async with make_edge(broker) as edge:
        edge.update({LIFT.name: 5.0})
        with SparkplugHost(broker) as host:
            (first,) = await host.wait("NBIRTH")
        broker.restart()
        await until(lambda: edge.births == 2, "a birth after the restart")
        assert edge.reconnects >= 1
        with SparkplugHost(broker) as host:
            # The host of the new broker asks for a birth (it may have missed the first).
            host.rebirth()
            births = await host.wait("NBIRTH", where=lambda s: s.bdseq() == edge.bdseq)
            edge.update({LIFT.name: 6.0})
            data = await host.wait("NDATA")
    assert edge.bdseq is not None
    assert edge.bdseq != first.bdseq()
    assert births[-1].payload.seq == 0
    assert value_of(births[-1].metrics()[LIFT.name]) == 5.0
    assert data[-1].payload.seq == 1


async def test_a_killed_edge_process_dies_with_the_ndeath_of_its_birth(broker: Broker) -> None:
    with SparkplugHost(broker, node="killed") as host:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tests.support.sparkplug_edge",
                broker.host,
                str(broker.port),
                "killed",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            (born,) = await host.wait("NBIRTH", timeout_s=20.0)
            assert not host.seen("NDEATH")
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=10)
            (dead,) = await host.wait("NDEATH")
        finally:
            process.kill()
            process.wait(timeout=10)
            assert process.stdout is not None
            process.stdout.close()
        # Not retained: a host subscribing now is told nothing of the node. (Retained
        # messages come right after the subscription: the marker's arrival says they did.)
        host.observer.publish("spBv1.0/marker", b"m", retain=True)
        with SparkplugHost(broker, node="killed") as late:
            await late.observer.wait_topic("spBv1.0/marker")
            assert late.seen() == []
        host.observer.publish("spBv1.0/marker", b"", retain=True)
    # Delivered by the broker: the will registered at CONNECT, with the birth's bdSeq.
    assert dead.bdseq() == born.bdseq()
    assert not dead.payload.HasField("seq")


async def test_a_restart_with_the_same_client_id_sends_the_old_ndeath_before_the_birth(
    broker: Broker,
) -> None:
    # A restarted node counts bdSeq from 0 again: the broker must end the dead session
    # (its NDEATH, bdSeq 0) before the new one's NBIRTH (bdSeq 0 too), or a host would
    # take the late NDEATH for the new birth's.
    with SparkplugHost(broker, node="killed") as host:
        first = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tests.support.sparkplug_edge",
                broker.host,
                str(broker.port),
                "killed",
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
        try:
            await host.wait("NBIRTH", timeout_s=20.0)
            first.send_signal(signal.SIGSTOP)  # silent: its socket stays open
            second = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "tests.support.sparkplug_edge",
                    broker.host,
                    str(broker.port),
                    "killed",
                ],
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
            )
            try:
                await host.wait("NBIRTH", count=2, timeout_s=20.0)
                await host.wait("NDEATH")
            finally:
                second.kill()
                second.wait(timeout=10)
        finally:
            first.kill()
            first.wait(timeout=10)
        kinds = [s.kind for s in host.seen() if s.kind in ("NBIRTH", "NDEATH")][:3]
    assert kinds == ["NBIRTH", "NDEATH", "NBIRTH"]


# -- the primary host's STATE ------------------------------------------------------------


async def test_no_birth_until_the_primary_host_is_online_and_a_new_one_when_it_returns(
    broker: Broker,
) -> None:
    with SparkplugHost(broker) as host:
        host.state(PRIMARY, False, 1000)
        async with make_edge(broker, primary_host_id=PRIMARY) as edge:
            edge.update({LIFT.name: 1.0})
            await until(lambda: edge.connected and edge.host_online is False, "offline seen")
            # A STATE that is none, and one older than the last: both ignored; once the
            # edge has counted them, it has read all before them.
            host.state(PRIMARY, True, 0, raw=b"ONLINE")
            host.state(PRIMARY, True, 999)
            await until(lambda: edge.refused == 2, "the two ignored")
            assert edge.births == 0
            assert not host.seen("NBIRTH")

            host.state(PRIMARY, True, 2000)
            (born,) = await host.wait("NBIRTH")
            first_bdseq = born.bdseq()

            # An old session's will, delivered late: older than the online, ignored.
            host.state(PRIMARY, False, 1500)
            host.state(PRIMARY, True, 0, raw=b"{}")
            await until(lambda: edge.refused == 4, "the late will ignored")
            assert edge.born
            assert edge.bdseq == first_bdseq

            # The host goes away: NDEATH, disconnect, and wait for it again.
            host.state(PRIMARY, False, 2000)
            (dead,) = await host.wait("NDEATH")
            assert dead.bdseq() == first_bdseq
            await until(lambda: edge.connected and edge.bdseq != first_bdseq, "a new session")
            await until(lambda: edge.host_online is False, "the retained offline read")
            assert edge.births == 1

            # It comes back: a new birth, of the new session.
            host.state(PRIMARY, True, 3000)
            births = await host.wait("NBIRTH", count=2)
    assert births[1].bdseq() == edge.bdseq
    assert births[1].bdseq() != first_bdseq
    assert births[1].payload.seq == 0


async def test_a_newer_online_while_born_gets_a_rebirth(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        host.state(PRIMARY, True, 1000)
        async with make_edge(broker, primary_host_id=PRIMARY) as edge:
            await host.wait("NBIRTH")
            host.state(PRIMARY, True, 1000)  # the same again: nothing new
            host.state(PRIMARY, True, 5000)  # a host that restarted without its will
            births = await host.wait("NBIRTH", count=2)
            assert edge.births == 2
    assert births[1].bdseq() == births[0].bdseq()


async def test_without_a_retained_state_the_edge_waits(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker, primary_host_id=PRIMARY) as edge:
            await until(lambda: edge.connected, "connected")
            host.state(PRIMARY, True, 0, raw=b"not json")
            await until(lambda: edge.refused == 1, "the STATE read")
            assert edge.births == 0
            host.state(PRIMARY, True, 10)
            await host.wait("NBIRTH")


# -- writes over NCMD ----------------------------------------------------------------------


async def next_write(edge: SparkplugEdge, timeout_s: float = 5.0) -> Write | Refusal:
    async with asyncio.timeout(timeout_s):
        async for item in edge.writes():
            return item
    raise AssertionError("writes() ended")


async def test_a_write_to_a_writable_metric_comes_out_of_writes(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            (born,) = await host.wait("NBIRTH")
            host.command({"alias": born.metrics()[FEED.name].alias, "string_value": '{"id": 7}'})
            assert await next_write(edge) == Write(FEED, '{"id": 7}')
            host.command({"name": FEED.name, "long_value": 3})
            refusal = await next_write(edge)
    assert isinstance(refusal, Refusal)
    assert refusal.metric == FEED
    assert "carries long_value" in refusal.reason


async def test_hostile_commands_and_states_never_stop_the_session(
    broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="drivers.sparkplug")
    with SparkplugHost(broker) as host:
        host.state(PRIMARY, True, 1)
        async with make_edge(broker, primary_host_id=PRIMARY) as edge:
            (born,) = await host.wait("NBIRTH")
            hostile: list[bytes] = [
                b"",
                b"not protobuf \xff\xfe",
                b"\x12" * 5000,
                b"\x00" * 300_000,  # huge
                pb.Payload(
                    metrics=[pb.Payload.Metric(name="nope", boolean_value=True)]
                ).SerializeToString(),
                pb.Payload(
                    metrics=[pb.Payload.Metric(alias=10**12, boolean_value=True)]
                ).SerializeToString(),
                pb.Payload(
                    metrics=[pb.Payload.Metric(name=LIFT.name, double_value=1.0)]
                ).SerializeToString(),
                pb.Payload(
                    metrics=[pb.Payload.Metric(name="Node Control/Rebirth", string_value="yes")]
                ).SerializeToString(),
                pb.Payload(
                    metrics=[pb.Payload.Metric(name=FEED.name, is_null=True)]
                ).SerializeToString(),
            ]
            for raw in hostile:
                host.command(raw=raw)
            host.command(raw=born.payload.SerializeToString(), retain=True)  # retained
            host.observer.publish(topic("NCMD"), b"", retain=True)  # clear it again
            for n in range(500):  # a flood
                host.command({"name": f"junk/{n}", "boolean_value": True})
            states = [
                b"\xff",
                b"[" * 50_000,
                json.dumps({"online": True, "timestamp": -5}).encode(),
            ]
            for raw in states:
                host.state(PRIMARY, True, 0, raw=raw)
            host.state(PRIMARY, True, 1)  # the retained one back
            host.rebirth()
            await host.wait("NBIRTH", count=2, timeout_s=20.0)
            edge.update({LIFT.name: 9.0})
            (data,) = await host.wait("NDATA")
            assert edge.connections == 1  # never dropped
            assert edge.refused >= len(hostile) + 500
    assert value_of(data.payload.metrics[0]) == 9.0
    # Said, not a line per message.
    refused_lines = [r for r in caplog.records if "NCMD refused" in r.getMessage()]
    assert 1 <= len(refused_lines) <= 3


async def test_too_many_pending_writes_are_refused_not_queued(broker: Broker) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            await host.wait("NBIRTH")
            for n in range(40):
                host.command({"name": FEED.name, "string_value": f'{{"id": {n}}}'})
            await until(lambda: edge.refused >= 40 - 32, "the queue full")
            got = []
            for _ in range(32):
                got.append(await next_write(edge))
    assert [w.value for w in got if isinstance(w, Write)] == [f'{{"id": {n}}}' for n in range(32)]


# -- credentials, TLS, configuration -----------------------------------------------------


async def test_a_password_file_logs_in(broker_factory: BrokerFactory, tmp_path: Path) -> None:
    broker = broker_factory(credentials=("node", "s3cret-pass"))
    secret = tmp_path / "password"
    secret.write_text("s3cret-pass\n")
    with SparkplugHost(broker) as host:
        async with make_edge(broker, username="node", password_file=str(secret)) as edge:
            await host.wait("NBIRTH")
            assert edge.last_error is None


async def test_a_wrong_password_is_a_connect_error_kept_and_retried(
    broker_factory: BrokerFactory, tmp_path: Path
) -> None:
    broker = broker_factory(credentials=("node", "s3cret-pass"))
    secret = tmp_path / "password"
    secret.write_text("wrong")
    async with make_edge(broker, username="node", password_file=str(secret)) as edge:
        await until(
            lambda: edge.last_error is not None and len(edge.recent_backoffs_s) >= 2, "retried"
        )
        assert isinstance(edge.last_error, SparkplugConnectError)
        assert not edge.connected
        assert edge.stats().last_error is not None


@pytest.mark.parametrize(
    ("config", "why"),
    [
        ({"username": "u", "password_file": "/nonexistent/password"}, "password_file"),
        ({"tls": True, "ca_file": "/nonexistent/ca.pem"}, r"\[sparkplug\] ca_file"),
    ],
)
def test_files_that_cannot_be_used_stop_the_start(config: dict[str, Any], why: str) -> None:
    with pytest.raises(SparkplugConfigError, match=why):
        SparkplugEdge(SparkplugConfig(enabled=True, **config), NODE, METRICS)


def test_an_empty_password_file_is_a_configuration_error(tmp_path: Path) -> None:
    empty = tmp_path / "password"
    empty.write_text("\n")
    with pytest.raises(SparkplugConfigError, match="empty"):
        SparkplugEdge(SparkplugConfig(username="u", password_file=str(empty)), NODE, METRICS)


def test_update_refuses_a_name_that_is_no_metric_and_nulls_a_value_of_the_wrong_type() -> None:
    edge = SparkplugEdge(SparkplugConfig(), NODE, METRICS)
    with pytest.raises(ValueError, match="no metric"):
        edge.update({"nope": 1.0})
    with pytest.raises(ValueError, match="no metric"):
        edge.update({"bdSeq": 1})
    edge.update({LIFT.name: "812"})
    assert edge.values[LIFT.name] is None
    edge.update({LIFT.name: 3})
    assert edge.values[LIFT.name] == 3.0


async def test_a_dead_broker_is_retried_with_backoff_and_update_never_blocks(
    broker_factory: BrokerFactory,
) -> None:
    broker = broker_factory(start=False)
    edge = make_edge(broker, rng=random.Random(1))
    async with edge:
        for n in range(10_000):
            edge.update({TICKS.name: n})
        await until(lambda: len(edge.recent_backoffs_s) >= 3, "retried")
        assert isinstance(edge.last_error, SparkplugConnectError)
        assert edge.stats().pending == 0  # nothing queued without a birth
        broker.start()
        with SparkplugHost(broker) as host:
            host.rebirth()
            born = await host.wait("NBIRTH", timeout_s=15.0)
    assert value_of(born[-1].metrics()[TICKS.name]) == 9999


async def test_long_texts_are_cut_and_large_changes_split_into_several_ndata(
    broker: Broker,
) -> None:
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            edge.update({STATE.name: "x" * (MAX_TEXT_CHARS * 3)})
            (born,) = await host.wait("NBIRTH")
            texts = [f"{n}" + "y" * (MAX_TEXT_CHARS - 10) for n in range(8)]
            for text in texts:  # all pending before the writer runs
                edge.update({STATE.name: text})
            await until(lambda: sum(len(d.payload.metrics) for d in host.seen("NDATA")) == 8, "8")
            data = host.seen("NDATA")
    cut = value_of(born.metrics()[STATE.name])
    assert len(cut) == MAX_TEXT_CHARS
    assert cut.endswith("…")
    assert [value_of(m) for d in data for m in d.payload.metrics] == texts
    assert len(data) >= 4  # about 64 KiB each
    assert all(len(d.message.payload) < MAX_DATA_BYTES + MAX_TEXT_CHARS + 1024 for d in data)


async def test_tls_with_the_right_ca_births_and_a_wrong_one_is_said_and_retried(
    broker_factory: BrokerFactory, tmp_path: Path
) -> None:
    ca = CertificateAuthority.create(tmp_path / "pki", "rig CA")
    rogue = CertificateAuthority.create(tmp_path / "pki", "rogue CA")
    leaf = ca.issue("broker", hosts=("127.0.0.1", "localhost"))
    broker = broker_factory(tls=BrokerTls(ca.cert, leaf.cert, leaf.key))
    with SparkplugHost(broker) as host:
        async with make_edge(broker) as edge:
            await host.wait("NBIRTH")
            assert edge.stats().broker == f"mqtts://127.0.0.1:{broker.port}"
    async with make_edge(broker, ca_file=str(rogue.cert)) as edge:
        await until(lambda: len(edge.recent_backoffs_s) >= 2, "retried")
        assert not edge.connected
        assert isinstance(edge.last_error, SparkplugConnectError)
        assert edge.last_error.tls_failure is TlsFailure.UNTRUSTED
        assert edge.stats().tls_failure == "untrusted"
        assert "ca_file" in str(edge.last_error)
