"""The gateway with `[sparkplug]` on, against a real Mosquitto: the birth holds every
Sparkplug entry of the rig's table with the table's unit, a moving sensor is NDATA, an
abort over NCMD is carried out, a feed is refused without `allow_commands` and carried out
(and answered when placed) with it. The host's side reads the bytes with the generated
protobuf class (tests/support/sparkplug_host.py)."""

from __future__ import annotations

import datetime as dt
import itertools
import json
from pathlib import Path
from typing import Any

import pytest

from drivers.mqtt import MqttLink
from drivers.mqtt.commands import sign
from drivers.sim.motion import Hold, Motion, MoveTo
from gateway.shared.rig_values import Face, in_face, rig_values
from tests.support import deadline
from tests.support.broker import Broker, BrokerFactory, Observer
from tests.support.gateway_harness import FEED_AT, running_system, wait_for
from tests.support.sparkplug_host import Seen, SparkplugHost, value_of

RIG = "zdy4500lk-01"

pytestmark = pytest.mark.timeout(deadline.LINK_DEADLINE_S * 3)


def sparkplug_section(broker: Broker, **keys: Any) -> str:
    lines = [
        "[sparkplug]",
        "enabled = true",
        f'host = "{broker.host}"',
        f"port = {broker.port}",
        "reconnect_initial_ms = 50",
        "reconnect_max_ms = 200",
    ]
    lines += [f"{key} = {json.dumps(value)}" for key, value in keys.items()]
    return "\n".join(lines) + "\n"


def results(host: SparkplugHost, born: Seen) -> list[dict[str, Any]]:
    alias = born.metrics()["Command/Result"].alias
    return [
        json.loads(value_of(m))
        for d in host.seen("NDATA")
        for m in d.payload.metrics
        if m.alias == alias and value_of(m) is not None
    ]


async def wait_result(host: SparkplugHost, born: Seen, **wanted: Any) -> dict[str, Any]:
    def found() -> dict[str, Any] | None:
        return next(
            (r for r in results(host, born) if all(r.get(k) == v for k, v in wanted.items())),
            None,
        )

    await wait_for(lambda: found() is not None, 10.0, f"a result {wanted}")
    result = found()
    assert result is not None
    return result


async def test_the_birth_holds_every_entry_with_its_unit_and_a_moving_sensor_is_data(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    motion = Motion(FEED_AT, [Hold(1.0), MoveTo(1.0, 200.0, 120.0, 25.0), Hold(3600.0)])
    with SparkplugHost(broker, node=RIG) as host:
        async with running_system(
            tmp_path, model=model, extra_config=sparkplug_section(broker), motion=motion
        ) as system:
            (born,) = await host.wait("NBIRTH", timeout_s=10.0)
            config = system.config
            lift_alias = born.metrics()["sensors/lift/value"].alias

            def lift_values() -> list[float]:
                return [
                    value_of(m)
                    for d in host.seen("NDATA")
                    for m in d.payload.metrics
                    if m.alias == lift_alias and value_of(m) is not None
                ]

            await wait_for(lambda: any(v > 199.0 for v in lift_values()), 10.0, "the lift moved")
            data = host.seen("NDATA")
    metrics = born.metrics()
    for value in in_face(rig_values(config), Face.SPARKPLUG):
        metric = metrics.pop(value.name)
        properties = dict(zip(metric.properties.keys, metric.properties.values, strict=True))
        unit = properties.get("engUnit")
        assert (None if unit is None else unit.string_value) == (
            None if value.unit is None else value.unit.symbol
        ), value.name
    assert set(metrics) >= {"bdSeq", "Node Control/Rebirth", "Command/feed", "Command/abort"}
    assert value_of(born.metrics()["state/state"]) in ("ready", "starting", "degraded")
    moved = lift_values()
    assert moved == sorted(moved)  # a move up, by exception: no value twice in a row
    assert all(a != b for a, b in itertools.pairwise(moved))
    assert [d.payload.seq for d in data] == [(n + 1) % 256 for n in range(len(data))]
    assert all(not m.HasField("name") for d in data for m in d.payload.metrics)


async def test_abort_over_ncmd_is_carried_out_and_feed_refused_without_allow_commands(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    with SparkplugHost(broker, node=RIG) as host:
        async with running_system(
            tmp_path, model=model, extra_config=sparkplug_section(broker)
        ) as system:
            (born,) = await host.wait("NBIRTH", timeout_s=10.0)
            commands = born.metrics()
            host.command(
                {"alias": commands["Command/abort"].alias, "string_value": '{"id": "a-1"}'}
            )
            aborted = await wait_result(host, born, command="abort", id="a-1")
            await wait_for(lambda: bool(system.events_of("abort")), 5.0, "the abort event")
            host.command(
                {"alias": commands["Command/feed"].alias, "string_value": '{"id": "f-1", "rod": 2}'}
            )
            refused = await wait_result(host, born, command="feed", id="f-1")
            host.command({"alias": commands["Command/abort_now"].alias, "boolean_value": True})
            await wait_for(lambda: len(system.events_of("abort")) == 2, 5.0, "the button's abort")
            assert system.robot.received == []
    assert aborted["ok"] is True
    assert system.events_of("abort")[0]["source"] == "sparkplug"
    assert refused["ok"] is False
    assert "sparkplug.allow_commands" in refused["error"]


async def test_a_feed_over_ncmd_with_allow_commands_is_answered_when_placed(
    tmp_path: Path, model: Path, broker_factory: BrokerFactory
) -> None:
    broker = broker_factory(credentials=("scada", "scada-password"))
    secret = tmp_path / "sparkplug-password"
    secret.write_text("scada-password\n")
    section = sparkplug_section(
        broker, username="scada", password_file=str(secret), allow_commands=True
    )
    with SparkplugHost(broker, node=RIG) as host:
        async with running_system(tmp_path, model=model, extra_config=section) as system:
            (born,) = await host.wait("NBIRTH", timeout_s=10.0)
            host.command(
                {
                    "alias": born.metrics()["Command/feed"].alias,
                    "string_value": '{"id": "f-2", "rod": 5}',
                }
            )
            placed = await wait_result(host, born, command="feed", id="f-2")
            assert len(system.robot.received) == 1
    assert placed["ok"] is True
    assert placed["result"]["outcome"] == "placed"
    assert placed["result"]["source"] == "sparkplug"
    assert placed["result"]["rod"] == 5


async def test_the_gateway_s_stop_publishes_the_ndeath(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    with SparkplugHost(broker, node=RIG) as host:
        async with running_system(tmp_path, model=model, extra_config=sparkplug_section(broker)):
            (born,) = await host.wait("NBIRTH", timeout_s=10.0)
        (dead,) = await host.wait("NDEATH")
    assert dead.bdseq() == born.bdseq()


async def test_a_command_signed_once_is_carried_out_once_whichever_face_it_came_through(
    tmp_path: Path, model: Path, broker_factory: BrokerFactory
) -> None:
    broker = broker_factory(credentials=("rig", "rig-password"))
    key = b"0123456789abcdef0123456789abcdef"
    key_file = tmp_path / "command.key"
    key_file.write_bytes(key + b"\n")
    secret = tmp_path / "sparkplug-password"
    secret.write_text("rig-password\n")
    link = MqttLink(
        broker.mqtt_config(
            allow_commissioning_commands=True,
            allow_motion_commands=True,
            command_key_file=str(key_file),
        ),
        RIG,
    )
    extra = f'[mqtt]\ncommand_key_file = "{key_file}"\nallow_commissioning_commands = true\n'
    extra += sparkplug_section(
        broker, username="rig", password_file=str(secret), allow_commands=True
    )
    zero = sign(
        "zero",
        {"id": "z-1", "sensor": "lift", "value": 150.0},
        key,
        rig=RIG,
        now=dt.datetime.now(dt.UTC),
        nonce="once-only",
    )
    with (
        SparkplugHost(broker, node=RIG) as host,
        Observer(broker).connect(f"rodfeed/{RIG}/cmd/+/result") as observer,
    ):
        async with running_system(tmp_path, model=model, mqtt=link, extra_config=extra):
            (born,) = await host.wait("NBIRTH", timeout_s=10.0)
            await wait_for(lambda: link.connected, 5.0, "the MQTT link")
            observer.publish(f"rodfeed/{RIG}/cmd/zero", json.dumps(zero))
            (answer,) = await observer.wait_topic(f"rodfeed/{RIG}/cmd/zero/result")
            host.command(
                {"alias": born.metrics()["Command/zero"].alias, "string_value": json.dumps(zero)}
            )
            replayed = await wait_result(host, born, command="zero", id="z-1")
    assert json.loads(answer.payload)["ok"] is True
    assert replayed["ok"] is False
    assert "used before" in replayed["error"]
