"""The gateway's OPC UA face: derived from the rig's one description, its commands
through the MQTT gate; and the whole gateway with `[opcua] enabled` against asyncua's
client: browse, units, a sensor's change seen by a subscription, Abort and Feed, a
client that hammers reads while feeds are placed, an address already taken."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.ua.uaerrors import UaStatusCodeError
from hypothesis import given
from hypothesis import strategies as st

from config import RodfeedConfig, load_config
from drivers.can.encoders import SensorHealth
from drivers.can.plc_frames import PlcCommand
from drivers.mqtt.commands import Command
from drivers.opcua.description import Description, Quality, check
from drivers.passwords import hash_password
from drivers.sim.motion import Hold, Motion, MoveTo
from gateway.shared.rig_values import Face, Unit, in_face, rig_commands, rig_values
from gateway.telemetry.opcua import (
    NAMESPACE,
    QUALITY_OF_HEALTH,
    arguments_of,
    browse_name,
    gate_of,
    payload,
    permission,
    quality_of,
    updates,
    value_path,
    variable_of,
)
from tests.support.broker import free_port
from tests.support.cli import rodfeed
from tests.support.gateway_harness import FEED_AT, finished, running_system, wait_for
from tests.support.opcua import CLIENT_URI, application_cert, secure_client

COMMANDS = {c.name: c for c in rig_commands()}


def test_every_unit_has_its_name_and_the_sensors_their_unece_units(
    config: RodfeedConfig,
) -> None:
    assert all(unit.long_name for unit in Unit)
    values = {v.name: v for v in rig_values(config)}
    lift = variable_of(values["sensors/lift/value"])
    assert lift.path == ("Rig", "Sensors", "Lift", "Value")
    assert lift.units is not None
    assert (lift.units.code, lift.units.unit_id) == ("MMT", Unit.MM.unece_id)
    assert lift.range == (config.sensors.lift.min_value, config.sensors.lift.max_value)
    angle = variable_of(values["sensors/angle/value"])
    assert angle.units is not None
    assert (angle.units.code, angle.units.display) == ("DD", "°")
    assert value_path(values["last_feed/target/x"]) == ("Rig", "LastFeed", "Target", "X")


def test_the_description_is_every_opcua_value_and_every_command(config: RodfeedConfig) -> None:
    values = in_face(rig_values(config), Face.OPCUA)
    variables = tuple(variable_of(v) for v in values)
    check(Description(NAMESPACE, variables))
    assert len(variables) == len(values)
    assert browse_name("malformed_frames") == "MalformedFrames"
    for command in rig_commands():
        for field, argument in arguments_of(command):
            assert field in command.fields.model_fields
            assert argument.name == browse_name(field)


def test_every_health_is_a_quality_and_only_ok_is_good(config: RodfeedConfig) -> None:
    assert set(QUALITY_OF_HEALTH) == {h.value for h in SensorHealth}
    lift = next(v for v in rig_values(config) if v.name == "sensors/lift/value")
    for health in SensorHealth:
        document = {"sensors": {"lift": {"value_mm": 1.0, "health": health.value}}}
        quality = quality_of(document, lift)
        assert (quality is Quality.GOOD) == (health is SensorHealth.OK)
    emergency = {"sensors": {"lift": {"value_mm": 1.0, "health": "emergency"}}}
    assert quality_of(emergency, lift) is Quality.SENSOR_FAILURE
    stale = {"sensors": {"lift": {"value_mm": 1.0, "health": "stale"}}}
    assert quality_of(stale, lift) is Quality.NO_COMMUNICATION


def test_a_document_without_a_robot_is_waiting_not_false(config: RodfeedConfig) -> None:
    values = in_face(rig_values(config), Face.OPCUA)
    found = {u.path: u for u in updates({"state": "starting", "why": []}, values)}
    ready = found[("Rig", "Robot", "Ready")]
    assert (ready.value, ready.quality) == (None, Quality.WAITING)
    assert found[("Rig", "State", "State")].value == "starting"


_CONFIG = load_config(environ={})


@given(st.integers(min_value=0, max_value=0xFFFF))
def test_a_feed_call_is_the_mqtt_command_through_the_same_gate(rod: int) -> None:
    config = _CONFIG
    opened = config.model_copy(
        update={
            "opcua": config.opcua.model_copy(update={"allow_commands": True}),
        }
    )
    feed = COMMANDS["feed"]
    fields = {a.name: f for f, a in arguments_of(feed)}
    parsed = gate_of(opened).parse("feed", payload("opcua-1", fields, {"Rod": rod}), now=_now())
    assert isinstance(parsed, Command)
    assert (parsed.source, parsed.fields.rod, parsed.id) == ("opcua", rod, "opcua-1")  # type: ignore[attr-defined]
    # Closed by either switch, the same gate refuses it.
    assert not isinstance(gate_of(config).parse("feed", b'{"id": 1}', now=_now()), Command)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def test_who_may_call_what(config: RodfeedConfig) -> None:
    def opened(**switches: bool) -> RodfeedConfig:
        mqtt = {
            k: v for k, v in switches.items() if k.startswith("allow_") and k != "allow_commands"
        }
        return config.model_copy(
            update={
                "opcua": config.opcua.model_copy(
                    update={"allow_commands": switches.get("allow_commands", False)}
                ),
                "mqtt": config.mqtt.model_copy(update=mqtt),
            }
        )

    everything = opened(allow_commands=True, allow_commissioning_commands=True)
    for name, command in COMMANDS.items():
        assert permission(everything, command, "operator") is None
        if name == "abort":
            assert permission(config, command, None) is None
        else:
            assert permission(everything, command, None) is not None
            assert "opcua.allow_commands" in str(permission(config, command, "operator"))
    # As for Sparkplug: the face's switch for motion; [mqtt]'s too for commissioning.
    commissioning_off = opened(allow_commands=True)
    assert permission(commissioning_off, COMMANDS["feed"], "op") is None
    assert "allow_commissioning_commands" in str(
        permission(commissioning_off, COMMANDS["zero"], "op")
    )


# -- the whole gateway --------------------------------------------------------------------


def _opcua(port: int, extra: str = "") -> str:
    return f"\n[opcua]\nenabled = true\nport = {port}\n{extra}\n"


async def _serving(system: Any) -> str:
    """The server's URL once it serves (it comes up beside the other tasks: its standard
    address space takes a second or two to load)."""
    await wait_for(lambda: system.gateway.opcua_url is not None, 30.0, "the OPC UA server")
    return str(system.gateway.opcua_url)


async def _rig(client: Client) -> tuple[int, Any]:
    ns = await client.get_namespace_index(NAMESPACE)
    return ns, await client.nodes.objects.get_child(f"{ns}:Rig")


async def _child(rig: Any, ns: int, *path: str) -> Any:
    return await rig.get_child([f"{ns}:{p}" for p in path])


async def _good(node: Any, timeout_s: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while True:
        read = await node.read_data_value(raise_on_bad_status=False)
        if read.StatusCode.is_good():
            return read.Value.Value
        assert time.monotonic() < deadline, read.StatusCode
        await asyncio.sleep(0.05)


@pytest.mark.timeout(90)
async def test_the_gateway_serves_the_rig_and_a_subscription_sees_the_lift_move(
    tmp_path: Path, model: Path
) -> None:
    port = free_port()
    motion = Motion(FEED_AT, [Hold(5.0), MoveTo(1.0, 180.0, 120.0, 25.0), Hold(3600.0)])
    async with running_system(
        tmp_path, model=model, extra_config=_opcua(port), motion=motion
    ) as system:
        url = await _serving(system)
        async with Client(url, timeout=10) as client:
            ns, rig = await _rig(client)
            names = {(await n.read_browse_name()).Name for n in await rig.get_children()}
            assert {"State", "Sensors", "Robot", "LastFeed", "Model", "Abort", "Feed"} <= names
            lift = await _child(rig, ns, "Sensors", "Lift", "Value")
            angle = await _child(rig, ns, "Sensors", "Angle", "Value")
            # The values come at the sensors' rate: the first may be from before the
            # sensors were all seen.
            first = await _good(lift)
            assert abs(first - FEED_AT[0]) < 0.5
            lift_units = await (await lift.get_child("0:EngineeringUnits")).read_value()
            angle_units = await (await angle.get_child("0:EngineeringUnits")).read_value()
            assert (lift_units.UnitId, lift_units.DisplayName.Text) == (Unit.MM.unece_id, "mm")
            assert (angle_units.UnitId, angle_units.DisplayName.Text) == (Unit.DEG.unece_id, "°")
            span = await (await lift.get_child("0:EURange")).read_value()
            lift_cfg = system.config.sensors.lift
            assert (span.Low, span.High) == (lift_cfg.min_value, lift_cfg.max_value)
            state = await _child(rig, ns, "State", "State")
            assert await state.read_value() == "ready"
            assert await (await _child(rig, ns, "Robot", "Ready")).read_value() is True
            assert await (await _child(rig, ns, "Model", "Method")).read_value() != ""

            seen: list[float] = []

            class Handler:
                def datachange_notification(self, node: Any, value: Any, data: Any) -> None:
                    if isinstance(value, float):
                        seen.append(value)

            subscription = await client.create_subscription(50, Handler())
            await subscription.subscribe_data_change(lift)
            deadline = time.monotonic() + 15.0
            while not any(v > FEED_AT[0] + 20.0 for v in seen):
                assert time.monotonic() < deadline, f"the lift never moved: {seen[-3:]}"
                await asyncio.sleep(0.05)


@pytest.mark.timeout(90)
async def test_abort_is_accepted_and_feed_refused_without_allow_commands(
    tmp_path: Path, model: Path
) -> None:
    port = free_port()
    async with running_system(tmp_path, model=model, extra_config=_opcua(port)) as system:
        async with Client(await _serving(system), timeout=10) as client:
            ns, rig = await _rig(client)
            ok, result, error = await rig.call_method(f"{ns}:Abort")
            assert (ok, error) == (True, "")
            assert "aborted" in json.loads(result)
            with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
                await rig.call_method(f"{ns}:Feed", ua.Variant(1, ua.VariantType.Int64))
        assert [e["source"] for e in system.events_of("abort")] == ["opcua"]
        assert not system.robot.received
        # The PLC's feeds go on as ever.
        assert (await system.feed())[-1] == 0x02


@pytest.mark.timeout(120)
async def test_a_users_feed_is_answered_when_its_cycle_ends(tmp_path: Path, model: Path) -> None:
    certs = tmp_path / "certs"
    server = application_cert(certs, "server", "urn:rodfeed:zdy4500lk-01")
    client_cert = application_cert(certs, "client", CLIENT_URI)
    port = free_port()
    extra = _opcua(
        port,
        f'cert_file = "{server.cert}"\nkey_file = "{server.key}"\n'
        f'trusted_certs = ["{client_cert.cert}"]\nallow_commands = true\n'
        f'[opcua.users]\noperator = "{hash_password("feed me", n=2**10)}"\n',
    )
    async with running_system(tmp_path, model=model, extra_config=extra) as system:
        url = await _serving(system)
        async with secure_client(
            url, client_cert, user="operator", password="feed me", timeout_s=30
        ) as client:
            ns, rig = await _rig(client)
            ok, result, error = await rig.call_method(
                f"{ns}:Feed", ua.Variant(4, ua.VariantType.Int64)
            )
            assert (ok, error) == (True, "")
            record = json.loads(result)
            assert (record["outcome"], record["source"], record["rod"]) == ("placed", "opcua", 4)
            assert len(system.robot.received) == 1
            await asyncio.sleep(0.5)  # the next period writes the last feed
            source = await _child(rig, ns, "LastFeed", "Source")
            assert await source.read_value() == "opcua"


@pytest.mark.timeout(180)
async def test_feeds_are_placed_while_a_client_hammers_reads(tmp_path: Path, model: Path) -> None:
    port = free_port()
    async with running_system(tmp_path, model=model, extra_config=_opcua(port)) as system:
        url = await _serving(system)
        quiet = await _feeds(system, 15)
        stop = threading.Event()
        reads = [0]

        async def hammer() -> None:
            async with Client(url, timeout=10) as client:
                ns, rig = await _rig(client)
                nodes = [
                    await _child(rig, ns, "Sensors", s, "Value")
                    for s in ("Lift", "Translation", "Angle")
                ] + [await _child(rig, ns, "State", "State")]
                while not stop.is_set():
                    await client.read_values(nodes)
                    reads[0] += 1

        async def hammers() -> None:
            await asyncio.gather(*(hammer() for _ in range(4)))

        # The clients in a loop of their own, as a client on the network is: the gateway's
        # loop serves them and the PLC, and runs none of their code.
        clients = threading.Thread(target=asyncio.run, args=(hammers(),), daemon=True)
        clients.start()
        await asyncio.sleep(1.0)
        started, before = time.monotonic(), reads[0]
        busy = await _feeds(system, 15)
        rate = (reads[0] - before) / (time.monotonic() - started)
        stop.set()
        await asyncio.to_thread(clients.join, 20.0)
        assert not clients.is_alive()
    print(
        f"feed latency (request frame to mailbox write): quiet p50 {_ms(quiet, 50)} "
        f"max {_ms(quiet, 100)}; 4 clients reading {rate:.0f} reads/s: p50 {_ms(busy, 50)} "
        f"max {_ms(busy, 100)}"
    )
    assert len(busy) == 15


async def _feeds(system: Any, count: int) -> list[float]:
    """`count` PLC feeds one after the other, each placed; their latencies (s)."""
    before = len(system.gateway.latencies_s)
    for _ in range(count):
        answers = await system.feed(PlcCommand.FEED)
        assert finished(answers)
        assert answers[-1] == 0x02, answers
    return list(system.gateway.latencies_s)[before:]


def _ms(latencies: list[float], percent: int) -> str:
    ordered = sorted(latencies)
    index = min(len(ordered) - 1, round(percent / 100 * (len(ordered) - 1)))
    return f"{ordered[index] * 1e3:.1f} ms" if ordered else "-"


@pytest.mark.timeout(90)
async def test_an_address_taken_is_said_and_the_gateway_serves_on(
    tmp_path: Path, model: Path
) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        async with running_system(tmp_path, model=model, extra_config=_opcua(port)) as system:

            def said() -> list[dict[str, Any]]:
                return [e for e in system.events_of("fault") if e.get("what") == "opcua"]

            await wait_for(lambda: bool(said()), 30.0, "the fault event")
            faults = said()
            assert str(port) in faults[0]["message"]
            assert (await system.feed())[-1] == 0x02


def test_rodfeed_run_with_an_unreadable_certificate_exits_2_naming_the_key(
    tmp_path: Path,
) -> None:
    config = tmp_path / "rig.toml"
    missing = tmp_path / "missing.pem"
    config.write_text(
        f'[paths]\nstate_dir = "{tmp_path / "state"}"\n'
        f"[opcua]\nenabled = true\nport = {free_port()}\n"
        f'cert_file = "{missing}"\nkey_file = "{missing}"\n'
    )
    done = rodfeed("run", "--config", config, check=False, timeout=60)
    assert done.returncode == 2, done.stderr
    assert "opcua.cert_file" in done.stderr
