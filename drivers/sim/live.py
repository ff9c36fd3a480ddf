"""The simulated rig, live: its traffic played in real time over a `CanPort`, its nodes
answering what they receive.

`run_live(rig, port)` drives the node state machine of `drivers.sim.traffic`
(`SimulatedRig.step`) with a clock instead of a list: the nodes stay pre-operational and
silent until an NMT start reaches them over the bus, as a real node does, and a log
generated offline is what this would have sent given the same NMT starts.

The encoder nodes are also CANopen slaves here (`drivers.sim.canopen_nodes`): they
answer SDO from the encoder's EDS, and their heartbeat and TPDO1 follow what their
0x1017 and 0x1800 sub 5 say now (`_LiveSchedule`), so a master that configures them
sees the effect. While running they can be told (`commands`) to become another device,
to raise and clear an EMCY, to abort writes, to answer SDO late. A node with an error
(`SimulatedRig.boot_errors`, or an EMCY raised) refuses NMT start until it clears, as
CANopenNode does.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from config.base import SENSOR_NAMES
from drivers.can.canopen_frames import NmtCommand, SdoRequest
from drivers.can.canopen_link import CanopenLink
from drivers.can.events import Event, classify
from drivers.sim.canopen_nodes import EncoderSlave
from drivers.sim.faults import (
    AbortWrites,
    ClearEmergency,
    DelaySdo,
    RaiseEmergency,
    RigCommand,
    SwapNode,
)
from drivers.sim.traffic import (
    US_PER_S,
    EventKind,
    NodeMode,
    RigEvent,
    SimulatedRig,
    apply_nmt,
    to_us,
)

if TYPE_CHECKING:
    from drivers.can.bus import CanPort
    from drivers.can.frames import Frame


async def run_live(
    rig: SimulatedRig,
    port: CanPort,
    clock: Callable[[], float] = time.monotonic,
    *,
    duration_s: float | None = None,
    epoch_s: float | None = None,
    on_event: Callable[[Event], None] | None = None,
    commands: asyncio.Queue[RigCommand] | None = None,
    on_sent: Callable[[Frame, float], None] | None = None,
    start_s: float | None = None,
) -> None:
    """Play `rig` over `port` until `duration_s` (None: until cancelled).

    One task reads `port.frames()`: NMT commands go to the nodes (so nodes stay
    pre-operational and silent until the gateway starts them; node 0 starts all),
    SDO requests to the nodes' SDO servers; `on_event` sees every classified frame
    received (e.g. the PLC answers). `commands` are device faults told while running
    (`drivers.sim.faults.RigCommand`). Sent frames carry `epoch_s + t_s` (default:
    wall time at start); `on_sent` sees each scheduled frame sent, with its `t_s`.
    `start_s`: the rig's time zero on `clock` (default: now), for a caller that
    keeps time with it.
    """
    start_s = clock() if start_s is None else start_s
    run = _LiveRun(rig, port, clock, start_s, to_us(time.time() if epoch_s is None else epoch_s))
    async with CanopenLink(port) as link:
        for slave in run.slaves:
            link.network.add_node(slave.node)
        async with asyncio.TaskGroup() as group:
            receiver = group.create_task(run.receive(link, on_event))
            teller = group.create_task(run.told(commands)) if commands is not None else None
            try:
                await run.play(duration_s, on_sent)
            finally:
                receiver.cancel()
                if teller is not None:
                    teller.cancel()


# How late a node's own timed frame (PDO, heartbeat) may be sent; later, it is missed.
MISSED_S = 0.1
_TIMED = (EventKind.PDO, EventKind.HEARTBEAT)


class _LiveRun:
    """One live run of a rig: its nodes, their CANopen slaves, their schedule, and the
    three things it does at once (receive, be told, play)."""

    def __init__(
        self,
        rig: SimulatedRig,
        port: CanPort,
        clock: Callable[[], float],
        start_s: float,
        epoch_us: int,
    ) -> None:
        self._rig = rig
        self._port = port
        self._clock = clock
        self._start_s = start_s
        self._epoch_us = epoch_us
        self._nodes = rig.new_nodes()
        self._wake = asyncio.Event()
        # Nodes whose timing an SDO write changed: their schedule is redone on wake-up.
        self._retimed: set[int] = set()
        self.slaves = _slaves(rig, self._t_now, self._on_timing)
        for node, slave in zip(self._nodes, self.slaves, strict=True):
            node.refuses_start = slave.refuses_start
        self._by_node = {slave.node_id: slave for slave in self.slaves}
        self._schedule = _LiveSchedule(rig, self.slaves)

    def _t_now(self) -> float:
        return self._clock() - self._start_s

    def _on_timing(self, index: int) -> None:
        # Called inside the SDO server's answer: the schedule is redone on wake-up.
        self._retimed.add(index)
        self._wake.set()

    async def receive(self, link: CanopenLink, on_event: Callable[[Event], None] | None) -> None:
        """What the port receives: NMT commands to the nodes, SDO requests to their slaves."""
        loop = asyncio.get_running_loop()
        async for frame in self._port.frames():
            event = classify(frame, self._rig.layout)
            if isinstance(event, NmtCommand):
                apply_nmt(self._nodes, event.command, event.node_id, self._t_now())
            elif isinstance(event, SdoRequest) and event.node_id in self._by_node:
                slave = self._by_node[event.node_id]
                if slave.sdo_delay_s > 0:
                    loop.call_later(slave.sdo_delay_s, self._to_slave, link, frame, slave)
                else:
                    self._to_slave(link, frame, slave)
            if on_event is not None:
                on_event(event)

    def _to_slave(self, link: CanopenLink, frame: Frame, slave: EncoderSlave) -> None:
        node = self._nodes[self.slaves.index(slave)]
        # CiA 301: no SDO before boot-up, none while stopped.
        if node.mode not in (NodeMode.OFF, NodeMode.STOPPED):
            link.deliver(frame)

    async def told(self, commands: asyncio.Queue[RigCommand]) -> None:
        """The device faults told while running, each as it comes."""
        while True:
            self._apply_command(await commands.get(), self._t_now())
            self._wake.set()

    async def play(
        self, duration_s: float | None, on_sent: Callable[[Frame, float], None] | None
    ) -> None:
        """Each scheduled event when it is due: the frames it puts on the bus, sent."""
        while True:
            for index in sorted(self._retimed):
                self._schedule.retime(index, to_us(self._t_now()))
            self._retimed.clear()
            event = self._schedule.peek()
            if duration_s is not None and event.t_us >= to_us(duration_s):
                return
            delay_s = self._start_s + event.t_us / US_PER_S - self._clock()
            if delay_s < -MISSED_S and event.kind in _TIMED:
                # A real node's timers run whatever its host does: after a stall of this
                # process, a node goes on from now instead of sending what it missed in
                # one burst (which the gateway would rightly take for a second sender).
                self._schedule.retime(event.node_index, to_us(self._t_now()))
                continue
            if delay_s > 0:
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(delay_s):
                        await self._wake.wait()
                continue  # woken or due: look again (a retimed node may be first)
            self._schedule.pop()
            for emission in self._rig.step(event, self._nodes):
                frame = self._rig.render(emission, emission.t_us, self._epoch_us)
                await self._port.send(frame)
                if on_sent is not None:
                    on_sent(frame, emission.t_us / US_PER_S)
            if event.kind is EventKind.BOOT:
                self.slaves[event.node_index].boot_emergency()

    def _apply_command(self, command: RigCommand, t_s: float) -> None:
        index = SENSOR_NAMES.index(command.sensor)
        slave, node = self.slaves[index], self._nodes[index]
        if isinstance(command, SwapNode):
            # Another device on the same node id: it powers up, boots, is pre-operational.
            slave.reset(command.serial_number)
            if node.mode is not NodeMode.OFF:
                node.mode = NodeMode.PRE_OPERATIONAL
                node.reboot_pending = True
            node.deaf_until_s = -math.inf
            self._schedule.retime(index, to_us(t_s))
        elif isinstance(command, RaiseEmergency):
            slave.emergency(command.error_code, command.error_register)
        elif isinstance(command, ClearEmergency):
            slave.clear_emergency()
        elif isinstance(command, AbortWrites):
            slave.abort_code, slave.abort_index = command.abort_code, command.index
        elif isinstance(command, DelaySdo):
            slave.sdo_delay_s = command.delay_s


def _slaves(
    rig: SimulatedRig, t_now: Callable[[], float], on_timing: Callable[[int], None]
) -> list[EncoderSlave]:
    """The encoder nodes as CANopen slaves, their timing at the rig's fields."""

    def position_of(index: int) -> Callable[[], int]:
        return lambda: rig.sample_at(t_now()).counts[index]

    def timing_of(index: int) -> Callable[[], None]:
        return lambda: on_timing(index)

    slaves = [
        EncoderSlave(
            encoder.node_id,
            rig.serial_number(encoder.name),
            heartbeat_ms=round(rig.heartbeat_period_s * 1000),
            pdo_cycle_ms=round(rig.pdo_cycle_s * 1000),
            position=position_of(index),
            on_timing=timing_of(index),
        )
        for index, encoder in enumerate(rig.sensors.encoders)
    ]
    for name, (error_code, error_register) in rig.boot_errors.items():
        slaves[SENSOR_NAMES.index(name)].power_up_with_error(error_code, error_register)
    return slaves


class _LiveSchedule:
    """The live rig's events in time order: the scripted ones and the boots as offline,
    the heartbeats and PDO ticks of each node at the periods its object dictionary says
    when each is scheduled. `retime`: a period changed (or the node was replaced), so
    its periodic events start anew, as CiA 301 has the heartbeat producer do after a
    write of 0x1017."""

    def __init__(self, rig: SimulatedRig, slaves: Sequence[EncoderSlave]) -> None:
        self._rig = rig
        self._slaves = slaves
        # (time, kind, node, order, generation, event); generation -1: not periodic.
        self._heap: list[tuple[int, int, int, int, int, RigEvent]] = []
        self._order = itertools.count()
        # Per node: the generation of its periodic events; older ones are dropped.
        self._generation = [0] * len(slaves)
        self._booted = [False] * len(slaves)
        jitter_us = to_us(rig.pdo_jitter_s)
        self._jitter_us = jitter_us
        self._rngs = [
            np.random.default_rng([rig.seed, 0x50D1, index]) for index in range(len(slaves))
        ]
        for event in rig.scripted_events(()):
            self._push(event, -1)
        for index in range(len(slaves)):
            self._push(RigEvent(rig.boot_us(index), EventKind.BOOT, index), -1)
            self._push(next(rig.pdo_ticks(index)), 0)

    def _push(self, event: RigEvent, generation: int) -> None:
        entry = (event.t_us, event.kind.value, event.node_index, next(self._order), generation)
        heapq.heappush(self._heap, (*entry, event))

    def _current(self) -> tuple[int, RigEvent]:
        while True:
            *_, generation, event = self._heap[0]
            if generation < 0 or generation == self._generation[event.node_index]:
                return generation, event
            heapq.heappop(self._heap)

    def peek(self) -> RigEvent:
        return self._current()[1]

    def pop(self) -> RigEvent:
        _, event = self._current()
        heapq.heappop(self._heap)
        index = event.node_index
        if event.kind is EventKind.BOOT:
            self._booted[index] = True
            self._next_heartbeat(index, event.t_us)
        elif event.kind is EventKind.HEARTBEAT:
            self._next_heartbeat(index, event.t_us)
        elif event.kind is EventKind.PDO:
            self._next_pdo(index, event.t_us)
        return event

    def _next_heartbeat(self, index: int, after_us: int) -> None:
        period_ms = self._slaves[index].heartbeat_ms
        if period_ms > 0:  # 0: no heartbeat but the boot-up (CiA 301)
            event = RigEvent(after_us + period_ms * 1000, EventKind.HEARTBEAT, index)
            self._push(event, self._generation[index])

    def _next_pdo(self, index: int, after_us: int) -> None:
        period_ms = self._slaves[index].pdo_cycle_ms
        if period_ms > 0:  # 0: the event timer is off, no cyclic TPDO1
            jitter = (
                int(self._rngs[index].integers(0, self._jitter_us + 1)) if self._jitter_us else 0
            )
            event = RigEvent(after_us + period_ms * 1000 + jitter, EventKind.PDO, index)
            self._push(event, self._generation[index])

    def retime(self, index: int, now_us: int) -> None:
        """Drop the node's pending heartbeat and PDO tick; schedule them from now."""
        self._generation[index] += 1
        if self._booted[index]:
            self._next_heartbeat(index, now_us)
        self._next_pdo(index, now_us)
