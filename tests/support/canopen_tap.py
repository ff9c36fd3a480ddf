"""A candump of the tests' own: a third port on the bus that records every frame others
send, and what CANopen device management must have put on it (interfaces §9)."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Iterator

from config.links import CanConfig
from drivers.can.bus import PythonCanPort
from drivers.can.canopen_frames import NmtCommand
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame
from drivers.can.sdo import SdoKind, SdoMessage, decode_sdo

# The shipped layout's encoder nodes (interfaces §4) and the serials the tests give them.
LIFT, TRANSLATION, ANGLE = 0x11, 0x12, 0x13
NODES = (LIFT, TRANSLATION, ANGLE)
SERIALS = {"lift": 1001, "translation": 1002, "angle": 1003}
SERIAL_CONFIG = "".join(
    f"[sensors.{name}]\nserial_number = {serial}\n" for name, serial in SERIALS.items()
)
NMT_START = 0x01
HEARTBEAT_OPERATIONAL = b"\x05"


class BusTap:
    """Every frame others send on the bus, with its (monotonic) time of arrival."""

    def __init__(self, interface: str, channel: str) -> None:
        self.port = PythonCanPort(CanConfig(interface=interface, channel=channel))
        self.frames: list[tuple[float, Frame]] = []
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> BusTap:
        await self.port.__aenter__()

        async def read() -> None:
            async for frame in self.port.frames():
                self.frames.append((time.monotonic(), frame))

        self._task = asyncio.create_task(read())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        await self.port.close()

    def sdo(self, node: int) -> Iterator[tuple[float, str, SdoMessage]]:
        """(time, 'request'|'response', message) of the node's SDO frames."""
        for at, frame in list(self.frames):
            if frame.arbitration_id == 0x600 + node:
                yield at, "request", decode_sdo(frame.data, from_server=False)
            elif frame.arbitration_id == 0x580 + node:
                yield at, "response", decode_sdo(frame.data, from_server=True)

    def nmt_start_s(self, node: int) -> list[float]:
        layout = CanLayout()
        return [
            at
            for at, frame in list(self.frames)
            if isinstance(event := classify(frame, layout), NmtCommand)
            and event.command == NMT_START
            and event.node_id in (0, node)
        ]

    def heartbeat_gaps_s(self, node: int) -> list[float]:
        """The time between the node's operational heartbeats."""
        beats = [
            at
            for at, frame in list(self.frames)
            if frame.arbitration_id == 0x700 + node and frame.data == HEARTBEAT_OPERATIONAL
        ]
        return [b - a for a, b in itertools.pairwise(beats)]


def _value(message: SdoMessage) -> int:
    return int.from_bytes(message.value, "little")


def assert_configured_then_started(
    tap: BusTap, node: int, writes: list[tuple[int, int, int]], serial_number: int
) -> None:
    """On the bus: the node's serial read, exactly these SDO writes (last in this order),
    each read back with its value, and an NMT start after the last SDO frame."""
    sdo = list(tap.sdo(node))
    written = [
        (m.index, m.subindex, _value(m))
        for _, side, m in sdo
        if side == "request" and m.kind is SdoKind.DOWNLOAD_REQUEST
    ]
    # (Identified twice when the gateway also saw the boot-up: the same writes again.)
    assert written[-len(writes) :] == writes, written
    assert set(written) == set(writes), written
    read_back = [
        (m.index, m.subindex, _value(m))
        for _, side, m in sdo
        if side == "response" and m.kind is SdoKind.UPLOAD_RESPONSE
    ]
    for write in writes:
        assert write in read_back, (write, read_back)
    assert (0x1018, 4, serial_number) in read_back, read_back
    last_sdo_s = max(at for at, _, _ in sdo)
    assert [s for s in tap.nmt_start_s(node) if s >= last_sdo_s], "no NMT start after the SDO"
