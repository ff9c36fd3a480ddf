"""What an SDO frame says (CiA 301 expedited and segmented transfers), decoded for a
bus log or a test: which transfer, which object, which value or abort code. Pure.

The gateway's own SDO client and the simulated nodes' servers are the `canopen`
library's (drivers/can/master.py, drivers/sim/canopen_nodes.py); `classify` in
drivers/can/frames.py only tells SDO frames from the rest. This reads them back.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

# An SDO frame: command specifier, index u16 LE, subindex u8, 4 bytes of data.
_SDO = struct.Struct("<BHB4s")
SDO_FRAME_BYTES = _SDO.size


class SdoKind(IntEnum):
    """What an SDO frame is (CiA 301 command specifiers, by who sends it)."""

    DOWNLOAD_REQUEST = 1  # client: initiate download (a write)
    UPLOAD_REQUEST = 2  # client: initiate upload (a read)
    DOWNLOAD_RESPONSE = 3  # server: the write is done (expedited) or may go on
    UPLOAD_RESPONSE = 4  # server: the value (expedited) or its size (segmented)
    SEGMENT = 5  # a segment of a segmented transfer, either way
    ABORT = 6  # either side: the transfer is aborted, with a code
    OTHER = 7  # block transfers and what else this master never uses


# Command specifiers (bits 5-7 of byte 0).
_CCS_DOWNLOAD_SEGMENT = 0
_CCS_INITIATE_DOWNLOAD = 1
_CCS_INITIATE_UPLOAD = 2
_CCS_UPLOAD_SEGMENT = 3
_CS_ABORT = 4
_SCS_UPLOAD_SEGMENT = 0
_SCS_DOWNLOAD_SEGMENT = 1
_SCS_INITIATE_UPLOAD = 2
_SCS_INITIATE_DOWNLOAD = 3
_SDO_EXPEDITED = 0x02
_SDO_SIZE_INDICATED = 0x01


@dataclass(frozen=True, slots=True)
class SdoMessage:
    """One SDO frame, decoded: for a bus log or a test to say what a transfer did.

    `value` is the expedited data (a write's or a read's value, its size taken from
    the frame when indicated, else all 4 bytes); `abort_code` is set for an abort.
    """

    kind: SdoKind
    index: int
    subindex: int
    value: bytes = b""
    abort_code: int | None = None


def decode_sdo(data: bytes, *, from_server: bool) -> SdoMessage:
    """An 8-byte SDO frame as a `SdoMessage`; ValueError if it is not 8 bytes."""
    if len(data) != SDO_FRAME_BYTES:
        raise ValueError(f"an SDO frame has 8 bytes, got {len(data)}")
    command, index, subindex, payload = _SDO.unpack(data)
    specifier = command >> 5
    if specifier == _CS_ABORT:
        (code,) = struct.unpack("<I", payload)
        return SdoMessage(SdoKind.ABORT, index, subindex, abort_code=code)
    if from_server:
        kinds = {
            _SCS_INITIATE_UPLOAD: SdoKind.UPLOAD_RESPONSE,
            _SCS_INITIATE_DOWNLOAD: SdoKind.DOWNLOAD_RESPONSE,
            _SCS_UPLOAD_SEGMENT: SdoKind.SEGMENT,
            _SCS_DOWNLOAD_SEGMENT: SdoKind.SEGMENT,
        }
    else:
        kinds = {
            _CCS_INITIATE_DOWNLOAD: SdoKind.DOWNLOAD_REQUEST,
            _CCS_INITIATE_UPLOAD: SdoKind.UPLOAD_REQUEST,
            _CCS_DOWNLOAD_SEGMENT: SdoKind.SEGMENT,
            _CCS_UPLOAD_SEGMENT: SdoKind.SEGMENT,
        }
    kind = kinds.get(specifier, SdoKind.OTHER)
    if kind is SdoKind.SEGMENT:
        return SdoMessage(kind, 0, 0, data[1:])
    value = b""
    carries_value = kind in (SdoKind.DOWNLOAD_REQUEST, SdoKind.UPLOAD_RESPONSE)
    if carries_value and command & _SDO_EXPEDITED:
        unused = (command >> 2) & 0x03 if command & _SDO_SIZE_INDICATED else 0
        value = payload[: 4 - unused]
    return SdoMessage(kind, index, subindex, value)
