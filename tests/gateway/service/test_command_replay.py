"""A signed command is carried out once, by the rig it names (interfaces §14, §15).

End to end (the gateway of `tests.gateway_harness` on a real Mosquitto): a command the
dashboard signed for one rig is refused by another that shares the key, and a zero
`rodfeed command` signed, which a gateway accepted, is refused by the same gateway after
a restart (its nonce is in the state directory). The gate and the nonce file on their
own: tests/drivers/mqtt/test_command_nonces.py; the real `rodfeed run`, killed and started again:
tests/gateway/cli/test_command_cli.py.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import subprocess
from pathlib import Path
from typing import Any

from drivers.mqtt import MqttLink
from gateway.dashboard import actions
from tests.support.broker import Broker, Observer
from tests.support.cli import RODFEED
from tests.support.gateway_harness import running_system, wait_for

KEY = b"one-key-for-the-whole-fleet-0123456789"
ZERO = (RODFEED, "command", "zero", "sensor=lift", "value=150")
RIG = "zdy4500lk-01"


def _keyed(tmp_path: Path, broker: Broker, rig: str) -> MqttLink:
    key_file = tmp_path / "command.key"
    key_file.write_bytes(KEY + b"\n")
    config = broker.mqtt_config(allow_commissioning_commands=True, command_key_file=str(key_file))
    return MqttLink(config, rig)


def _answers(observer: Observer, rig: str, name: str) -> list[dict[str, Any]]:
    return [json.loads(m.payload) for m in observer.on(f"rodfeed/{rig}/cmd/{name}/result")]


async def _answer(observer: Observer, rig: str, name: str, count: int) -> dict[str, Any]:
    await observer.wait_for(
        lambda _: len(_answers(observer, rig, name)) >= count, 10.0, f"{name} result {count}"
    )
    return _answers(observer, rig, name)[count - 1]


def _teach(rig: str, label: str) -> bytes:
    """What the dashboard page publishes for a teach on `rig`, signed."""
    _, payload = actions.build("teach", rig, {"label": label}, KEY, dt.datetime.now(dt.UTC))
    return json.dumps(payload).encode()


async def test_what_the_dashboard_signed_for_one_rig_another_rig_refuses(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    link = _keyed(tmp_path, broker, "rig-b")
    with Observer(broker).connect("rodfeed/rig-b/cmd/+/result") as observer:
        async with running_system(tmp_path, model=model, mqtt=link) as system:
            await wait_for(lambda: link.connected, 5.0, "link")
            observer.publish("rodfeed/rig-b/cmd/teach", _teach("rig-a", "for-a"))
            refused = await _answer(observer, "rig-b", "teach", 1)
            assert refused["ok"] is False, refused
            assert "another rig" in refused["error"]
            assert "'rig-a'" in refused["error"]
            teaching = Path(system.config.paths.state_dir) / "teach.csv"
            assert not teaching.exists()
            # Signed for rig-b, by the same page with the same key: carried out.
            observer.publish("rodfeed/rig-b/cmd/teach", _teach("rig-b", "for-b"))
            done = await _answer(observer, "rig-b", "teach", 2)
            assert done["ok"] is True, done
            assert "for-b" in teaching.read_text()


async def test_a_signed_zero_accepted_before_a_restart_is_refused_after_it(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    """`rodfeed command zero sensor=lift value=150`, signed, carried out; the gateway
    stops and starts again on the same state directory; the same message, published
    again within the clock skew, is refused and the zero point stays as it was."""
    operator = tmp_path / "operator.toml"
    operator.write_text(f'[mqtt]\nenabled = true\nhost = "{broker.host}"\nport = {broker.port}\n')
    key_file = tmp_path / "command.key"
    calibration = tmp_path / "state" / "calibration.json"

    async def second(payload: bytes) -> dict[str, Any]:
        link = _keyed(tmp_path, broker, RIG)
        with Observer(broker).connect(f"rodfeed/{RIG}/cmd/+/result") as observer:
            async with running_system(tmp_path, model=model, mqtt=link):
                await wait_for(lambda: link.connected, 5.0, "link")
                observer.publish(f"rodfeed/{RIG}/cmd/zero", payload)
                return await _answer(observer, RIG, "zero", 1)

    link = _keyed(tmp_path, broker, RIG)
    with Observer(broker).connect(f"rodfeed/{RIG}/cmd/zero") as observer:
        async with running_system(tmp_path, model=model, mqtt=link):
            await wait_for(lambda: link.connected, 5.0, "link")
            done = await asyncio.to_thread(
                subprocess.run,
                [*ZERO, "--key-file", str(key_file), "--config", str(operator)],
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
            )
            assert done.returncode == 0, done.stdout + done.stderr
        payload = observer.on(f"rodfeed/{RIG}/cmd/zero")[0].payload
    zeroed = json.loads(calibration.read_text())["lift"]
    replay = await second(payload)
    assert replay["ok"] is False, replay
    assert "used before" in replay["error"]
    assert json.loads(calibration.read_text())["lift"] == zeroed
    assert (tmp_path / "state" / "command-nonces").exists()
