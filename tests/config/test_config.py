"""The configuration: shipped default, user files, environment, errors that name the key."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from config import ConfigError, load_config
from gateway.cli.main import main
from tests.support.paths import ROOT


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
    config = load_config(ROOT / "config" / "example-rig.toml", environ={})
    assert (config.can.interface, config.can.channel) == ("socketcan", "can0")
    assert config.mqtt.enabled is True
    assert config.paths.state_dir == "/var/lib/rodfeed"


# --- the configuration as an entry point that cannot be broken (interfaces §14) ----------

RODFEED = Path(sys.executable).parent / "rodfeed"


@pytest.fixture
def no_rodfeed_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """The CLI reads os.environ: a RODFEED_ variable of the machine must not decide a test."""
    for name in list(os.environ):
        if name.startswith("RODFEED_"):
            monkeypatch.delenv(name)


def cli_methods(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """`rodfeed methods --config PATH` in-process: its exit status and its stderr."""
    status = main(["methods", "--config", str(path)])
    return status, capsys.readouterr().err


def assert_refused(status: int, err: str, *fragments: str) -> None:
    assert status == 2, err
    assert err.count("\n") == 1, err
    assert err.endswith("\n"), err
    assert "internal error" not in err, err
    assert "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err, err


def test_rodfeed_debug_is_not_a_configuration_key() -> None:
    assert load_config(environ={"RODFEED_DEBUG": "1"}).rig_id == "zdy4500lk-01"
    # Only the named switch: a typo of a key is still an error.
    with pytest.raises(ConfigError, match="RODFEED_DEBUGG"):
        load_config(environ={"RODFEED_DEBUGG": "1"})


def test_the_cli_runs_with_rodfeed_debug_set() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    env["RODFEED_DEBUG"] = "1"
    result = subprocess.run(
        [str(RODFEED), "pose", "--height", "100", "--translation", "0", "--angle", "10"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert set(json.loads(result.stdout)) == {"x", "y", "z", "a", "b", "c"}


DEEP_TOML = {
    "unclosed arrays": "a = " + "[" * 100_000,
    "closed arrays": "a = " + "[" * 5000 + "]" * 5000,
    "inline tables": "a = " + "{ b = " * 5000 + "1" + " }" * 5000,
    "parsable, but deeper than a configuration": "[can]\nchannel = " + "[" * 40 + "]" * 40,
}


@pytest.mark.parametrize("text", DEEP_TOML.values(), ids=DEEP_TOML.keys())
def test_deep_nesting_in_a_file_is_a_config_error(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str], no_rodfeed_env: None
) -> None:
    path = tmp_path / "deep.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"deep\.toml: .*nested deeper than 16"):
        load_config(path, environ={})
    assert_refused(*cli_methods(path, capsys), "deep.toml")


@pytest.mark.parametrize(
    "raw",
    ids=["unclosed arrays", "closed arrays", "objects", "parsable, but deeper"],
    argvalues=[
        "[" * 100_000,
        "[" * 5000 + "]" * 5000,
        '{"a": ' * 5000 + "1" + "}" * 5000,
        "[" * 40 + "]" * 40,
    ],
)
def test_deep_nesting_in_a_variable_is_a_config_error(raw: str) -> None:
    with pytest.raises(ConfigError, match=r"environment variable RODFEED_CAN: nested deeper"):
        load_config(environ={"RODFEED_CAN": raw})


def test_a_variable_name_deeper_than_a_configuration_is_refused() -> None:
    deep = "RODFEED_" + "__".join(["a"] * 3000)
    with pytest.raises(ConfigError, match="more than 16 key segments"):
        load_config(environ={deep: "1", f"{deep}__b": "2"})


@pytest.mark.parametrize(
    "rig_id", ["a/b", "", "+", "#", "rig/", "rig+1", "a#", "a\u0000b", "a\nb", "x" * 65]
)
def test_rig_id_is_one_topic_level(
    tmp_path: Path, rig_id: str, capsys: pytest.CaptureFixture[str], no_rodfeed_env: None
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(f"rig_id = {json.dumps(rig_id)}\n")
    with pytest.raises(ConfigError, match=r"rig\.toml: rig_id: .*(one MQTT topic level|NUL)"):
        load_config(path, environ={})
    with pytest.raises(ConfigError, match=r"RODFEED_RIG_ID: rig_id"):
        load_config(environ={"RODFEED_RIG_ID": rig_id})
    assert_refused(*cli_methods(path, capsys), "rig_id")


NO_JOINT = "[[rig.links]]\nname = 'a'\noffset_mm = [0, 0, 100]\n"
LINKS = {
    "no joint at all": NO_JOINT,
    "no link at all": "[rig]\nlinks = []\n",
    "no angle": NO_JOINT
    + "[[rig.links]]\nname = 'b'\noffset_mm = [0, 0, 0]\nprismatic = 'height'\n"
    + "[[rig.links]]\nname = 'c'\noffset_mm = [0, 0, 0]\nprismatic = 'translation'\n",
    "height twice": NO_JOINT
    + "[[rig.links]]\nname = 'b'\noffset_mm = [0, 0, 0]\nprismatic = 'height'\n"
    + "revolute = 'angle'\n"
    + "[[rig.links]]\nname = 'c'\noffset_mm = [0, 0, 0]\nprismatic = 'height'\n",
    "angle as a prismatic joint": NO_JOINT
    + "[[rig.links]]\nname = 'b'\noffset_mm = [0, 0, 0]\nprismatic = 'height'\n"
    + "revolute = 'translation'\n"
    + "[[rig.links]]\nname = 'c'\noffset_mm = [0, 0, 0]\nprismatic = 'angle'\n",
}


@pytest.mark.parametrize("text", LINKS.values(), ids=LINKS.keys())
def test_the_link_table_drives_each_joint_once(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str], no_rodfeed_env: None
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"rig\.toml: rig\.links: "):
        load_config(path, environ={})
    assert_refused(*cli_methods(path, capsys), "rig.links")


@pytest.mark.parametrize(
    ("text", "keys"),
    ids=lambda value: value.strip().split("\n")[-1] if isinstance(value, str) else "",
    argvalues=[
        # 0x191 is the lift encoder's TPDO1 (0x180 + 0x11).
        ("[can]\nplc_request_id = 0x191\n", ("can.plc_request_id", "sensors.lift.node_id")),
        ("[can]\nplc_answer_id = 0x210\n", ("can.plc_request_id", "can.plc_answer_id")),
        ("[can]\nnmt_id = 0x290\n", ("can.nmt_id", "can.plc_answer_id")),
        ("[can]\nheartbeat_base = 0x180\n", ("can.tpdo1_base", "can.heartbeat_base")),
        # The encoders' EMCY (0x080 + node) and SDO (0x580/0x600 + node), interfaces §9.
        ("[can]\nplc_answer_id = 0x093\n", ("can.plc_answer_id", "sensors.angle.node_id")),
        ("[can]\nplc_request_id = 0x612\n", ("can.plc_request_id", "sensors.translation")),
        ("[can]\ntpdo1_base = 0x600\n", ("can.tpdo1_base", "sensors.lift.node_id")),
    ],
)
def test_can_identifiers_do_not_collide(
    tmp_path: Path,
    text: str,
    keys: tuple[str, str],
    capsys: pytest.CaptureFixture[str],
    no_rodfeed_env: None,
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"rig\.toml: .*CAN id 0x") as info:
        load_config(path, environ={})
    for key in keys:
        assert key in str(info.value)
    assert_refused(*cli_methods(path, capsys), *keys)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[sectors]\nheight_step_mm = 1e-9\n", "sectors.height_step_mm"),
        ("[sectors]\nangle_step_deg = 1e-9\n", "sectors.angle_step_deg"),
        ("[sectors]\nheight_step_mm = 5e-324\n", "sectors.height_step_mm"),
        (
            "[working_range]\nheight_mm = { min = -9e5, max = 9e5 }\n"
            "[sectors]\nheight_step_mm = 1000\n",
            "sectors.height_step_mm",
        ),
        (
            "[working_range]\nheight_mm = { min = -1e308, max = 1e308 }\n",
            "working_range.height_mm.min",
        ),
        ("[can]\nreceive_queue_frames = 1e20\n", "can.receive_queue_frames"),
        ("[can]\nreceive_queue_frames = 100000000000000000000\n", "can.receive_queue_frames"),
        ("[can]\nreceive_queue_frames = 1e18\n", "can.receive_queue_frames"),
        ("[service]\nmax_queued_requests = 1000000000\n", "service.max_queued_requests"),
    ],
)
def test_numbers_that_would_exhaust_memory_are_refused(
    tmp_path: Path, text: str, key: str, capsys: pytest.CaptureFixture[str], no_rodfeed_env: None
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"rig\.toml: .*{re.escape(key)}"):
        load_config(path, environ={})
    assert_refused(*cli_methods(path, capsys), key)


def test_a_sector_step_from_the_environment_names_the_variable() -> None:
    with pytest.raises(ConfigError, match=r"RODFEED_SECTORS__HEIGHT_STEP_MM: sectors\."):
        load_config(environ={"RODFEED_SECTORS__HEIGHT_STEP_MM": "1e-9"})
    with pytest.raises(ConfigError, match=r"RODFEED_CAN__RECEIVE_QUEUE_FRAMES: can\."):
        load_config(environ={"RODFEED_CAN__RECEIVE_QUEUE_FRAMES": "100000000000000000000"})


# Inputs that made load_config raise something other than ConfigError, or load a value
# that breaks the program later.
FILE_HOLES = {
    "an integer of 5000 digits": ("[can]\nbitrate = " + "9" * 5000 + "\n", "rig.toml"),
    "an encoder zero beyond 32 bits": (
        "[sensors.lift]\nzero_count = 99999999999999999999\n",
        "sensors.lift.zero_count",
    ),
    "a sensor range its counts cannot span": (
        "[sensors.lift]\nmin_value = -1e300\nmax_value = 1e300\n",
        "sensors.lift",
    ),
    "a feed point that overflows every pose": (
        "[rig]\nfeed_point_mm = [1e308, 1e308, 0]\n",
        "rig.feed_point_mm.0",
    ),
    "a working range beyond a kilometre": (
        "[working_range]\ntranslation_mm = { min = -1e300, max = 0 }\n",
        "working_range.translation_mm.min",
    ),
    "a NUL in a path": ('[paths]\nstate_dir = "/var/\\u0000lib"\n', "paths.state_dir"),
    "a NUL in a channel": ('[can]\nchannel = "can\\u00000"\n', "can.channel"),
    "a newline in an unknown key": ('[can]\n"a\\nb" = 1\n', "can.a\\nb: unknown key"),
    "an empty unknown key": ('"" = 1\n', 'rig.toml: "": unknown key'),
    "a date for a number": ("[can]\nbitrate = 1979-05-27\n", "can.bitrate"),
    "a datetime for a step": ("[sectors]\nheight_step_mm = 1979-05-27T07:32:00Z\n", "sectors"),
    "an array for a table": ("can = [1, 2]\n", "rig.toml: can:"),
    "a scalar for the link table": ("[rig]\nlinks = 5\n", "rig.links"),
}


@pytest.mark.parametrize(("text", "fragment"), FILE_HOLES.values(), ids=FILE_HOLES.keys())
def test_bad_values_in_a_file_are_config_errors(
    tmp_path: Path,
    text: str,
    fragment: str,
    capsys: pytest.CaptureFixture[str],
    no_rodfeed_env: None,
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path, environ={})
    assert fragment in str(info.value)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)
    assert_refused(*cli_methods(path, capsys), fragment)


ENV_HOLES = {
    "an integer of 5000 digits in JSON": ("RODFEED_CAN", '{"bitrate": ' + "9" * 5000 + "}"),
    "a value that is not UTF-8": ("RODFEED_CAN__CHANNEL", "can\udcff0"),
    "a name that is not UTF-8": ("RODFEED_CAN__CHAN\udcffNEL", "can0"),
    "a NUL from JSON": ("RODFEED_PATHS", '{"state_dir": "/var/\\u0000"}'),
    "a lone surrogate from JSON": ("RODFEED_CAN", '{"channel": "\\ud800"}'),
    "a newline in the name": ("RODFEED_CAN__CHAN\nNEL", "can0"),
    "a table set to a scalar": ("RODFEED_SENSORS", "5"),
    "only the prefix": ("RODFEED_", "1"),
    "an empty segment": ("RODFEED_CAN____CHANNEL", "can0"),
}


@pytest.mark.parametrize(("name", "raw"), ENV_HOLES.values(), ids=ENV_HOLES.keys())
def test_bad_variables_are_config_errors(name: str, raw: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(environ={name: raw})
    message = str(info.value)
    assert message.startswith("environment variable RODFEED_"), message
    assert "\n" not in message


def test_a_file_that_is_not_a_regular_configuration(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read configuration: Is a directory"):
        load_config(tmp_path, environ={})
    with pytest.raises(ConfigError, match=r"cannot read configuration: .*NUL"):
        load_config(str(tmp_path / "a\x00b.toml"), environ={})
    with pytest.raises(ConfigError, match=r"/dev/zero: larger than 256 KiB"):
        load_config("/dev/zero", environ={})
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"# ok\nrig_id = '\xe9'\n")
    with pytest.raises(ConfigError, match=r"latin\.toml: not UTF-8 text \(line 2\)"):
        load_config(latin, environ={})


def test_a_byte_order_mark_is_not_an_error(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(b"\xef\xbb\xbfrig_id = 'rig-7'\n")
    assert load_config(path, environ={}).rig_id == "rig-7"


def test_a_check_across_layers_names_the_layer_that_set_it_last(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("[compensation.paper]\neta1 = 0.5\nomega = 2.0\n")
    with pytest.raises(ConfigError, match=r"^environment variable RODFEED_COMPENSATION__PAPER__"):
        load_config(path, environ={"RODFEED_COMPENSATION__PAPER__ETA1": "0.7"})


@pytest.mark.parametrize(
    "text",
    [
        "[rig]\nlinks = [" + "{}, " * 60_000 + "]\n",
        "[working_range]\nexclusions = [" + "{}, " * 60_000 + "]\n",
        "[can]\n" + "".join(f"k{i} = 1\n" for i in range(20_000)),
    ],
    ids=["link tables", "exclusions", "unknown keys"],
)
def test_a_file_of_a_thousand_errors_is_refused_at_once(tmp_path: Path, text: str) -> None:
    # pydantic lists every error of a document: for 340 000 empty link tables in a
    # megabyte that took 10 s and 800 MB, and 340 000 exclusions loaded.
    path = tmp_path / "rig.toml"
    path.write_text(text)
    started = time.perf_counter()
    with pytest.raises(ConfigError, match=r"rig\.toml: more than 10000 values"):
        load_config(path, environ={})
    assert time.perf_counter() - started < 2.0
    with pytest.raises(ConfigError, match=r"RODFEED_RIG__LINKS: more than 10000 values"):
        load_config(environ={"RODFEED_RIG__LINKS": "[" + "{}," * 20_000 + "{}]"})
