"""The configuration: shipped default, user files, environment, errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from config import ConfigError, load_config


def test_shipped_default_is_the_zdy4500lk() -> None:
    config = load_config(environ={})
    assert config.rig_id == "zdy4500lk-01"
    assert config.rig.feed_point_mm == (407.0, 0.0, 260.0)
    assert config.rig.gripper_c0_deg == -90.0
    assert config.sensors.lift.coefficient == 0.048303345
    assert config.sensors.translation.coefficient == 0.048348992
    assert config.sensors.angle.coefficient == 0.086289549
    assert (config.sensors.lift.zero_count, config.sensors.lift.zero_value) == (0, 0.0)
    assert [
        s.node_id for s in (config.sensors.lift, config.sensors.translation, config.sensors.angle)
    ] == [0x11, 0x12, 0x13]
    assert config.can.interface == "virtual"
    assert config.mqtt.allow_motion_commands is False


def test_models_are_frozen() -> None:
    config = load_config(environ={})
    with pytest.raises(ValidationError):
        config.can.channel = "can1"  # type: ignore[misc]


def test_a_file_may_set_only_some_keys(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text('rig_id = "rig-7"\n[can]\ninterface = "socketcan"\nchannel = "can0"\n')
    config = load_config(path, environ={})
    assert (config.rig_id, config.can.interface, config.can.channel) == (
        "rig-7",
        "socketcan",
        "can0",
    )
    assert config.can.bitrate == 500_000
    assert len(config.rig.links) == 4


def test_environment_overrides_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text('[can]\nchannel = "can0"\n')
    env = {
        "RODFEED_CAN__CHANNEL": "can1",
        "RODFEED_CAN__BITRATE": "250000",
        "RODFEED_MQTT__ENABLED": "true",
        "RODFEED_RIG_ID": "0",
    }
    config = load_config(path, environ=env)
    assert (config.can.channel, config.can.bitrate, config.mqtt.enabled, config.rig_id) == (
        "can1",
        250_000,
        True,
        "0",
    )


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("[can]\nchanel = 'x'\n", "rig.toml: can.chanel: unknown key"),
        ("[can]\nbitrate = -5\n", "rig.toml: can.bitrate: Input should be greater than 0"),
        ("[sensors.lift]\ncoefficient = 0\n", "rig.toml: sensors.lift.coefficient"),
        ("[compensation.paper]\neta1 = 0.7\n", "eta1 + eta2 must be 1"),
        ("[compensation.paper]\ntau = 0.5\n", "rig.toml: compensation.paper.tau"),
        ("[working_range]\nheight_mm = { min = 5, max = 1 }\n", "working_range.height_mm"),
        ("[can\n", "rig.toml: invalid TOML"),
        ("[rig]\nangle_sign = 2\n", "rig.toml: rig.angle_sign"),
    ],
)
def test_errors_name_the_key_and_the_file(tmp_path: Path, text: str, fragment: str) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path, environ={})
    assert fragment in str(info.value)
    assert str(tmp_path) in str(info.value)


def test_environment_errors_name_the_variable() -> None:
    with pytest.raises(ConfigError, match=r"environment variable RODFEED_CAN__CHANEL: can\.chanel"):
        load_config(environ={"RODFEED_CAN__CHANEL": "x"})
    with pytest.raises(ConfigError, match=r"RODFEED_ROBOT__STATUS_PORT: robot\.status_port"):
        load_config(environ={"RODFEED_ROBOT__STATUS_PORT": "eighty"})


def test_missing_file_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "nope.toml", environ={})


def test_the_example_rig_configuration_loads() -> None:
    config = load_config(Path(__file__).parents[1] / "config" / "example-rig.toml", environ={})
    assert (config.can.interface, config.can.channel) == ("socketcan", "can0")
    assert config.mqtt.enabled is True
    assert config.paths.state_dir == "/var/lib/rodfeed"
