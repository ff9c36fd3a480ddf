"""The gateway's CANopen master against a scripted node, with no bus: a `CanPort` whose
`send` hands each SDO request to a function of the test, and whose answers go back
through `CanopenMaster.notify` on the event loop, as the gateway's CAN task hands them.

    async with scripted_master(config, answer) as (master, port):
        report = await master.identify(Identify(LIFT, 1, "test"))

`answer(request)` is the frames the node sends back for one request (none: silence);
`port.requests` holds every request the master sent, in order, with its node id.
`encoder_answer(request)` is what a right encoder answers, as the shipped EDS describes it.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Self

from config import RodfeedConfig
from config.base import SDO_REQUEST_BASE, SDO_RESPONSE_BASE
from drivers.can.bus import PortHealth
from drivers.can.frames import Frame
from drivers.can.master import CanopenMaster, load_object_dictionary
from tests.support.canopen_tap import LIFT
from tests.support.hostile_node import abort, command, expedited, multiplexer

# node id, request → the frames it answers
Answer = Callable[[int, bytes], Sequence[bytes]]


@dataclass
class ScriptedPort:
    """The part of a `CanPort` the master uses (send), the rest inert."""

    answer: Answer
    master: CanopenMaster | None = None
    requests: list[tuple[int, bytes]] = field(default_factory=list)
    other: list[Frame] = field(default_factory=list)

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        return None

    async def recv(self) -> Frame:
        raise NotImplementedError

    async def frames(self) -> AsyncIterator[Frame]:  # pragma: no cover - never read
        if False:
            yield Frame(0)

    async def close(self) -> None:
        return None

    @property
    def health(self) -> PortHealth:
        return PortHealth()

    async def send(self, frame: Frame) -> None:
        node_id = frame.arbitration_id - SDO_REQUEST_BASE
        if not 1 <= node_id <= 127:
            self.other.append(frame)
            return
        self.requests.append((node_id, bytes(frame.data)))
        loop = asyncio.get_running_loop()
        for data in self.answer(node_id, bytes(frame.data)):
            # As the CAN task would: after the send returned, on the loop.
            assert self.master is not None
            loop.call_soon(self.master.notify, Frame(SDO_RESPONSE_BASE + node_id, data))


@contextlib.asynccontextmanager
async def scripted_master(
    config: RodfeedConfig, answer: Answer, *, sdo_timeout_ms: float = 50.0
) -> AsyncIterator[tuple[CanopenMaster, ScriptedPort]]:
    can = config.can.model_copy(update={"sdo_timeout_ms": sdo_timeout_ms})
    port = ScriptedPort(answer)
    master = CanopenMaster(port, can, config.sensors)
    port.master = master
    async with master:
        yield master, port


# The object dictionary of the shipped EDS, as the lift encoder's node has it.
LIFT_OD = load_object_dictionary(LIFT)


def encoder_answer(request: bytes) -> list[bytes]:
    """The answer of an encoder as the shipped EDS describes it."""
    kind = command(request)
    if kind == 0x20:  # a write: done
        return [bytes((0x60,)) + request[1:4] + bytes(4)]
    if kind != 0x40:
        return [abort(0, 0, 0x0504_0001)]
    index, subindex = multiplexer(request)
    variable = LIFT_OD.get_variable(index, subindex)
    if variable is None:
        return [abort(index, subindex, 0x0602_0000)]
    return [expedited(index, subindex, variable.encode_raw(variable.default or 0))]
