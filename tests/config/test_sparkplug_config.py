"""`[sparkplug]` (interfaces §15): off by default, its ids one topic level each, no
password in the configuration, the TLS files as for `[mqtt]`; `config show` prints it."""

from __future__ import annotations

from pathlib import Path

import pytest

from config import ConfigError, load_config
from gateway.cli.main import main


def test_sparkplug_is_off_by_default_with_the_rig_id_as_edge_node() -> None:
    spark = load_config(environ={}).sparkplug
    assert spark.enabled is False
    assert spark.group_id == "rodfeed"
    assert spark.edge_node_id is None  # the rig id
    assert spark.primary_host_id is None
    assert spark.allow_commands is False


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ('password = "hunter22"', "sparkplug.password: the password is never written"),
        ('group_id = "a/b"', "sparkplug.group_id: must be one MQTT topic level"),
        ('group_id = ""', "sparkplug.group_id"),
        ('edge_node_id = "rig+1"', "sparkplug.edge_node_id"),
        ('primary_host_id = "scada#"', "sparkplug.primary_host_id"),
        ('primary_host_id = "a\\u0007b"', "sparkplug.primary_host_id"),
        (f'group_id = "{"g" * 65}"', "sparkplug.group_id"),
        ('ca_file = "/etc/ca.pem"', "set but tls = false"),
        ('tls = true\ncert_file = "/etc/c.pem"', "cert_file and key_file go together"),
        ('password_file = "/etc/p"', "password_file set but username empty"),
        ("reconnect_initial_ms = 5000\nreconnect_max_ms = 100", "reconnect_initial_ms"),
        ("port = 0", "sparkplug.port"),
        ("allow_motion_commands = true", "sparkplug.allow_motion_commands"),
    ],
)
def test_bad_sparkplug_sections_are_refused_naming_the_key(
    tmp_path: Path, text: str, fragment: str
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(f"[sparkplug]\n{text}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, environ={})
    assert fragment in str(info.value)


def test_the_password_cannot_come_from_the_environment_either() -> None:
    with pytest.raises(ConfigError, match="never written in the configuration"):
        load_config(environ={"RODFEED_SPARKPLUG__PASSWORD": "hunter22"})


def test_config_show_prints_the_section(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "show"]) == 0
    out = capsys.readouterr().out
    section = out.split("[sparkplug]\n", 1)[1].split("\n\n", 1)[0]
    assert 'group_id = "rodfeed" # default' in section
    assert "# edge_node_id: not set  (default)" in section
    assert "# primary_host_id: not set  (default)" in section
    assert "password" in section  # password_file, a path, printed as it is
