"""`rodfeed command` against a running gateway and a real Mosquitto (interfaces §14)."""

from __future__ import annotations

import asyncio
import json
import subprocess
from pathlib import Path

import pytest

from drivers.mqtt import MqttLink
from tests.broker import Broker, broker, broker_factory
from tests.gateway_harness import run, running_system, wait_for
from tests.test_cli import RODFEED

__all__ = ["broker", "broker_factory"]  # fixtures, re-exported for pytest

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


def test_a_signed_command_is_carried_out_and_an_unsigned_one_is_not(
    tmp_path: Path, model: Path, broker: Broker
) -> None:
    key_file = tmp_path / "command.key"
    key_file.write_text(KEY + "\n")
    operator = _config(tmp_path, broker)
    gateway_mqtt = broker.mqtt_config(
        allow_commissioning_commands=True, command_key_file=str(key_file)
    )

    async def body() -> None:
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

    run(body())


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
