"""The gateway with a real Mosquitto broker: events, retained state and target,
commands, broker restarts, SIGTERM and kill -9 of the service."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from compensation.teaching import parse_teaching_csv
from drivers.can.plc_frames import PlcCommand
from drivers.mqtt import MqttLink
from tests.support.broker import Broker, BrokerFactory, Observer
from tests.support.cli import RODFEED
from tests.support.gateway_harness import finished, running_system
from tests.support.paths import ROOT

RIG = "zdy4500lk-01"
BASE = f"rodfeed/{RIG}"


def events(observer: Observer) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(m.payload) for m in observer.on(f"{BASE}/events")]


def kinds(observer: Observer) -> list[str]:
    return [e["event"] for e in events(observer)]


def has_events(*wanted: str):  # type: ignore[no-untyped-def]
    def check(messages: list) -> bool:  # type: ignore[type-arg]
        got = [json.loads(m.payload)["event"] for m in messages if m.topic == f"{BASE}/events"]
        it = iter(got)
        return all(any(k == w for k in it) for w in wanted)

    return check


def retained_on(topic: str):  # type: ignore[no-untyped-def]
    return lambda messages: any(m.topic == topic and m.retain for m in messages)


async def test_a_feed_is_reported_on_mqtt(tmp_path: Path, model: Path, broker: Broker) -> None:
    link = MqttLink(broker.mqtt_config(), RIG)
    with Observer(broker).connect(f"{BASE}/#") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await observer.wait_for(
                lambda m: [x.text() for x in m if x.topic == f"{BASE}/status"][-1:] == ["online"],
                what="online",
            )
            assert await system.feed(rod=9) == [0x00, 0x01, 0x02]
            await observer.wait_for(
                has_events("requested", "sent", "accepted", "placed"), what="feed events"
            )
            await observer.wait_for(
                lambda m: any(x.topic == f"{BASE}/target" for x in m), what="target"
            )
            target = json.loads(observer.on(f"{BASE}/target")[-1].payload)
            assert target["method"] == "paper"
            assert set(target["corrected"]) == set("xyzabc")
            await observer.wait_for(
                lambda m: any(x.topic == f"{BASE}/sensors" for x in m), what="sensors"
            )
            state = json.loads(observer.on(f"{BASE}/state")[-1].payload)
            assert state["state"] in ("ready", "feeding")
            assert state["model"]["method"] == "paper"
            placed = [e for e in events(observer) if e["event"] == "placed"][-1]
            assert placed["rod"] == 9
        # A late subscriber sees what a dashboard needs, retained.
        with Observer(broker).connect(f"{BASE}/#") as late:
            await late.wait_for(retained_on(f"{BASE}/target"), what="retained target")
            await late.wait_for(retained_on(f"{BASE}/state"), what="retained state")
            status = [m.text() for m in late.on(f"{BASE}/status")]
            assert status == ["offline"]  # the gateway stopped cleanly


async def test_refusals_are_events_with_their_reason(tmp_path: Path, broker: Broker) -> None:
    link = MqttLink(broker.mqtt_config(), RIG)
    with Observer(broker).connect(f"{BASE}/events") as observer:
        async with running_system(tmp_path, model=None, mqtt=link) as system:
            assert await system.feed() == [0x84]
            await observer.wait_for(has_events("refused"), what="refused event")
    refused = [e for e in events(observer) if e["event"] == "refused"][-1]
    assert refused["reason"] == 0x84
    assert refused["reason_name"] == "no_compensation"


async def test_motion_commands_need_permission_and_credentials(
    tmp_path: Path, model: Path, broker_factory: BrokerFactory
) -> None:
    secured = broker_factory(credentials=("rig", "s3cret"))

    link = MqttLink(secured.mqtt_config(allow_motion_commands=True), RIG)
    with Observer(secured).connect(f"{BASE}/cmd/+/result") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await asyncio.sleep(0.3)
            observer.publish(f"{BASE}/cmd/feed", json.dumps({"id": "f1", "rod": 4}))
            await observer.wait_for(
                lambda m: any(x.topic == f"{BASE}/cmd/feed/result" for x in m),
                10.0,
                "feed result",
            )
            result = json.loads(observer.on(f"{BASE}/cmd/feed/result")[-1].payload)
            assert result["id"] == "f1"
            assert result["ok"] is True, result
            assert result["result"]["outcome"] == "placed"
            assert len(system.robot.received) == 1


async def test_motion_commands_are_refused_without_credentials(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    link = MqttLink(broker.mqtt_config(allow_motion_commands=True), RIG)
    with Observer(broker).connect(f"{BASE}/cmd/+/result") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await asyncio.sleep(0.3)
            observer.publish(f"{BASE}/cmd/feed", json.dumps({"id": 7}))
            await observer.wait_for(bool, what="result")
            result = json.loads(observer.messages[-1].payload)
            assert (result["id"], result["ok"]) == (7, False)
            assert "credentials" in result["error"]
            assert system.robot.received == []


async def test_teach_and_zero_commands(tmp_path: Path, model: Path, broker: Broker) -> None:
    link = MqttLink(broker.mqtt_config(allow_commissioning_commands=True), RIG)
    with Observer(broker).connect(f"{BASE}/cmd/+/result", f"{BASE}/events") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await asyncio.sleep(0.3)
            observer.publish(f"{BASE}/cmd/teach", json.dumps({"id": "t1", "label": "line 100/20"}))
            observer.publish(
                f"{BASE}/cmd/zero", json.dumps({"id": "z1", "sensor": "lift", "value": 150.0})
            )
            observer.publish(
                f"{BASE}/cmd/zero", json.dumps({"id": "z2", "sensor": "depth", "value": 1.0})
            )
            await observer.wait_for(
                lambda m: sum(x.topic.endswith("/result") for x in m) >= 3, 10.0, "results"
            )
            results = {
                json.loads(x.payload)["id"]: json.loads(x.payload)
                for x in observer.messages
                if x.topic.endswith("/result")
            }
            assert results["t1"]["ok"] is True, results["t1"]
            assert results["z1"]["ok"] is True, results["z1"]
            assert results["z2"]["ok"] is False
            state_dir = Path(system.config.paths.state_dir)
            calibration = json.loads((state_dir / "calibration.json").read_text())
            assert calibration["lift"]["zero_value"] == 150.0
            reading = system.gateway.tracker.snapshot(time.monotonic()).lift
            assert reading.value == pytest.approx(150.0)
            await observer.wait_for(has_events("taught", "zeroed"), what="events")
    teaching = parse_teaching_csv((state_dir / "teach.csv").read_text())
    assert len(teaching) == 1
    assert teaching.extra_columns == ("label", "taught_at")
    assert teaching.extra_values[0][0] == "line 100/20"
    assert teaching.poses[0][0] == pytest.approx(system.robot.pose.x_mm, abs=1e-3)


async def test_broker_restart_mid_run_loses_nothing(
    tmp_path: Path, model: Path, broker_factory: BrokerFactory
) -> None:
    server = broker_factory(persistence=True)

    link = MqttLink(server.mqtt_config(), RIG, backoff_initial_s=0.05, backoff_max_s=0.2)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        with Observer(server, client_id="dash", clean_session=False).connect(
            f"{BASE}/events"
        ) as observer:
            await asyncio.sleep(0.3)
        # In a thread: stopping mosquitto blocks, and the encoders must stay fresh.
        await asyncio.to_thread(server.stop)
        await asyncio.sleep(0.3)
        # A feed while the broker is away: its events wait in the gateway's buffer.
        seq = await system.request()
        assert await system.wait_answer(seq, finished) == [0x00, 0x01, 0x02]
        await asyncio.to_thread(server.start)
        with Observer(server, client_id="dash", clean_session=False).connect(
            f"{BASE}/events"
        ) as observer:
            await observer.wait_for(
                has_events("requested", "sent", "accepted", "placed"), 10.0, "buffered events"
            )
        with Observer(server).connect(f"{BASE}/state", f"{BASE}/status") as late:
            await late.wait_for(retained_on(f"{BASE}/state"), 5.0, "state restored")
            await late.wait_for(retained_on(f"{BASE}/status"), 5.0, "status restored")
            assert [m.text() for m in late.on(f"{BASE}/status")] == ["online"]


def _service_config(tmp_path: Path, broker: Broker) -> Path:
    path = tmp_path / "service.toml"
    path.write_text(
        textwrap.dedent(f"""
        [can]
        interface = "virtual"
        channel = "service-{os.getpid()}"
        [robot]
        host = "127.0.0.1"
        status_port = 9
        modbus_port = 9
        [mqtt]
        enabled = true
        host = "{broker.host}"
        port = {broker.port}
        [paths]
        state_dir = "{tmp_path / "state"}"
        [compensation]
        model = "{tmp_path / "state" / "model.json"}"
    """)
    )
    return path


def _start_service(config: Path) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    return subprocess.Popen(
        [RODFEED, "run", "--config", str(config)],
        text=True,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _status_becomes(broker: Broker, text: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with Observer(broker).connect(f"{BASE}/status") as observer:
            time.sleep(0.2)
            if [m.text() for m in observer.on(f"{BASE}/status")][-1:] == [text]:
                return
    raise AssertionError(f"status never became {text!r}")


def test_sigterm_stops_cleanly_with_offline(tmp_path: Path, broker: Broker) -> None:
    config = _service_config(tmp_path, broker)
    process = _start_service(config)
    try:
        _status_becomes(broker, "online")
        with Observer(broker).connect(f"{BASE}/#") as observer:
            time.sleep(0.3)  # subscribed before the stop begins
            process.send_signal(signal.SIGTERM)
            _, err = process.communicate(timeout=15)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and observer.on(f"{BASE}/status")[-1:] == []:
                time.sleep(0.05)
            stop_events = events(observer)
    finally:
        process.kill()
    assert process.returncode == 0, err
    _status_becomes(broker, "offline")
    assert "Traceback" not in err
    # Field report: the stop was said twice, a `stopping` event and the `state` event,
    # with the same time. Once now: the state event.
    said = [e for e in stop_events if "stopping" in (e["event"], e.get("state"))]
    assert [(e["event"], e.get("state")) for e in said] == [("state", "stopping")], said
    seqs = [e["seq"] for e in stop_events]
    assert seqs == sorted(set(seqs)), seqs
    # Field report: after a clean stop the health file still said `degraded` (later
    # `stopping`): it says `stopped`, and `rodfeed health` calls that unhealthy.
    health = json.loads((tmp_path / "state" / "health.json").read_text())
    assert health["state"] == "stopped", health
    checked = subprocess.run(
        [RODFEED, "health", "--config", str(config)], capture_output=True, text=True, check=False
    )
    assert checked.returncode == 1, checked
    assert json.loads(checked.stdout)["state"] == "stopped"


def test_kill_9_leaves_the_will_offline(tmp_path: Path, broker: Broker) -> None:
    process = _start_service(_service_config(tmp_path, broker))
    try:
        _status_becomes(broker, "online")
        process.kill()
        process.wait(timeout=10)
    finally:
        process.kill()
    # The broker sends the will once the keepalive runs out or the socket closes.
    _status_becomes(broker, "offline", timeout_s=40.0)


TEACH_AND_HANG = """
import asyncio, json, sys
from pathlib import Path
from drivers.mqtt import MqttLink
from tests.support.broker import Broker
from tests.support.gateway_harness import running_system
from config.links import MqttConfig

async def main():
    tmp, host, port = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    link = MqttLink(
        MqttConfig(enabled=True, host=host, port=port, allow_commissioning_commands=True),
        "zdy4500lk-01",
    )
    async with running_system(tmp, model=None, mqtt=link):
        print("ready", flush=True)
        await asyncio.sleep(3600)

asyncio.run(main())
"""


async def test_a_taught_point_survives_kill_9(tmp_path: Path, broker: Broker) -> None:
    script = tmp_path / "teach_and_hang.py"
    script.write_text(TEACH_AND_HANG)
    process = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path), broker.host, str(broker.port)],
        cwd=ROOT,
        text=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert process.stdout is not None
        ready = process.stdout.readline().strip()
        if ready != "ready":
            process.kill()
            raise AssertionError(f"the system did not start: {process.communicate()[1][-2000:]}")
        with Observer(broker).connect(f"{BASE}/cmd/teach/result") as observer:
            for n in range(3):
                observer.publish(f"{BASE}/cmd/teach", json.dumps({"id": n, "label": f"p{n}"}))
            await observer.wait_for(lambda m: len(m) >= 3, 10.0, "teach results")
            results = [json.loads(m.payload) for m in observer.messages]
        assert all(r["ok"] for r in results), results
        process.kill()  # no chance to flush anything
        process.wait(timeout=10)
    finally:
        process.kill()
    teaching = parse_teaching_csv((tmp_path / "state" / "teach.csv").read_text())
    assert [v[0] for v in teaching.extra_values] == ["p0", "p1", "p2"]


async def test_mqtt_trouble_never_touches_the_can_side(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    link = MqttLink(broker.mqtt_config(), RIG, backoff_initial_s=0.05, backoff_max_s=0.2)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        await asyncio.to_thread(broker.kill)
        await asyncio.sleep(0.3)
        assert await system.feed(PlcCommand.FEED) == [0x00, 0x01, 0x02]
        await asyncio.to_thread(broker.start)
        assert await system.feed(PlcCommand.UNLOAD) == [0x00, 0x01, 0x02]
