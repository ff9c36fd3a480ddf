"""What a received CAN frame means (interfaces §4): `classify` and the `Event` it gives.
Pure: no bus, no clock, no I/O.

`classify(frame, layout)` looks the frame's identifier up in `layout.routes` and hands
it to its protocol's decoder (`canopen_frames`, `plc_frames`, `error_frames`). It never
raises for what came off the wire: a frame on one of our ids that breaks the contract
is `frames.Malformed`, a frame on any other id (or a 29-bit one) is `Unrelated`.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.can.canopen_frames import (
    Emergency,
    Heartbeat,
    NmtCommand,
    SdoRequest,
    SdoResponse,
    TpdoPosition,
    decode_emcy,
    decode_heartbeat,
    decode_nmt,
    decode_sdo_request,
    decode_sdo_response,
    decode_tpdo,
)
from drivers.can.error_frames import BusErrorInfo, decode_error_frame
from drivers.can.frames import CanLayout, Frame, Malformed
from drivers.can.plc_frames import PlcAnswer, PlcRequest, decode_plc_answer, decode_plc_request


@dataclass(frozen=True, slots=True)
class Unrelated:
    """A well-formed frame that is none of ours (other devices share the bus)."""

    frame: Frame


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


def classify(frame: Frame, layout: CanLayout) -> Event:
    """What a received frame means; never raises for frame content."""
    if frame.is_error_frame:
        return decode_error_frame(frame)
    if frame.is_extended_id:
        return Unrelated(frame)
    route = layout.routes.get(frame.arbitration_id)
    if route is None:
        return Unrelated(frame)
    kind, node_id = route
    if kind == "tpdo":
        return decode_tpdo(frame, node_id)
    if kind == "heartbeat":
        return decode_heartbeat(frame, node_id)
    if kind == "plc_request":
        return decode_plc_request(frame)
    if kind == "plc_answer":
        return decode_plc_answer(frame)
    if kind == "emcy":
        return decode_emcy(frame, node_id)
    if kind == "sdo_response":
        return decode_sdo_response(frame, node_id)
    if kind == "sdo_request":
        return decode_sdo_request(frame, node_id)
    return decode_nmt(frame)
