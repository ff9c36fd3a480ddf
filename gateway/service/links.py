"""The gateway's links to the world, built from the configuration (`Links.from_config`)
or handed in by tests and the demo (a virtual CAN port, the fake robot)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from config.schema import RodfeedConfig
from drivers.can.bus import CanPort, PythonCanPort
from drivers.can.master import CanopenMaster
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.mqtt import MqttLink

if TYPE_CHECKING:  # imported where it is built: protobuf only with [sparkplug] enabled
    from drivers.sparkplug.edge import SparkplugEdge


@dataclass
class Links:
    """The gateway's links to the world (the MQTT one and the Sparkplug edge node
    optional).

    `devices`: the CANopen master on the CAN port (interfaces §9). Without it (a port
    that replays a log, in tests) nodes are started without being identified.
    `sparkplug`: the edge node of `[sparkplug]` (interfaces §15), its metrics those of
    `gateway.telemetry.sparkplug`.
    """

    can: CanPort
    status: StatusClient
    mailbox: MailboxClient
    mqtt: MqttLink | None = None
    devices: CanopenMaster | None = None
    sparkplug: SparkplugEdge | None = None

    @classmethod
    def from_config(cls, config: RodfeedConfig) -> Links:
        status = StatusClient(config.robot)
        mqtt = MqttLink(config.mqtt, config.rig_id) if config.mqtt.enabled else None
        port = PythonCanPort(config.can)
        devices = CanopenMaster(port, config.can, config.sensors)
        sparkplug = None
        if config.sparkplug.enabled:
            from gateway.telemetry.sparkplug import edge_for  # noqa: PLC0415 - protobuf

            sparkplug = edge_for(config)
        return cls(port, status, MailboxClient(config.robot, status), mqtt, devices, sparkplug)
