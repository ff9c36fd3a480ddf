"""SDO frames (CiA 301 expedited and segmented transfers), pure.

* `decode_sdo`: what a frame says, for a bus log or a test: which transfer, which
  object, which value or abort code.
* `SdoUpload`, `SdoDownload`: one transfer as the gateway's master makes it, bounded
  (`MAX_TRANSFER_BYTES`, `MAX_SEGMENTS`, hence at most `MAX_EXCHANGES` requests): each
  answer of the node in, the next request, the value, the node's abort or a fault out.
  Whatever the node answers, a transfer ends.

The master (drivers/can/master.py) sends the requests and waits for the answers with
the `canopen` library's SDO client; the simulated nodes' servers are canopen's
(drivers/sim/canopen_nodes.py); `classify` (drivers/can/events.py) only tells SDO frames
from the rest and `canopen_frames` checks their length.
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


# ----------------------------------------------------------- a client's transfer, pure
#
# What the gateway's master reads and writes is at most 4 bytes (UNSIGNED32). A node may
# answer with a wider type than the object's (CiA 301 lets it; the master takes the
# object's size of it), up to `MAX_TRANSFER_BYTES`; a segmented upload of that many
# takes at most `MAX_SEGMENTS` segments, since every segment but the last carries 7
# bytes. So one transfer is at most `MAX_EXCHANGES` requests, each answered within
# `can.sdo_timeout_ms`: the bound of the whole transfer, whatever the node sends.
MAX_TRANSFER_BYTES = 8
MAX_SEGMENTS = 2
MAX_EXCHANGES = 1 + MAX_SEGMENTS

# CiA 301 abort codes the client sends.
ABORT_TOGGLE = 0x0503_0000
ABORT_TIMED_OUT = 0x0504_0000
ABORT_COMMAND = 0x0504_0001
ABORT_LENGTH_HIGH = 0x0607_0012
ABORT_GENERAL = 0x0800_0000

_SCS_ABORT = 4
_TOGGLE = 0x10
_NO_MORE_DATA = 0x01
_MUX = struct.Struct("<HB")


@dataclass(frozen=True, slots=True)
class SdoNext:
    """Send this request and hand its answer to `take`."""

    request: bytes


@dataclass(frozen=True, slots=True)
class SdoValue:
    """The transfer is done: what was read (empty for a write)."""

    data: bytes


@dataclass(frozen=True, slots=True)
class SdoNodeAbort:
    """The node aborted the transfer with this code."""

    abort_code: int


@dataclass(frozen=True, slots=True)
class SdoFault:
    """The answer is not what CiA 301 allows here (or the transfer outgrew its bound:
    `bound`). `abort_code`: the abort to send the node, None when its side is done."""

    reason: str
    abort_code: int | None
    bound: bool = False


SdoStep = SdoNext | SdoValue | SdoNodeAbort | SdoFault


def abort_request(index: int, subindex: int, abort_code: int) -> bytes:
    """A client's abort of the transfer of this object (CiA 301: the multiplexer named)."""
    return _SDO.pack(_CS_ABORT << 5, index, subindex, abort_code.to_bytes(4, "little"))


def _object(index: int, subindex: int) -> str:
    return f"{index:#06x}" if subindex == 0 else f"{index:#06x}sub{subindex}"


def _check_answer(answer: bytes, index: int, subindex: int, expected: int) -> SdoStep | None:
    """None for an answer that passes the checks every answer passes first: 8 bytes,
    not an abort, the specifier expected, the object asked for (`index` < 0: a segment,
    which names none)."""
    if len(answer) != SDO_FRAME_BYTES:
        return SdoFault(f"an answer of {len(answer)} bytes (an SDO frame has 8)", ABORT_GENERAL)
    specifier = answer[0] >> 5
    if specifier == _SCS_ABORT:
        return SdoNodeAbort(int.from_bytes(answer[4:8], "little"))
    if specifier != expected:
        return SdoFault(f"an unexpected answer {answer[0]:#04x}", ABORT_COMMAND)
    if index >= 0:
        found_index, found_subindex = _MUX.unpack_from(answer, 1)
        if (found_index, found_subindex) != (index, subindex):
            return SdoFault(
                f"an answer for {_object(found_index, found_subindex)} instead",
                ABORT_GENERAL,
            )
    return None


class SdoUpload:
    """One upload (a read) as the client makes it, bounded (`MAX_TRANSFER_BYTES`,
    `MAX_SEGMENTS`): `request` first, then each answer to `take`, until it says the
    value, an abort or a fault. Pure: the caller sends and waits."""

    def __init__(self, index: int, subindex: int) -> None:
        self.index = index
        self.subindex = subindex
        self._segmented = False
        self._toggle = 0
        self._segments = 0
        self._size: int | None = None
        self._data = bytearray()

    def request(self) -> bytes:
        return _SDO.pack(_CCS_INITIATE_UPLOAD << 5, self.index, self.subindex, bytes(4))

    def _segment_request(self) -> SdoNext:
        return SdoNext(bytes((_CCS_UPLOAD_SEGMENT << 5 | self._toggle,)) + bytes(7))

    def take(self, answer: bytes) -> SdoStep:
        if self._segmented:
            return self._take_segment(answer)
        step = _check_answer(answer, self.index, self.subindex, _SCS_INITIATE_UPLOAD)
        if step is not None:
            return step
        command = answer[0]
        payload = answer[4:8]
        if command & _SDO_EXPEDITED:
            unused = (command >> 2) & 0x03 if command & _SDO_SIZE_INDICATED else 0
            return SdoValue(bytes(payload[: 4 - unused]))
        if command & _SDO_SIZE_INDICATED:
            (size,) = struct.unpack("<I", payload)
            if size > MAX_TRANSFER_BYTES:
                return SdoFault(
                    f"a segmented upload of {size} bytes (at most {MAX_TRANSFER_BYTES})",
                    ABORT_LENGTH_HIGH,
                    bound=True,
                )
            self._size = size
        self._segmented = True
        return self._segment_request()

    def _take_segment(self, answer: bytes) -> SdoStep:
        step = _check_answer(answer, -1, -1, _SCS_UPLOAD_SEGMENT)
        if step is not None:
            return step
        command = answer[0]
        if command & _TOGGLE != self._toggle:
            return SdoFault("a segment whose toggle bit did not alternate", ABORT_TOGGLE)
        self._segments += 1
        self._data += answer[1 : 8 - ((command >> 1) & 0x07)]
        if len(self._data) > MAX_TRANSFER_BYTES:
            return SdoFault(
                f"more than {MAX_TRANSFER_BYTES} bytes in a segmented upload",
                ABORT_LENGTH_HIGH,
                bound=True,
            )
        if command & _NO_MORE_DATA:
            if self._size is not None and len(self._data) != self._size:
                return SdoFault(
                    f"a segmented upload of {len(self._data)} bytes, {self._size} announced",
                    None,
                )
            return SdoValue(bytes(self._data))
        if self._segments >= MAX_SEGMENTS:
            return SdoFault(
                f"a segmented upload not done after {MAX_SEGMENTS} segments",
                ABORT_LENGTH_HIGH,
                bound=True,
            )
        self._toggle ^= _TOGGLE
        return self._segment_request()


class SdoDownload:
    """One expedited download (a write of 1 to 4 bytes): `request`, then its answer to
    `take`. Pure, like `SdoUpload`."""

    def __init__(self, index: int, subindex: int, data: bytes) -> None:
        if not 1 <= len(data) <= 4:
            raise ValueError(f"an expedited download carries 1 to 4 bytes, not {len(data)}")
        self.index = index
        self.subindex = subindex
        self.data = data

    def request(self) -> bytes:
        unused = 4 - len(self.data)
        command = _CCS_INITIATE_DOWNLOAD << 5 | unused << 2 | _SDO_EXPEDITED | _SDO_SIZE_INDICATED
        return _SDO.pack(command, self.index, self.subindex, self.data.ljust(4, b"\0"))

    def take(self, answer: bytes) -> SdoStep:
        step = _check_answer(answer, self.index, self.subindex, _SCS_INITIATE_DOWNLOAD)
        return step if step is not None else SdoValue(b"")
