"""MQTT for the dashboards and operators (interfaces §6, §10, §14).

Modules, pure first:

* `commands`  — the command schema of ``cmd/<name>``: size, nesting, fields, what the
                configuration allows, signatures (`CommandGate`, `sign`); no broker.
* `outbox`    — the bounded queue between the publishing API and the publisher.
* `transport` — the edge to aiomqtt: the client factory and the error translation; the
                only module that imports aiomqtt.
* `link`      — `MqttLink`: the gateway's connection (retained state, events, commands).
* `client`    — `send_command`: one command published and its result awaited, for
                `rodfeed command`.

Error tree (everything this package raises for the broker's sake derives from
`MqttLinkError`; the link keeps it as `last_error` instead of raising)::

    MqttLinkError
    ├── MqttConnectError             could not connect: refused, unreachable, TLS failed,
    │                                CONNACK refused (bad credentials, not authorised)
    ├── MqttConnectionLostError      the link broke after connecting: the broker went
    │                                away, a publish or subscribe was not acknowledged
    └── MqttCommandTimeout           a command was published but no result came in time

aiomqtt's `MqttError` and `OSError` are translated at the edge (`transport`) with
``raise ... from``. A refused command is data (`commands.CommandRefusal`), not an error.
"""

from __future__ import annotations

from drivers.backoff import backoff_delay_s
from drivers.mqtt.commands import (
    COMMAND_NAMES,
    COMMISSIONING_COMMANDS,
    MOTION_COMMANDS,
    Command,
    CommandGate,
    CommandRefusal,
)
from drivers.mqtt.errors import (
    MqttCommandTimeout,
    MqttConnectError,
    MqttConnectionLostError,
    MqttLinkError,
)
from drivers.mqtt.link import MqttLink, MqttLinkStats

__all__ = [
    "COMMAND_NAMES",
    "COMMISSIONING_COMMANDS",
    "MOTION_COMMANDS",
    "Command",
    "CommandGate",
    "CommandRefusal",
    "MqttCommandTimeout",
    "MqttConnectError",
    "MqttConnectionLostError",
    "MqttLink",
    "MqttLinkError",
    "MqttLinkStats",
    "backoff_delay_s",
]
