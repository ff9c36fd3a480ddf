"""MQTT for the dashboards and operators (interfaces §6, §10, §14).

Modules, pure first:

* `commands`  — the command schema of ``cmd/<name>``: size, nesting, fields, what the
                configuration allows, signatures bound to a rig (`CommandGate`, `sign`);
                no broker.
* `nonces`    — `NonceFile`: the nonces of accepted signed commands in the state
                directory, appended and fsynced before the command runs, so a restart
                does not forget them.
* `outbox`    — the bounded queue between the publishing API and the publisher.
* `transport` — the edge to aiomqtt: the TLS context, the client factory, the connect
                and the error translation; the only module that imports aiomqtt.
* `link`      — `MqttLink`: the gateway's connection (retained state, events, commands).
* `client`    — `send_command`: one command published and its result awaited, for
                `rodfeed command`.

Error tree (everything this package raises for the broker's sake derives from
`MqttLinkError`; the link keeps it as `last_error` instead of raising)::

    MqttLinkError
    ├── MqttConfigError              a file of [mqtt] cannot be used: a configuration
    │   │                            error, raised at construction (exit 2), never retried
    │   ├── CommandKeyError          command_key_file (in `link`)
    │   └── MqttTlsConfigError       ca_file, cert_file, key_file: unreadable, not PEM,
    │                                encrypted, key not matching the certificate
    ├── MqttConnectError             could not connect: refused, unreachable,
    │   │                            CONNACK refused (bad credentials, not authorised)
    │   └── MqttTlsError             the TLS handshake failed; `.failure` (`TlsFailure`):
    │                                untrusted CA, host name, expired, not yet valid, our
    │                                client certificate required or refused, handshake
    ├── MqttConnectionLostError      the link broke after connecting: the broker went
    │                                away, a publish or subscribe was not acknowledged
    └── MqttCommandTimeout           a command was published but no result came in time

aiomqtt's `MqttError` and `OSError` are translated at the edge (`transport`) with
``raise ... from``. A refused command is data (`commands.CommandRefusal`), not an error;
so is a nonce that cannot be kept on disk (`commands.NonceStoreError`, raised by the
store and turned into its command's refusal by the gate, never out of it).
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
    MqttConfigError,
    MqttConnectError,
    MqttConnectionLostError,
    MqttLinkError,
    MqttTlsConfigError,
    MqttTlsError,
    TlsFailure,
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
    "MqttConfigError",
    "MqttConnectError",
    "MqttConnectionLostError",
    "MqttLink",
    "MqttLinkError",
    "MqttLinkStats",
    "MqttTlsConfigError",
    "MqttTlsError",
    "TlsFailure",
    "backoff_delay_s",
]
