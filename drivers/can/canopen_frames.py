"""CANopen framing of the encoder nodes (CiA 301, CiA 406; interfaces §4): NMT commands,
heartbeats, TPDO1 positions, EMCYs and SDO frames. Pure: no bus, no clock, no I/O.

Each `decode_*` takes a frame that `events.classify` routed here by its identifier and
gives its event, or `Malformed`; it never raises for frame content. The `encode_*`
functions are the inverse, used by the gateway (NMT start) and by the simulated rig and
tests. An SDO frame is only told apart and checked for its 8 bytes here; what its bytes
say is `drivers.can.sdo`'s.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from drivers.can.frames import CanLayout, Frame, Malformed, check_byte
from drivers.can.sdo import SDO_FRAME_BYTES

_INT32_LE = struct.Struct("<i")
# EMCY (CiA 301): error code u16 LE, error register u8, 5 bytes manufacturer-specific.
_EMCY = struct.Struct("<HB5s")
EMCY_FRAME_BYTES = 8

NMT_START_REMOTE_NODE = 0x01
# Node 0 in an NMT command addresses every node.
NMT_ALL_NODES = 0


class NmtState(IntEnum):
    """The state byte of a CANopen heartbeat."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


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


def decode_tpdo(frame: Frame, node_id: int) -> TpdoPosition | Malformed:
    if frame.is_remote:
        return Malformed(frame, f"remote frame on TPDO1 of node {node_id:#04x}")
    if len(frame.data) < 4:
        return Malformed(
            frame, f"TPDO1 of node {node_id:#04x} has {len(frame.data)} bytes, needs 4"
        )
    (count,) = _INT32_LE.unpack_from(frame.data)
    return TpdoPosition(node_id, count, frame.timestamp_s)


def decode_heartbeat(frame: Frame, node_id: int) -> Heartbeat | Malformed:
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


def decode_emcy(frame: Frame, node_id: int) -> Emergency | Malformed:
    if frame.is_remote:
        return Malformed(frame, f"remote frame on the EMCY id of node {node_id:#04x}")
    if len(frame.data) != EMCY_FRAME_BYTES:
        return Malformed(frame, f"EMCY of node {node_id:#04x} has {len(frame.data)} bytes, needs 8")
    code, register, data = _EMCY.unpack(frame.data)
    return Emergency(node_id, code, register, data, frame.timestamp_s)


def decode_sdo_response(frame: Frame, node_id: int) -> SdoResponse | Malformed:
    malformed = _check_sdo_frame(frame, node_id, "SDO response")
    if malformed is not None:
        return malformed
    return SdoResponse(node_id, frame.data, frame.timestamp_s)


def decode_sdo_request(frame: Frame, node_id: int) -> SdoRequest | Malformed:
    malformed = _check_sdo_frame(frame, node_id, "SDO request")
    if malformed is not None:
        return malformed
    return SdoRequest(node_id, frame.data, frame.timestamp_s)


def _check_sdo_frame(frame: Frame, node_id: int, what: str) -> Malformed | None:
    if frame.is_remote:
        return Malformed(frame, f"remote frame on the {what} id of node {node_id:#04x}")
    if len(frame.data) != SDO_FRAME_BYTES:
        # CiA 301: every SDO frame has 8 bytes; a shorter one cannot be decoded.
        return Malformed(
            frame, f"{what} of node {node_id:#04x} has {len(frame.data)} bytes, needs 8"
        )
    return None


def decode_nmt(frame: Frame) -> NmtCommand | Malformed:
    if frame.is_remote:
        return Malformed(frame, "remote frame on the NMT id")
    if len(frame.data) != 2:
        return Malformed(frame, f"NMT command has {len(frame.data)} bytes, needs 2")
    return NmtCommand(frame.data[0], frame.data[1], frame.timestamp_s)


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
    check_byte("error register", error_register)
    if len(manufacturer_data) > 5:
        raise ValueError("an EMCY carries at most 5 bytes of manufacturer data")
    data = _EMCY.pack(error_code, error_register, manufacturer_data.ljust(5, b"\0"))
    return Frame(layout.emcy_id(node_id), data, timestamp_s)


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
