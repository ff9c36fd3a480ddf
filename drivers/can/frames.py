"""Pure framing of the rig's CAN traffic (interfaces §4): no bus, no clock, no I/O.

`classify(frame, layout)` turns a driver-neutral `Frame` into a domain event. It never
raises for what came off the wire: a frame that breaks the contract is `Malformed`, so a
bad frame cannot kill the reader that feeds the gateway. The `encode_*` functions are the
inverse, used by the gateway (NMT start, PLC answers) and by the simulated rig and tests.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING

from compensation.errors import Reason
from config.base import EMCY_BASE, SDO_REQUEST_BASE, SDO_RESPONSE_BASE
from drivers.can.sdo import SDO_FRAME_BYTES

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorsConfig

_INT32_LE = struct.Struct("<i")
_UINT16_LE = struct.Struct("<H")
# EMCY (CiA 301): error code u16 LE, error register u8, 5 bytes manufacturer-specific.
_EMCY = struct.Struct("<HB5s")
EMCY_FRAME_BYTES = 8

NMT_START_REMOTE_NODE = 0x01
# Node 0 in an NMT command addresses every node.
NMT_ALL_NODES = 0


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


class NmtState(IntEnum):
    """The state byte of a CANopen heartbeat."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class PlcCommand(IntEnum):
    FEED = 0x01
    UNLOAD = 0x02
    ABORT = 0x03


class Outcome(IntEnum):
    """Byte 2 of the PLC answer; 0x80 and above are refusals or failures."""

    TARGET_SENT = 0x00
    ACCEPTED = 0x01
    PLACED = 0x02
    # The refusals are the core's reason codes: one definition for the wire and the maths.
    SENSOR_STALE = Reason.SENSOR_STALE.value
    OUT_OF_RANGE = Reason.OUT_OF_RANGE.value
    ROBOT_NOT_READY = Reason.ROBOT_NOT_READY.value
    NO_COMPENSATION = Reason.NO_COMPENSATION.value
    IMPLAUSIBLE = Reason.IMPLAUSIBLE.value
    ROBOT_TIMEOUT = Reason.ROBOT_TIMEOUT.value
    ABORTED = Reason.ABORTED.value
    # Not a reason of the core: the gateway's queue of waiting requests is full.
    BUSY = 0x88

    @property
    def is_failure(self) -> bool:
        return self >= 0x80


class BusState(IntEnum):
    """The controller's fault confinement state, as far as error frames tell it."""

    ACTIVE = 0
    WARNING = 1
    PASSIVE = 2
    BUS_OFF = 3


# SocketCAN error classes (linux/can/error.h), in the error frame's CAN id.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# Controller status, data[1] when CAN_ERR_CRTL is set.
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
CAN_ERR_DLC = 8


@dataclass(frozen=True, slots=True)
class TpdoPosition:
    """TPDO1 of a CiA 406 encoder: the raw position count."""

    node_id: int
    count: int
    timestamp_s: float


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node_id: int
    state: NmtState
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class NmtCommand:
    """A command on the NMT id (what the gateway sends; the simulated rig decodes it)."""

    command: int
    node_id: int
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class PlcRequest:
    command: PlcCommand
    sequence: int
    rod_index: int
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class PlcAnswer:
    command: PlcCommand
    sequence: int
    outcome: Outcome
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class BusErrorInfo:
    """A SocketCAN error frame, decoded. `class_bits` is the error frame's id."""

    class_bits: int
    data: bytes
    timestamp_s: float = 0.0

    @property
    def controller_bits(self) -> int:
        if self.class_bits & CAN_ERR_CRTL and len(self.data) > 1:
            return self.data[1]
        return 0

    @property
    def bus_off(self) -> bool:
        return bool(self.class_bits & CAN_ERR_BUSOFF)

    @property
    def restarted(self) -> bool:
        return bool(self.class_bits & CAN_ERR_RESTARTED)

    @property
    def error_passive(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE))

    @property
    def error_warning(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING))

    @property
    def back_to_active(self) -> bool:
        return bool(self.controller_bits & CAN_ERR_CRTL_ACTIVE)

    @property
    def controller_overflow(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW))

    @property
    def no_ack(self) -> bool:
        return bool(self.class_bits & CAN_ERR_ACK)

    @property
    def error_counts(self) -> tuple[int, int] | None:
        """(tx, rx) error counters when the driver reports them (CAN_ERR_CNT)."""
        if self.class_bits & CAN_ERR_CNT and len(self.data) >= 8:
            return self.data[6], self.data[7]
        return None

    @property
    def state(self) -> BusState | None:
        """The bus state this frame announces, or None when it announces no change.

        Most severe first: a frame can carry both a bus-off and a passive bit.
        """
        if self.bus_off:
            return BusState.BUS_OFF
        if self.error_passive:
            return BusState.PASSIVE
        if self.error_warning:
            return BusState.WARNING
        if self.restarted or self.back_to_active:
            return BusState.ACTIVE
        return None

    def describe(self) -> str:
        names = [
            name
            for bit, name in (
                (CAN_ERR_TX_TIMEOUT, "tx-timeout"),
                (CAN_ERR_LOSTARB, "lost-arbitration"),
                (CAN_ERR_CRTL, "controller"),
                (CAN_ERR_PROT, "protocol-violation"),
                (CAN_ERR_TRX, "transceiver"),
                (CAN_ERR_ACK, "no-ack"),
                (CAN_ERR_BUSOFF, "bus-off"),
                (CAN_ERR_BUSERROR, "bus-error"),
                (CAN_ERR_RESTARTED, "restarted"),
                (CAN_ERR_CNT, "counters"),
            )
            if self.class_bits & bit
        ]
        return ",".join(names) or "unspecified"


@dataclass(frozen=True, slots=True)
class Emergency:
    """An EMCY of an encoder node (0x080 + node); error code 0x0000 is "error reset"."""

    node_id: int
    error_code: int
    error_register: int
    manufacturer_data: bytes = bytes(5)
    timestamp_s: float = 0.0

    @property
    def is_reset(self) -> bool:
        return self.error_code == 0


@dataclass(frozen=True, slots=True)
class SdoRequest:
    """An SDO frame from a client to an encoder node (0x600 + node), 8 bytes."""

    node_id: int
    data: bytes
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class SdoResponse:
    """An SDO frame from an encoder node to its client (0x580 + node), 8 bytes."""

    node_id: int
    data: bytes
    timestamp_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Unrelated:
    """A well-formed frame that is none of ours (other devices share the bus)."""

    frame: Frame


@dataclass(frozen=True, slots=True)
class Malformed:
    """A frame on one of our ids that breaks the contract of interfaces §4."""

    frame: Frame
    reason: str


Event = (
    TpdoPosition
    | Heartbeat
    | NmtCommand
    | PlcRequest
    | PlcAnswer
    | BusErrorInfo
    | Emergency
    | SdoRequest
    | SdoResponse
    | Unrelated
    | Malformed
)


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


def classify(frame: Frame, layout: CanLayout) -> Event:
    """What a received frame means; never raises for frame content."""
    if frame.is_error_frame:
        return BusErrorInfo(frame.arbitration_id, frame.data, frame.timestamp_s)
    if frame.is_extended_id:
        return Unrelated(frame)
    route = layout.routes.get(frame.arbitration_id)
    if route is None:
        return Unrelated(frame)
    kind, node_id = route
    if kind == "tpdo":
        return _decode_tpdo(frame, node_id)
    if kind == "heartbeat":
        return _decode_heartbeat(frame, node_id)
    if kind == "plc_request":
        return _decode_plc_request(frame)
    if kind == "plc_answer":
        return _decode_plc_answer(frame)
    if kind == "emcy":
        return _decode_emcy(frame, node_id)
    if kind in ("sdo_response", "sdo_request"):
        return _decode_sdo_frame(frame, node_id, kind)
    return _decode_nmt(frame)


def _decode_tpdo(frame: Frame, node_id: int) -> TpdoPosition | Malformed:
    if frame.is_remote:
        return Malformed(frame, f"remote frame on TPDO1 of node {node_id:#04x}")
    if len(frame.data) < 4:
        return Malformed(
            frame, f"TPDO1 of node {node_id:#04x} has {len(frame.data)} bytes, needs 4"
        )
    (count,) = _INT32_LE.unpack_from(frame.data)
    return TpdoPosition(node_id, count, frame.timestamp_s)


def _decode_heartbeat(frame: Frame, node_id: int) -> Heartbeat | Malformed:
    if frame.is_remote:
        # A remote frame here is node guarding, which this contract does not use.
        return Malformed(frame, f"remote frame on heartbeat of node {node_id:#04x}")
    if len(frame.data) != 1:
        return Malformed(
            frame, f"heartbeat of node {node_id:#04x} has {len(frame.data)} bytes, needs 1"
        )
    try:
        state = NmtState(frame.data[0])
    except ValueError:
        return Malformed(
            frame, f"heartbeat of node {node_id:#04x} has unknown state {frame.data[0]:#04x}"
        )
    return Heartbeat(node_id, state, frame.timestamp_s)


def _decode_plc_request(frame: Frame) -> PlcRequest | Malformed:
    if frame.is_remote:
        return Malformed(frame, "remote frame on the PLC request id")
    if len(frame.data) < 4:
        return Malformed(frame, f"PLC request has {len(frame.data)} bytes, needs 4")
    try:
        command = PlcCommand(frame.data[0])
    except ValueError:
        return Malformed(frame, f"PLC request has unknown command {frame.data[0]:#04x}")
    (rod_index,) = _UINT16_LE.unpack_from(frame.data, 2)
    return PlcRequest(command, frame.data[1], rod_index, frame.timestamp_s)


def _decode_plc_answer(frame: Frame) -> PlcAnswer | Malformed:
    if frame.is_remote:
        return Malformed(frame, "remote frame on the PLC answer id")
    if len(frame.data) < 3:
        return Malformed(frame, f"PLC answer has {len(frame.data)} bytes, needs 3")
    try:
        command = PlcCommand(frame.data[0])
    except ValueError:
        return Malformed(frame, f"PLC answer has unknown command {frame.data[0]:#04x}")
    try:
        outcome = Outcome(frame.data[2])
    except ValueError:
        return Malformed(frame, f"PLC answer has unknown outcome {frame.data[2]:#04x}")
    return PlcAnswer(command, frame.data[1], outcome, frame.timestamp_s)


def _decode_emcy(frame: Frame, node_id: int) -> Emergency | Malformed:
    if frame.is_remote:
        return Malformed(frame, f"remote frame on the EMCY id of node {node_id:#04x}")
    if len(frame.data) != EMCY_FRAME_BYTES:
        return Malformed(frame, f"EMCY of node {node_id:#04x} has {len(frame.data)} bytes, needs 8")
    code, register, data = _EMCY.unpack(frame.data)
    return Emergency(node_id, code, register, data, frame.timestamp_s)


def _decode_sdo_frame(
    frame: Frame, node_id: int, kind: str
) -> SdoRequest | SdoResponse | Malformed:
    what = "SDO response" if kind == "sdo_response" else "SDO request"
    if frame.is_remote:
        return Malformed(frame, f"remote frame on the {what} id of node {node_id:#04x}")
    if len(frame.data) != SDO_FRAME_BYTES:
        # CiA 301: every SDO frame has 8 bytes; a shorter one cannot be decoded.
        return Malformed(
            frame, f"{what} of node {node_id:#04x} has {len(frame.data)} bytes, needs 8"
        )
    if kind == "sdo_response":
        return SdoResponse(node_id, frame.data, frame.timestamp_s)
    return SdoRequest(node_id, frame.data, frame.timestamp_s)


def encode_emcy(
    node_id: int,
    error_code: int,
    error_register: int = 0,
    manufacturer_data: bytes = bytes(5),
    *,
    layout: CanLayout | None = None,
    timestamp_s: float = 0.0,
) -> Frame:
    """An EMCY of an encoder node (tests and the simulated rig)."""
    layout = layout or CanLayout()
    _check_node(node_id)
    if not 0 <= error_code <= 0xFFFF:
        raise ValueError(f"an EMCY error code is 16 bits, got {error_code:#x}")
    _check_byte("error register", error_register)
    if len(manufacturer_data) > 5:
        raise ValueError("an EMCY carries at most 5 bytes of manufacturer data")
    data = _EMCY.pack(error_code, error_register, manufacturer_data.ljust(5, b"\0"))
    return Frame(layout.emcy_id(node_id), data, timestamp_s)


def _decode_nmt(frame: Frame) -> NmtCommand | Malformed:
    if frame.is_remote:
        return Malformed(frame, "remote frame on the NMT id")
    if len(frame.data) != 2:
        return Malformed(frame, f"NMT command has {len(frame.data)} bytes, needs 2")
    return NmtCommand(frame.data[0], frame.data[1], frame.timestamp_s)


def _check_byte(name: str, value: int) -> None:
    if not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be 0..255, got {value}")


def _check_node(node_id: int) -> None:
    # 0 is allowed only where it means "all nodes" (NMT), checked by the caller.
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node_id}")


def encode_nmt_start(node_id: int, layout: CanLayout | None = None) -> Frame:
    """`[0x01, node]` on the NMT id; node 0 starts every node."""
    layout = layout or CanLayout()
    if node_id != NMT_ALL_NODES:
        _check_node(node_id)
    return Frame(layout.nmt_id, bytes((NMT_START_REMOTE_NODE, node_id)))


def encode_tpdo(
    node_id: int, count: int, layout: CanLayout | None = None, timestamp_s: float = 0.0
) -> Frame:
    layout = layout or CanLayout()
    _check_node(node_id)
    if not -(2**31) <= count < 2**31:
        raise ValueError(f"a TPDO1 count is a signed 32-bit integer, got {count}")
    return Frame(layout.tpdo1_id(node_id), _INT32_LE.pack(count), timestamp_s)


def encode_heartbeat(
    node_id: int, state: NmtState, layout: CanLayout | None = None, timestamp_s: float = 0.0
) -> Frame:
    layout = layout or CanLayout()
    _check_node(node_id)
    return Frame(layout.heartbeat_id(node_id), bytes((NmtState(state),)), timestamp_s)


def encode_plc_request(
    command: PlcCommand,
    sequence: int,
    rod_index: int,
    layout: CanLayout | None = None,
    timestamp_s: float = 0.0,
) -> Frame:
    layout = layout or CanLayout()
    _check_byte("sequence", sequence)
    if not 0 <= rod_index <= 0xFFFF:
        raise ValueError(f"rod index must be 0..65535, got {rod_index}")
    data = bytes((PlcCommand(command), sequence)) + _UINT16_LE.pack(rod_index)
    return Frame(layout.plc_request_id, data, timestamp_s)


def encode_plc_answer(
    command: PlcCommand,
    sequence: int,
    outcome: Outcome,
    layout: CanLayout | None = None,
    timestamp_s: float = 0.0,
) -> Frame:
    layout = layout or CanLayout()
    _check_byte("sequence", sequence)
    data = bytes((PlcCommand(command), sequence, Outcome(outcome)))
    return Frame(layout.plc_answer_id, data, timestamp_s)


def encode_answer(answer: PlcAnswer, layout: CanLayout | None = None) -> Frame:
    return encode_plc_answer(answer.command, answer.sequence, answer.outcome, layout)


def encode_error_frame(
    class_bits: int, data: bytes = bytes(CAN_ERR_DLC), timestamp_s: float = 0.0
) -> Frame:
    """An error frame as SocketCAN delivers it (for tests and the simulated rig)."""
    if not 0 <= class_bits < 0x2000_0000:
        raise ValueError(f"error class bits must fit in 29 bits, got {class_bits:#x}")
    return Frame(class_bits, data, timestamp_s, is_error_frame=True)
