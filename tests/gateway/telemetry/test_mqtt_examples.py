"""docs/mqtt.md shows what the gateway really publishes: one run against a real Mosquitto
that goes through feeds, refusals, interlocks, a stuck handshake, CANopen trouble and
every command, collecting one payload per topic and event kind.

The examples in docs/mqtt.md are this run's: each follows a marker line
``<!-- example: KEY -->`` in a ```json block. ``RODFEED_WRITE_MQTT_EXAMPLES=1`` rewrites
them from the run; without it the test checks that the document has an example for
everything the run published and none for anything it did not, and that every event kind
the gateway's source can publish is in the document.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from drivers.can.plc_frames import PlcCommand
from drivers.efort.fake_robot import Faults
from drivers.mqtt import MqttLink
from drivers.sim.faults import AbortWrites, ClearEmergency, RaiseEmergency, SwapNode
from tests.support.broker import Broker, BrokerFactory, Observer, Received
from tests.support.gateway_harness import System, finished, running_system, wait_for
from tests.support.paths import ROOT

DOC = ROOT / "docs" / "mqtt.md"
RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"
MARKER = re.compile(r"<!-- example: (\S+) -->\n```json\n(.*?)\n```", re.DOTALL)
SENSORS = (
    "[sensors.lift]\nserial_number = 1001\nheartbeat_ms = 100\n"
    "[sensors.translation]\nserial_number = 1002\n[sensors.angle]\nserial_number = 1003\n"
)
COMMANDS: list[tuple[str, dict[str, Any]]] = [
    ("feed", {"id": "feed-1", "rod": 2}),
    ("unload", {"id": "unload-1", "rod": 2}),
    ("feed", {"id": "feed-bad", "rod": -1}),
    ("teach", {"id": "teach-1", "label": "example"}),
    ("refit", {"id": "refit-1"}),
    ("reload", {"id": "reload-1"}),
    ("abort", {"id": "abort-1"}),
]


# The discovery configs shown in full, one of each kind an operator sees first; the table
# of docs/rig-values.md lists every entity (tests/gateway/telemetry/test_rig_values.py).
SHOWN_DISCOVERY = {
    "discovery/sensor/lift",
    "discovery/sensor/translation",
    "discovery/sensor/angle",
    "discovery/sensor/state",
    "discovery/binary_sensor/robot_ready",
    "discovery/sensor/last_feed",
    "discovery/sensor/sensors_lift_age",
}


def key_of(topic: str, payload: bytes) -> str | None:
    if topic.startswith("homeassistant/"):
        _, component, object_id, _ = topic.split("/")
        key = f"discovery/{component}/{object_id.removeprefix(f'{RIG}_')}"
        return key if key in SHOWN_DISCOVERY else None
    suffix = topic.removeprefix(f"{BASE}/")
    if suffix == topic:
        return None
    if suffix == "events":
        return f"events/{json.loads(payload)['event']}"
    if suffix.startswith("cmd/") and not suffix.endswith("/result"):
        return None  # what we sent, shown from COMMANDS
    if suffix.endswith("/result") and not json.loads(payload)["ok"]:
        return f"{suffix}/error"
    return suffix


def collect(messages: list[Any], into: dict[str, Any]) -> None:
    for m in messages:
        key = key_of(m.topic, m.payload)
        if key is None or not m.payload:
            continue
        text = m.payload.decode()
        body = text if key == "status" else json.loads(text)
        # The latest state, sensors and target show the most; the first of anything else.
        if key not in into or key in ("state", "sensors", "target"):
            into[key] = body


def _answered(name: str, command_id: object) -> Callable[[list[Received]], bool]:
    def seen(messages: list[Received]) -> bool:
        return any(
            m.topic == f"{BASE}/cmd/{name}/result" and json.loads(m.payload)["id"] == command_id
            for m in messages
        )

    return seen


async def _until_event(system: System, kind: str, timeout_s: float = 5.0) -> None:
    await wait_for(lambda: bool(system.events_of(kind)), timeout_s, kind)


async def _scenario(
    system: System, faults: Faults, observer: Observer
) -> list[tuple[str, dict[str, Any]]]:
    await system.rig_commands.put(AbortWrites("lift", 0x0800_0020, index=0x1017))
    await wait_for(lambda: system.gateway.tracker.snapshot(time.monotonic()).all_ok, 5.0)
    # Every node identified before the first feed: the examples are of a settled rig (a
    # feed during SDO transfers is tests/system/test_canopen_live.py's). With only the first
    # identified, the first feed once ended 0x86 on a loaded CI machine (not reproduced).
    await wait_for(lambda: len(system.events_of("device-identified")) >= 3, 10.0, "identified")
    assert await system.feed() == [0x00, 0x01, 0x02]
    seq = await system.request()
    await system.wait_answer(seq, finished)
    await system.request(sequence=seq)  # the PLC did not hear us: answered again
    await _until_event(system, "retransmission")
    await system.request(PlcCommand.ABORT)
    await _until_event(system, "abort")
    faults.servo_off = True
    await wait_for(lambda: system.gateway.robot_ready_reason() is not None, 5.0, "servo off")
    assert await system.feed() == [0x83]
    faults.servo_off = False
    await wait_for(lambda: system.gateway.robot_ready_reason() is None, 5.0, "servo on")
    faults.never_acknowledge = True
    assert (await system.feed())[-1] == 0x86
    faults.never_acknowledge = False
    await _until_event(system, "handshake-abandoned")
    await system.rig_commands.put(RaiseEmergency("translation", 0x4210, 0x09))
    await wait_for(lambda: len(system.events_of("emergency")) == 1, 5.0, "emcy")
    await system.rig_commands.put(ClearEmergency("translation"))
    await wait_for(lambda: len(system.events_of("emergency")) == 2, 5.0, "emcy reset")
    await system.rig_commands.put(SwapNode("lift", 4242))
    await _until_event(system, "device-mismatch")
    await system.rig_commands.put(SwapNode("lift", 1001))
    await wait_for(lambda: system.gateway.tracker.snapshot(time.monotonic()).all_ok, 5.0)
    lift = system.gateway.tracker.snapshot(time.monotonic()).lift.value
    assert lift is not None
    commands = [*COMMANDS, ("zero", {"id": "zero-1", "sensor": "lift", "value": round(lift, 3)})]
    for name, body in commands:
        observer.publish(f"{BASE}/cmd/{name}", json.dumps(body))
        await observer.wait_for(_answered(name, body["id"]), 15.0, f"the result of {name}")
    return commands


def _busy_port() -> socket.socket:
    """A listening socket: the metrics endpoint cannot bind its port (a `fault` event)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock


def _link(server: Broker) -> MqttLink:
    config = server.mqtt_config(allow_motion_commands=True, allow_commissioning_commands=True)
    return MqttLink(config, RIG, backoff_initial_s=0.05, backoff_max_s=0.2)


async def run_examples(server: Broker, tmp_path: Path, model: Path) -> dict[str, Any]:
    examples: dict[str, Any] = {}
    sent: list[tuple[str, dict[str, Any]]] = []

    for part in ("run", "bare"):
        (tmp_path / part).mkdir()
    faults = Faults()
    busy = _busy_port()
    extra = SENSORS + f"[metrics]\nenabled = true\nport = {busy.getsockname()[1]}\n"
    try:
        with Observer(server).connect("#") as observer:
            async with running_system(
                tmp_path / "run",
                model=model,
                mqtt=_link(server),
                faults=faults,
                extra_config=extra,
                wait_ready=False,
            ) as system:
                sent.extend(await _scenario(system, faults, observer))
                await asyncio.sleep(0.3)  # the last state
            # Without a model: the warning of a gateway that cannot compensate.
            async with running_system(tmp_path / "bare", model=None, mqtt=_link(server)):
                await observer.wait_for(
                    lambda ms: any(b'"model-warning"' in m.payload for m in ms), 5.0
                )
            collect(list(observer.messages), examples)
    finally:
        busy.close()
    for name, command in sent:
        if command["id"] != "feed-bad":
            examples.setdefault(f"cmd/{name}", command)
    return examples


def source_event_kinds() -> set[str]:
    """Every kind the gateway's source can publish (`.event("kind"` and device events)."""
    kinds: set[str] = set()
    for path in (ROOT / "gateway").rglob("*.py"):
        text = path.read_text()
        kinds |= set(re.findall(r"\.event\(\s*\"([a-z-]+)\"", text))
        kinds |= set(re.findall(r"^\s+\"([a-z]+-[a-z-]+|emergency)\",\n\s+\{", text, re.M))
    return kinds


def render(example: Any) -> str:
    if isinstance(example, str):
        return json.dumps(example)
    return json.dumps(example, indent=2, ensure_ascii=False)


@pytest.mark.timeout(120)
async def test_docs_show_every_payload_of_a_real_run(
    broker_factory: BrokerFactory, tmp_path: Path, model: Path
) -> None:
    # With credentials: motion commands are refused over a connection without them.
    examples = await run_examples(
        broker_factory(credentials=("rodfeed", "secret")), tmp_path, model
    )
    text = DOC.read_text()
    documented = dict(MARKER.findall(text))
    if os.environ.get("RODFEED_WRITE_MQTT_EXAMPLES") == "1":
        missing = sorted(set(examples) - set(documented))
        DOC.write_text(
            MARKER.sub(
                lambda m: (
                    f"<!-- example: {m[1]} -->\n```json\n"
                    f"{render(examples.get(m[1], json.loads(m[2])))}\n```"
                ),
                text,
            )
        )
        assert not missing, f"add markers for {missing} to {DOC}"
        return
    assert sorted(set(examples) - set(documented)) == []  # published, not documented
    assert sorted(set(documented) - set(examples)) == []  # documented, never published
    for key, shown in documented.items():
        assert set(json.loads(shown)) == set(examples[key]) or isinstance(examples[key], str), key
    kinds = source_event_kinds()
    assert {"requested", "placed", "refused", "taught", "emergency"} <= kinds
    captured = {k.removeprefix("events/") for k in examples if k.startswith("events/")}
    for kind in kinds - captured:
        assert f"`{kind}`" in text, f"event {kind} is not described in {DOC}"
