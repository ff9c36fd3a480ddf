"""What the framing of every protocol on the rig's CAN bus shares (interfaces §4):
the `Frame`, the identifiers (`CanLayout`) and `Malformed`. Pure: no bus, no clock, no I/O.

The framing itself is one module per protocol, each pure: `canopen_frames` (the encoder
nodes' NMT, heartbeat, TPDO1, EMCY and SDO frames), `plc_frames` (the PLC's requests
and the gateway's answers) and `error_frames` (SocketCAN's error frames).
`events.classify` routes a received frame by its identifier to its protocol's decoder.
A decoder never raises for what came off the wire: a frame that breaks the contract is
`Malformed`, so a bad frame cannot kill the reader that feeds the gateway.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from config.base import EMCY_BASE, SDO_REQUEST_BASE, SDO_RESPONSE_BASE

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorsConfig


@dataclass(frozen=True, slots=True)
class Frame:
    """A classical CAN frame, as the port hands it out and takes it in.

    `timestamp_s` is the receive time given by the driver (epoch seconds for SocketCAN);
    on send it is ignored unless the port preserves timestamps (simulations, replays).
    For an error frame, `arbitration_id` holds the SocketCAN error class bits.
    """

    arbitration_id: int
    data: bytes = b""
    timestamp_s: float = 0.0
    is_error_frame: bool = False
    is_remote: bool = False
    # The contract uses 11-bit ids only; a 29-bit frame is never one of ours.
    is_extended_id: bool = False


@dataclass(frozen=True, slots=True)
class Malformed:
    """A frame on one of our ids that breaks the contract of interfaces §4."""

    frame: Frame
    reason: str


@dataclass(frozen=True, slots=True)
class CanLayout:
    """The identifiers of interfaces §4 and which encoder node is which sensor."""

    tpdo1_base: int = 0x180
    heartbeat_base: int = 0x700
    nmt_id: int = 0x000
    plc_request_id: int = 0x210
    plc_answer_id: int = 0x290
    # The predefined connection set of CiA 301: constants of the configuration, which
    # claims them in its check that no two ids collide.
    emcy_base: int = EMCY_BASE
    sdo_response_base: int = SDO_RESPONSE_BASE
    sdo_request_base: int = SDO_REQUEST_BASE
    sensor_nodes: Mapping[int, SensorName] = field(
        default_factory=lambda: {0x11: "lift", 0x12: "translation", 0x13: "angle"}, hash=False
    )

    @classmethod
    def from_config(cls, can: CanConfig, sensors: SensorsConfig) -> CanLayout:
        return cls(
            tpdo1_base=can.tpdo1_base,
            heartbeat_base=can.heartbeat_base,
            nmt_id=can.nmt_id,
            plc_request_id=can.plc_request_id,
            plc_answer_id=can.plc_answer_id,
            sensor_nodes={
                sensors.lift.node_id: "lift",
                sensors.translation.node_id: "translation",
                sensors.angle.node_id: "angle",
            },
        )

    # Identifier → (what, node): one dict lookup per frame instead of a scan, since
    # classify runs for every frame on the bus.
    routes: Mapping[int, tuple[str, int]] = field(init=False, hash=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        routes: dict[int, tuple[str, int]] = {}
        for node_id in self.sensor_nodes:
            routes[self.tpdo1_base + node_id] = ("tpdo", node_id)
            routes[self.heartbeat_base + node_id] = ("heartbeat", node_id)
            routes[self.emcy_base + node_id] = ("emcy", node_id)
            routes[self.sdo_response_base + node_id] = ("sdo_response", node_id)
            routes[self.sdo_request_base + node_id] = ("sdo_request", node_id)
        routes[self.plc_request_id] = ("plc_request", 0)
        routes[self.plc_answer_id] = ("plc_answer", 0)
        routes[self.nmt_id] = ("nmt", 0)
        object.__setattr__(self, "routes", routes)

    def tpdo1_id(self, node_id: int) -> int:
        return self.tpdo1_base + node_id

    def heartbeat_id(self, node_id: int) -> int:
        return self.heartbeat_base + node_id

    def emcy_id(self, node_id: int) -> int:
        return self.emcy_base + node_id

    def sdo_request_id(self, node_id: int) -> int:
        return self.sdo_request_base + node_id

    def sdo_response_id(self, node_id: int) -> int:
        return self.sdo_response_base + node_id


def check_byte(name: str, value: int) -> None:
    """An encoder's argument that goes on the wire as one byte."""
    if not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be 0..255, got {value}")
