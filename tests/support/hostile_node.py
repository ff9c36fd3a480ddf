"""A hostile (or merely broken) CANopen node for the tests: a port of its own on the bus
that answers one node id's SDO requests with frames the test chooses, byte by byte.

The simulated rig's own node on that id is silenced for SDO by the test
(`DelaySdo(sensor, 60.0)`: it still boots, beats and sends PDOs once started), so the
gateway's master talks to this one. By default it answers like the shipped EDS's
encoder (`od_answer`): each object expedited at its own size, writes acknowledged and
kept, an object it lacks aborted with 0x06020000. A test replaces the answer to the
objects it attacks (`overrides`): a 1-byte value, an endless segmented upload, another
device type, an error register.

`requests` holds every SDO request the master sent (the aborts it sent included), with
its time of arrival, so a test can check what the master did about an answer.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import canopen
from canopen.objectdictionary import ODVariable

from config.links import CanConfig
from drivers.can.bus import PythonCanPort
from drivers.can.devices import eds_path
from drivers.can.frames import Frame

# An answer: the frames the node sends for one request (none: it stays silent).
Answer = Callable[[bytes], Sequence[bytes]]

_MUX = struct.Struct("<HB")
UPLOAD_REQUEST = 0x40
SEGMENT_UPLOAD_REQUEST = 0x60
DOWNLOAD_REQUEST = 0x20
ABORT = 0x80


def multiplexer(request: bytes) -> tuple[int, int]:
    index, subindex = _MUX.unpack_from(request, 1)
    return int(index), int(subindex)


def command(request: bytes) -> int:
    return request[0] & 0xE0


def expedited(index: int, subindex: int, value: bytes) -> bytes:
    """An expedited upload response carrying `value` (1 to 4 bytes, size indicated)."""
    unused = 4 - len(value)
    return bytes((0x43 | (unused << 2),)) + _MUX.pack(index, subindex) + value.ljust(4, b"\0")


def abort(index: int, subindex: int, code: int) -> bytes:
    return bytes((ABORT,)) + _MUX.pack(index, subindex) + code.to_bytes(4, "little")


def one_byte_answer(request: bytes) -> Sequence[bytes]:
    """The attack pass's node: every read answered with a value of 1 byte."""
    if command(request) == UPLOAD_REQUEST:
        return [expedited(*multiplexer(request), b"\x01")]
    return []


def endless_segments(request: bytes) -> Sequence[bytes]:
    """An upload that never ends: segmented, no size, every segment 7 bytes, toggles
    right, never the last."""
    if command(request) == UPLOAD_REQUEST:
        return [bytes((0x40,)) + request[1:4] + bytes(4)]
    if command(request) == SEGMENT_UPLOAD_REQUEST:
        return [bytes((request[0] & 0x10,)) + bytes(range(1, 8))]
    return []


@dataclass
class HostileNode:
    """Answers the SDO requests of node `node_id` on the bus (see the module docstring).

    `overrides`: (index, subindex) → the answer to a request for that object (a segment
    request belongs to the object of the upload it continues).
    """

    interface: str
    channel: str
    node_id: int
    overrides: Mapping[tuple[int, int], Answer] = field(default_factory=dict)
    values: dict[tuple[int, int], bytes] = field(default_factory=dict)
    requests: list[tuple[float, bytes]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.port = PythonCanPort(CanConfig(interface=self.interface, channel=self.channel))
        self._od = canopen.import_od(str(eds_path()), self.node_id)
        self._current: tuple[int, int] | None = None
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> HostileNode:
        await self.port.__aenter__()
        self._task = asyncio.create_task(self._serve(), name=f"hostile-{self.node_id:#04x}")
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        await self.port.close()

    def sent_aborts(self) -> list[tuple[int, int, int]]:
        """(index, subindex, code) of each abort the master sent this node."""
        return [
            (*multiplexer(data), int.from_bytes(data[4:8], "little"))
            for _, data in self.requests
            if command(data) == ABORT
        ]

    async def _serve(self) -> None:
        request_id = 0x600 + self.node_id
        async for frame in self.port.frames():
            if frame.arbitration_id != request_id or len(frame.data) != 8:
                continue
            self.requests.append((time.monotonic(), frame.data))
            for data in self.answer(frame.data):
                await self.port.send(Frame(0x580 + self.node_id, data))

    def answer(self, request: bytes) -> Sequence[bytes]:
        kind = command(request)
        if kind in (UPLOAD_REQUEST, DOWNLOAD_REQUEST):
            self._current = multiplexer(request)
        elif kind == ABORT:
            self._current = None
            return []
        if self._current is None:
            return [abort(0, 0, 0x0504_0001)]
        override = self.overrides.get(self._current)
        if override is not None:
            return override(request)
        return self.od_answer(request)

    def od_answer(self, request: bytes) -> Sequence[bytes]:
        """Like the shipped EDS's encoder, expedited only."""
        index, subindex = multiplexer(request)
        variable = self._od.get_variable(index, subindex)
        if not isinstance(variable, ODVariable):
            return [abort(index, subindex, 0x0602_0000)]
        kind = command(request)
        if kind == DOWNLOAD_REQUEST:
            unused = (request[0] >> 2) & 0x03
            self.values[(index, subindex)] = bytes(request[4 : 8 - unused])
            return [bytes((0x60,)) + request[1:4] + bytes(4)]
        if kind != UPLOAD_REQUEST:
            return [abort(index, subindex, 0x0504_0001)]
        value = self.values.get((index, subindex))
        if value is None:
            value = variable.encode_raw(variable.default or 0)
        return [expedited(index, subindex, value)]
