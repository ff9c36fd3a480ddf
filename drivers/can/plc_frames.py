"""The PLC's protocol on the CAN bus (interfaces §4): its requests (feed, unload, abort
a rod, with a sequence number) and the gateway's answers (an outcome per step, or the
reason of a refusal). Pure: no bus, no clock, no I/O.

The `decode_*` functions take a frame that `events.classify` routed here by its
identifier and give the request or answer, or `Malformed`; they never raise for frame
content. The `encode_*` functions are the inverse: the gateway's answers, and the
simulated PLC's requests (the simulated rig, tests). Which request is new and which a
retransmission is `drivers.can.plc`'s.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

from compensation.errors import Reason
from drivers.can.frames import CanLayout, Frame, Malformed, check_byte

_UINT16_LE = struct.Struct("<H")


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


def decode_plc_request(frame: Frame) -> PlcRequest | Malformed:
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


def decode_plc_answer(frame: Frame) -> PlcAnswer | Malformed:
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


def encode_plc_request(
    command: PlcCommand,
    sequence: int,
    rod_index: int,
    layout: CanLayout | None = None,
    timestamp_s: float = 0.0,
) -> Frame:
    layout = layout or CanLayout()
    check_byte("sequence", sequence)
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
    check_byte("sequence", sequence)
    data = bytes((PlcCommand(command), sequence, Outcome(outcome)))
    return Frame(layout.plc_answer_id, data, timestamp_s)


def encode_answer(answer: PlcAnswer, layout: CanLayout | None = None) -> Frame:
    return encode_plc_answer(answer.command, answer.sequence, answer.outcome, layout)
