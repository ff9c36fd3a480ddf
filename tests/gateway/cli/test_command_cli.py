"""`rodfeed command` against a running gateway and a real Mosquitto (interfaces §14)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import textwrap
from pathlib import Path
from typing import Any

import pytest

from drivers.mqtt import MqttLink
from tests.support.broker import Broker, Observer, Received
from tests.support.cli import RODFEED
from tests.support.gateway_harness import running_system, wait_for

RIG = "zdy4500lk-01"
KEY = "9f2d6c1e0b7a4f3e8d5c2b1a0f9e8d7c6b5a4f3e2d1c0b9a8f7e6d5c4b3a2f1e"


def _config(tmp_path: Path, broker: Broker) -> Path:
    path = tmp_path / "operator.toml"
    path.write_text(f'[mqtt]\nenabled = true\nhost = "{broker.host}"\nport = {broker.port}\n')
    return path


async def _command(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return await asyncio.to_thread(
        subprocess.run,
        [RODFEED, "command", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


async def test_a_signed_command_is_carried_out_and_an_unsigned_one_is_not(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    key_file = tmp_path / "command.key"
    key_file.write_text(KEY + "\n")
    operator = _config(tmp_path, broker)
    gateway_mqtt = broker.mqtt_config(
        allow_commissioning_commands=True, command_key_file=str(key_file)
    )

    link = MqttLink(gateway_mqtt, RIG)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        await wait_for(lambda: link.connected, 5.0, "link")
        unsigned = await _command("zero", "sensor=lift", "value=150", "--config", operator)
        assert unsigned.returncode == 1, unsigned.stderr
        assert "must be signed" in json.loads(unsigned.stdout)["error"]
        signed = await _command(
            "zero", "sensor=lift", "value=150", "--key-file", key_file, "--config", operator
        )
        assert signed.returncode == 0, signed.stdout + signed.stderr
        result = json.loads(signed.stdout)
        assert result["ok"] is True
        assert result["result"]["zero_value"] == 150.0
        state_dir = Path(system.config.paths.state_dir)
        assert json.loads((state_dir / "calibration.json").read_text())["lift"][
            "zero_value"
        ] == pytest.approx(150.0)
        aborted = await _command("abort", "--config", operator)
        assert aborted.returncode == 0, aborted.stdout
        assert json.loads(aborted.stdout)["ok"] is True


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["fly"], "unknown command 'fly'"),
        (["zero", "sensor=lift", "value=x"], "value"),
        (["zero", "sensor=height", "value=1"], "sensor"),
        (["feed", "rod=-1"], "rod"),
        (["teach", "label"], "expected FIELD=VALUE"),
        (["teach", "label=a", "label=b"], "given twice"),
        (["reload", "--key-file", "/nonexistent/key"], "command key file"),
        (["reload", "--timeout", "0"], "greater than"),
        (["reload", "rig=another-rig"], "rig_id"),
        (["reload", "command=zero"], "command"),
    ],
)
def test_bad_input_is_refused_before_anything_is_sent(args: list[str], fragment: str) -> None:
    result = subprocess.run(
        [RODFEED, "command", *args], capture_output=True, text=True, timeout=30, check=False
    )
    assert result.returncode == 2, result.stdout
    assert fragment in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_no_broker_is_a_runtime_failure(tmp_path: Path) -> None:
    config = tmp_path / "nowhere.toml"
    config.write_text('[mqtt]\nhost = "127.0.0.1"\nport = 9\n')
    result = subprocess.run(
        [RODFEED, "command", "abort", "--config", str(config), "--timeout", "2"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert result.returncode == 1
    assert "cannot connect" in json.loads(result.stdout)["error"]


# -- a signed command is its rig's, once, over restarts --------------------------------------


def _service_config(tmp_path: Path, broker: Broker, rig: str, key_file: Path) -> Path:
    path = tmp_path / f"{rig}.toml"
    path.write_text(
        textwrap.dedent(f"""
        rig_id = "{rig}"
        [can]
        interface = "virtual"
        channel = "replay-{os.getpid()}-{rig}"
        [robot]
        host = "127.0.0.1"
        status_port = 9
        modbus_port = 9
        [mqtt]
        enabled = true
        host = "{broker.host}"
        port = {broker.port}
        allow_commissioning_commands = true
        command_key_file = "{key_file}"
        [paths]
        state_dir = "{tmp_path / rig / "state"}"
        [compensation]
        model = "{tmp_path / rig / "no-model.json"}"
        """)
    )
    return path


def _start(config: Path) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    return subprocess.Popen(
        [RODFEED, "run", "--config", str(config)],
        text=True,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


async def _status(broker: Broker, rig: str, text: str) -> None:
    """Until the rig's (retained) status says `text`."""
    with Observer(broker).connect(f"rodfeed/{rig}/status") as observer:
        await observer.wait_for(
            lambda ms: [m.text() for m in ms][-1:] == [text], 30.0, f"{rig} {text}"
        )


async def _result(observer: Observer, rig: str, name: str, command_id: object) -> dict[str, Any]:
    topic = f"rodfeed/{rig}/cmd/{name}/result"

    def answered(messages: list[Received]) -> bool:
        return any(
            m.topic == topic and json.loads(m.payload).get("id") == command_id for m in messages
        )

    found = await observer.wait_for(answered, 15.0, f"the result of {command_id} on {rig}")
    return next(
        json.loads(m.payload)
        for m in found
        if m.topic == topic and json.loads(m.payload).get("id") == command_id
    )


async def test_a_signed_command_is_carried_out_by_its_rig_once_even_over_a_restart(
    tmp_path: Path, broker: Broker
) -> None:
    """Two `rodfeed run` sharing one key (as the dashboard signs for every rig): what
    `rodfeed command` signed for rig-a is refused by rig-b, and by rig-a itself once
    killed (-9) and started again within the clock skew."""
    key_file = tmp_path / "command.key"
    key_file.write_text(KEY + "\n")
    operator = tmp_path / "operator.toml"
    operator.write_text(
        f'rig_id = "rig-a"\n[mqtt]\nenabled = true\nhost = "{broker.host}"\nport = {broker.port}\n'
    )
    configs = {rig: _service_config(tmp_path, broker, rig, key_file) for rig in ("rig-a", "rig-b")}
    services = {rig: _start(config) for rig, config in configs.items()}

    async def body() -> None:
        for rig in services:
            await _status(broker, rig, "online")
        with Observer(broker).connect("rodfeed/+/cmd/#") as observer:
            sent = await _command(
                "reload", "--key-file", key_file, "--config", operator, "--timeout", "15"
            )
            assert sent.returncode == 0, sent.stdout + sent.stderr
            captured = observer.on("rodfeed/rig-a/cmd/reload")
            assert len(captured) == 1
            payload = captured[0].payload
            command_id = json.loads(payload)["id"]

            # The same bytes on another rig's topic: that rig refuses them.
            observer.publish("rodfeed/rig-b/cmd/reload", payload)
            other = await _result(observer, "rig-b", "reload", command_id)
            assert other["ok"] is False, other
            assert "another rig" in other["error"]

            # rig-a killed and started again: the nonce it accepted is still known.
            services["rig-a"].kill()
            services["rig-a"].wait(timeout=10)
            await _status(broker, "rig-a", "offline")  # its will: the old process is gone
            services["rig-a"] = _start(configs["rig-a"])
            await _status(broker, "rig-a", "online")
            before = len(observer.on("rodfeed/rig-a/cmd/reload/result"))
            observer.publish("rodfeed/rig-a/cmd/reload", payload)
            await observer.wait_for(
                lambda _: len(observer.on("rodfeed/rig-a/cmd/reload/result")) > before,
                15.0,
                "the replay's result",
            )
            again = json.loads(observer.on("rodfeed/rig-a/cmd/reload/result")[-1].payload)
            assert again["id"] == command_id
            assert again["ok"] is False, again
            assert "used before" in again["error"]

    try:
        await body()
    finally:
        for process in services.values():
            process.kill()
            _, err = process.communicate(timeout=10)
            assert "Traceback" not in err, err


@pytest.mark.parametrize(
    ("content", "fragment"), [(None, "No such file"), ("too short\n", "at least 16")]
)
def test_a_command_key_file_that_cannot_be_used_stops_the_start(
    tmp_path: Path, broker: Broker, content: str | None, fragment: str
) -> None:
    key_file = tmp_path / "command.key"
    if content is not None:
        key_file.write_text(content)
    config = _service_config(tmp_path, broker, "rig-a", key_file)
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    done = subprocess.run(
        [RODFEED, "run", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )
    assert done.returncode == 2, done.stderr
    assert "command key file" in done.stderr
    assert fragment in done.stderr
    assert "Traceback" not in done.stderr
