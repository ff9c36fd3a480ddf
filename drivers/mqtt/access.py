"""Who the MQTT link is to the broker and what it lets through: whether it logs in with
credentials, the command gate of `[mqtt]` and the command key file it reads (interfaces
§6, §14). Moved out of `drivers.mqtt.link`, which still exports every name.
"""

from __future__ import annotations

from pathlib import Path

from config.links import MqttConfig
from drivers.mqtt.commands import CommandGate, read_key
from drivers.mqtt.errors import MqttConfigError


class CommandKeyError(MqttConfigError):
    """The configured command key file cannot be used (a configuration error)."""


def load_command_key(path: str | Path) -> bytes:
    """The secret of a command key file; `CommandKeyError` naming the file otherwise."""
    try:
        return read_key(Path(path).read_bytes())
    except OSError as exc:
        raise CommandKeyError(f"command key file {path}: {exc.strerror or exc}") from exc
    except ValueError as exc:
        raise CommandKeyError(f"command key file {path}: {exc}") from exc


def has_credentials(config: MqttConfig) -> bool:
    """Whether the broker authenticates us: a user name, or a client certificate (mutual
    TLS; the broker then takes our identity from it)."""
    return bool(config.username) or (config.tls and bool(config.cert_file))


def command_gate(config: MqttConfig, rig_id: str) -> CommandGate:
    """What `config` lets through on rig `rig_id`'s topics, with the key read from
    `command_key_file` if set (a signed command must name `rig_id`)."""
    return CommandGate(
        allow_motion=config.allow_motion_commands,
        allow_commissioning=config.allow_commissioning_commands,
        has_credentials=has_credentials(config),
        key=load_command_key(config.command_key_file) if config.command_key_file else None,
        rig_id=rig_id,
    )
