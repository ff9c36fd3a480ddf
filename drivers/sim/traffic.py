"""The simulated rig's CAN traffic: boot-up, heartbeats, TPDO1s, the PLC's requests and
the faults, from three CANopen encoder nodes that follow a `Motion`.

`SimulatedRig` either generates the traffic offline as a list of `Frame`s (`generate`)
or plays it live over a `CanPort` (`run`), where the nodes answer real NMT starts. Both
modes draw on one node state machine (`_Node`, `_step`), so a log generated offline is
what the live rig would have sent given the same NMT starts. Everything but `run` is
pure.

Live, the encoder nodes are also CANopen slaves (`drivers.sim.canopen_nodes`): they
answer SDO from the encoder's EDS, and their heartbeat and TPDO1 follow what their
0x1017 and 0x1800 sub 5 say now (`_LiveSchedule`), so a master that configures them
sees the effect; while running they can be told (`commands`) to become another device,
to raise and clear an EMCY, to abort writes, to answer SDO late. A node with an error
(`boot_errors`, or an EMCY raised) refuses NMT start until it clears, as CANopenNode
does. Offline there is no SDO: the schedule's periods are the rig's fields
(`_schedule`), and the logs it writes are what they were.

Times: `t_s` is seconds since the rig powered up; frames carry `epoch_s + t_s`, computed
on whole microseconds so that a candump log (six decimals) round-trips exactly.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import TYPE_CHECKING, Literal, TypedDict, Unpack

import numpy as np

from config.base import SENSOR_NAMES
from drivers.can.canopen_frames import (
    NMT_ALL_NODES,
    NMT_START_REMOTE_NODE,
    NmtCommand,
    NmtState,
    SdoRequest,
    encode_heartbeat,
    encode_nmt_start,
    encode_tpdo,
)
from drivers.can.canopen_link import CanopenLink
from drivers.can.events import Event, classify
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc_frames import PlcCommand, encode_plc_request
from drivers.sim.canopen_nodes import EncoderSlave
from drivers.sim.faults import (
    AbortWrites,
    ClearEmergency,
    DelaySdo,
    Fault,
    ImplausibleValue,
    MalformedFrame,
    NmtStartScript,
    PlcRequestScript,
    PreOperationalDrop,
    RaiseEmergency,
    RigCommand,
    StalePdo,
    SwapNode,
    WaterDrift,
)
from drivers.sim.motion import Motion, SensorValues
from drivers.sim.sensors import SensorTruth

if TYPE_CHECKING:
    from config.base import SensorName
    from config.schema import RodfeedConfig
    from drivers.can.bus import CanPort

DEFAULT_EPOCH_S = 1_700_000_000.0
# The serial number a simulated node reports when none is given (interfaces §9): one
# per node id, so that the three differ.
DEFAULT_SERIAL_BASE = 40_600_000
_US_PER_S = 1_000_000
# NMT command specifiers besides start (CiA 301): a rig that is told to stop or to go
# pre-operational must do so, or a gateway test of those paths would pass vacuously.
_NMT_STOP = 0x02
_NMT_ENTER_PRE_OPERATIONAL = 0x80
_NMT_RESET_NODE = 0x81
_NMT_RESET_COMMUNICATION = 0x82


def _us(t_s: float) -> int:
    return round(t_s * _US_PER_S)


class _NodeMode(Enum):
    OFF = "off"  # not booted yet
    PRE_OPERATIONAL = "pre_operational"
    OPERATIONAL = "operational"
    STOPPED = "stopped"


_HEARTBEAT_OF_MODE = {
    _NodeMode.PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
    _NodeMode.OPERATIONAL: NmtState.OPERATIONAL,
    _NodeMode.STOPPED: NmtState.STOPPED,
}


@dataclass(slots=True)
class _Node:
    name: SensorName
    node_id: int
    mode: _NodeMode = _NodeMode.OFF
    # NMT starts before this are ignored (a PreOperationalDrop that is not over yet).
    deaf_until_s: float = -math.inf
    reboot_pending: bool = False
    # Live: the node's CANopen slave refuses a start now (its error register is set).
    refuses_start: Callable[[], bool] = lambda: False

    def on_nmt(self, command: int, t_s: float) -> None:
        if self.mode is _NodeMode.OFF:
            return
        if command == NMT_START_REMOTE_NODE:
            if t_s >= self.deaf_until_s and not self.refuses_start():
                self.mode = _NodeMode.OPERATIONAL
        elif command == _NMT_STOP:
            self.mode = _NodeMode.STOPPED
        elif command == _NMT_ENTER_PRE_OPERATIONAL:
            self.mode = _NodeMode.PRE_OPERATIONAL
        elif command in (_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION):
            # A reset ends in a boot-up message and pre-operational.
            self.mode = _NodeMode.PRE_OPERATIONAL
            self.reboot_pending = True


class _Kind(Enum):
    # The value orders events at the same microsecond: state changes first.
    NMT = 0
    BOOT = 1
    DROP = 2
    PLC = 3
    MALFORMED = 4
    HEARTBEAT = 5
    PDO = 6


@dataclass(frozen=True, slots=True)
class _Event:
    t_us: int
    kind: _Kind
    node_index: int = -1
    payload: object = None


@dataclass(frozen=True, slots=True)
class _Emission:
    """A frame to send; a PDO's count is taken when its send time is known."""

    t_us: int
    frame: Frame
    pdo_node_index: int = -1


@dataclass(frozen=True, slots=True)
class SensorSample:
    """At `t_s`: the true values, the counts a healthy encoder gives for them, and the
    counts actually sent (faults applied)."""

    t_s: float
    true_values: SensorValues
    true_counts: tuple[int, int, int]
    counts: tuple[int, int, int]


def _frame_time_us(frame: Frame, bitrate: int) -> int:
    # Classical 11-bit frame: 47 bits of overhead + 8 per data byte, ~20 % stuffing.
    data_bytes = 0 if frame.is_remote else len(frame.data)
    return math.ceil((47 + 8 * data_bytes) * 1.2 * _US_PER_S / bitrate)


class RigOptions(TypedDict, total=False):
    """The `SimulatedRig` fields `SimulatedRig.from_config` does not take from the config."""

    plc_requests: Sequence[PlcRequestScript]
    faults: Sequence[Fault]
    pdo_jitter_s: float
    pdo_length_bytes: Literal[4, 8]
    heartbeat_period_s: float
    boot_s: float
    serial_numbers: Mapping[SensorName, int]
    boot_errors: Mapping[SensorName, tuple[int, int]]


@dataclass
class SimulatedRig:
    """The rig's CAN traffic: three encoders following `motion`, a scripted PLC, faults.

    `heartbeat_period_s` 0 means the nodes send only their boot-up message (many devices
    ship with heartbeat producer time 0). PDO ticks sit on a per-node phase of the cycle
    with up to `pdo_jitter_s` of delay each.
    """

    motion: Motion
    sensors: SensorTruth
    layout: CanLayout = field(default_factory=CanLayout)
    plc_requests: Sequence[PlcRequestScript] = ()
    faults: Sequence[Fault] = ()
    pdo_cycle_s: float = 0.020
    pdo_jitter_s: float = 0.0003
    pdo_length_bytes: Literal[4, 8] = 4
    heartbeat_period_s: float = 0.5
    boot_s: float = 0.0
    bitrate: int = 500_000
    seed: int = 0
    # Live only: the serial each encoder node reports in 0x1018 sub 4 (default
    # DEFAULT_SERIAL_BASE + node id; `from_config` takes the configured ones).
    serial_numbers: Mapping[SensorName, int] = field(default_factory=dict)
    # Live only: (error code, error register) a node has from power-up: its boot EMCY
    # says it, 0x1001/0x1003 hold it, and it refuses NMT start until it clears.
    boot_errors: Mapping[SensorName, tuple[int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.pdo_cycle_s <= 0:
            raise ValueError("pdo_cycle_s must be > 0")
        if not 0 <= self.pdo_jitter_s < self.pdo_cycle_s / 4:
            raise ValueError("pdo_jitter_s must be in [0, pdo_cycle_s / 4)")
        if self.heartbeat_period_s < 0:
            raise ValueError("heartbeat_period_s must be >= 0")
        for fault in self.faults:
            if fault.sensor not in SENSOR_NAMES:
                raise ValueError(f"unknown sensor in {fault}")

    @classmethod
    def from_config(
        cls,
        config: RodfeedConfig,
        motion: Motion,
        *,
        seed: int = 0,
        sensors: SensorTruth | None = None,
        **options: Unpack[RigOptions],
    ) -> SimulatedRig:
        """Layout, node ids and PDO cycle from the config; encoder truth drawn from `seed`
        unless given. `options` are the other fields (plc_requests, faults, ...)."""
        serials = {
            name: serial
            for name in SENSOR_NAMES
            if (serial := getattr(config.sensors, name).serial_number) is not None
        }
        rig = cls(
            motion=motion,
            sensors=sensors or SensorTruth.from_config(config.sensors, seed),
            layout=CanLayout.from_config(config.can, config.sensors),
            pdo_cycle_s=config.can.pdo_cycle_ms / 1000.0,
            bitrate=config.can.bitrate,
            seed=seed,
            serial_numbers=serials,
        )
        return replace(rig, **options)

    # ----------------------------------------------------------------- pure parts

    def _index(self, name: SensorName) -> int:
        return SENSOR_NAMES.index(name)

    def sample_at(self, t_s: float) -> SensorSample:
        values = self.motion.true_values_at(t_s)
        true_counts = self.sensors.counts_for(values)
        counts = list(true_counts)
        for fault in self.faults:
            if isinstance(fault, WaterDrift):
                counts[self._index(fault.sensor)] += fault.offset_counts(t_s)
        for fault in self.faults:
            if isinstance(fault, ImplausibleValue) and fault.start_s <= t_s < fault.end_s:
                encoder = self.sensors.by_name(fault.sensor)
                counts[self._index(fault.sensor)] = encoder.count_for(fault.reads)
        return SensorSample(t_s, values, true_counts, (counts[0], counts[1], counts[2]))

    def _is_stale(self, node_index: int, t_s: float) -> bool:
        name = SENSOR_NAMES[node_index]
        return any(
            isinstance(f, StalePdo) and f.sensor == name and f.start_s <= t_s < f.end_s
            for f in self.faults
        )

    def _pdo_ticks(self, node_index: int) -> Iterator[_Event]:
        # Spread the nodes over the cycle, as unsynchronised devices are.
        cycle_us = _us(self.pdo_cycle_s)
        phase_us = _us(self.boot_s) + (node_index + 1) * cycle_us // (len(SENSOR_NAMES) + 1)
        rng = np.random.default_rng([self.seed, 0x50D0, node_index])
        jitter_us = _us(self.pdo_jitter_s)
        for k in itertools.count():
            delay_us = int(rng.integers(0, jitter_us + 1)) if jitter_us else 0
            yield _Event(phase_us + k * cycle_us + delay_us, _Kind.PDO, node_index)

    def _boot_us(self, node_index: int) -> int:
        # Devices on one power rail still boot a few hundred microseconds apart.
        return _us(self.boot_s) + 500 + 700 * node_index

    def _heartbeats(self, node_index: int) -> Iterator[_Event]:
        boot_us = self._boot_us(node_index)
        yield _Event(boot_us, _Kind.BOOT, node_index)
        if self.heartbeat_period_s <= 0:
            return
        period_us = _us(self.heartbeat_period_s)
        for k in itertools.count(1):
            yield _Event(boot_us + k * period_us, _Kind.HEARTBEAT, node_index)

    def _scripted(self, nmt_starts: Sequence[NmtStartScript]) -> list[_Event]:
        """The scripted events (NMT starts offline, PLC requests, faults), in time order."""
        scripted: list[_Event] = [
            _Event(_us(s.t_s), _Kind.NMT, payload=s.node_id) for s in nmt_starts
        ]
        scripted += [_Event(_us(r.t_s), _Kind.PLC, payload=r) for r in self.plc_requests]
        for fault in self.faults:
            if isinstance(fault, PreOperationalDrop):
                index = self._index(fault.sensor)
                scripted.append(_Event(_us(fault.at_s), _Kind.DROP, index, fault))
            elif isinstance(fault, MalformedFrame):
                index = self._index(fault.sensor)
                scripted.append(_Event(_us(fault.at_s), _Kind.MALFORMED, index, fault))
        scripted.sort(key=lambda e: (e.t_us, e.kind.value))
        return scripted

    def _schedule(self, nmt_starts: Sequence[NmtStartScript]) -> Iterator[_Event]:
        """Every event, in time order; infinite (the periodic sources never end)."""
        sources: list[Iterator[_Event]] = [iter(self._scripted(nmt_starts))]
        for index in range(len(SENSOR_NAMES)):
            sources.append(self._heartbeats(index))
            sources.append(self._pdo_ticks(index))
        return heapq.merge(*sources, key=lambda e: (e.t_us, e.kind.value, e.node_index))

    def _offline_restarts(self) -> list[NmtStartScript]:
        return [
            NmtStartScript(f.restart_s, self.sensors.by_name(f.sensor).node_id)
            for f in self.faults
            if isinstance(f, PreOperationalDrop) and f.restart_s is not None
        ]

    def _new_nodes(self) -> list[_Node]:
        return [_Node(e.name, e.node_id) for e in self.sensors.encoders]

    def _step(self, event: _Event, nodes: list[_Node]) -> list[_Emission]:
        """Apply one event to the nodes; the frames it puts on the bus."""
        t_s = event.t_us / _US_PER_S
        layout = self.layout
        if event.kind is _Kind.NMT:
            assert isinstance(event.payload, int)
            frame = encode_nmt_start(event.payload, layout)
            _apply_nmt(nodes, NMT_START_REMOTE_NODE, event.payload, t_s)
            return [_Emission(event.t_us, frame)]
        if event.kind is _Kind.PLC:
            request = event.payload
            assert isinstance(request, PlcRequestScript)
            frame = encode_plc_request(request.command, request.sequence, request.rod_index, layout)
            return [_Emission(event.t_us, frame)]
        if event.kind is _Kind.MALFORMED:
            assert isinstance(event.payload, MalformedFrame)
            return [_Emission(event.t_us, self._malformed(event.payload, t_s))]
        node = nodes[event.node_index]
        out: list[_Emission] = []
        if node.reboot_pending:
            node.reboot_pending = False
            out.append(
                _Emission(event.t_us, encode_heartbeat(node.node_id, NmtState.BOOT_UP, layout))
            )
        if event.kind is _Kind.BOOT:
            node.mode = _NodeMode.PRE_OPERATIONAL
            frame = encode_heartbeat(node.node_id, NmtState.BOOT_UP, layout)
            out.append(_Emission(event.t_us, frame))
        elif event.kind is _Kind.DROP:
            assert isinstance(event.payload, PreOperationalDrop)
            if node.mode is not _NodeMode.OFF:
                node.mode = _NodeMode.PRE_OPERATIONAL
                restart_s = event.payload.restart_s
                node.deaf_until_s = restart_s if restart_s is not None else -math.inf
                frame = encode_heartbeat(node.node_id, NmtState.PRE_OPERATIONAL, layout)
                out.append(_Emission(event.t_us, frame))
        elif event.kind is _Kind.HEARTBEAT:
            state = _HEARTBEAT_OF_MODE.get(node.mode)
            if state is not None:
                out.append(_Emission(event.t_us, encode_heartbeat(node.node_id, state, layout)))
        elif (
            event.kind is _Kind.PDO
            and node.mode is _NodeMode.OPERATIONAL
            and not self._is_stale(event.node_index, t_s)
        ):
            placeholder = Frame(layout.tpdo1_id(node.node_id))
            out.append(_Emission(event.t_us, placeholder, event.node_index))
        return out

    def _malformed(self, fault: MalformedFrame, t_s: float) -> Frame:
        encoder = self.sensors.by_name(fault.sensor)
        layout = self.layout
        if fault.kind == "short_tpdo":
            count = self.sample_at(t_s).counts[self._index(fault.sensor)]
            data = encode_tpdo(encoder.node_id, count, layout).data[:2]
            return Frame(layout.tpdo1_id(encoder.node_id), data)
        if fault.kind == "unknown_heartbeat_state":
            return Frame(layout.heartbeat_id(encoder.node_id), bytes((0x42,)))
        if fault.kind == "short_plc_request":
            return Frame(layout.plc_request_id, bytes((PlcCommand.FEED, fault.sequence)))
        return Frame(layout.tpdo1_id(encoder.node_id), b"", is_remote=True)

    def _render(self, emission: _Emission, t_us: int, epoch_us: int) -> Frame:
        timestamp_s = (epoch_us + t_us) / _US_PER_S
        if emission.pdo_node_index < 0:
            return replace(emission.frame, timestamp_s=timestamp_s)
        encoder = self.sensors.encoders[emission.pdo_node_index]
        count = self.sample_at(t_us / _US_PER_S).counts[emission.pdo_node_index]
        frame = encode_tpdo(encoder.node_id, count, self.layout, timestamp_s)
        if self.pdo_length_bytes == 8:
            frame = replace(frame, data=frame.data + bytes(4))
        return frame

    def generate(
        self,
        duration_s: float,
        *,
        epoch_s: float = DEFAULT_EPOCH_S,
        nmt_starts: Sequence[NmtStartScript] = (NmtStartScript(0.1),),
    ) -> list[Frame]:
        """What the bus carries in [0, duration_s): the nodes' traffic, the PLC's requests,
        and the gateway's NMT starts (`nmt_starts`, plus the restarts of
        `PreOperationalDrop.restart_s`), as a candump would show it.

        Frames that want the bus at the same time go one after the other, lowest id first,
        each taking its transmission time; a PDO's count is sampled at its timestamp.
        """
        nodes = self._new_nodes()
        end_us = _us(duration_s)
        wanted: list[_Emission] = []
        starts = [*nmt_starts, *self._offline_restarts()]
        for event in self._schedule(starts):
            if event.t_us >= end_us:
                break
            wanted.extend(self._step(event, nodes))
        wanted.sort(key=lambda e: (e.t_us, e.frame.arbitration_id))
        epoch_us = _us(epoch_s)
        frames: list[Frame] = []
        bus_free_us = -1
        for emission in wanted:
            duration_us = _frame_time_us(emission.frame, self.bitrate)
            # A timestamp marks the end of reception: the frame waits for the bus, then
            # takes its own time on the wire.
            t_us = max(emission.t_us, bus_free_us) + duration_us
            bus_free_us = t_us
            frames.append(self._render(emission, t_us, epoch_us))
        return frames

    # --------------------------------------------------------------------- live mode

    def serial_number(self, name: SensorName) -> int:
        return self.serial_numbers.get(
            name, DEFAULT_SERIAL_BASE + self.sensors.by_name(name).node_id
        )

    def _slaves(
        self, t_now: Callable[[], float], on_timing: Callable[[int], None]
    ) -> list[EncoderSlave]:
        """The encoder nodes as CANopen slaves, their timing at the rig's fields."""

        def position_of(index: int) -> Callable[[], int]:
            return lambda: self.sample_at(t_now()).counts[index]

        def timing_of(index: int) -> Callable[[], None]:
            return lambda: on_timing(index)

        slaves = [
            EncoderSlave(
                encoder.node_id,
                self.serial_number(encoder.name),
                heartbeat_ms=round(self.heartbeat_period_s * 1000),
                pdo_cycle_ms=round(self.pdo_cycle_s * 1000),
                position=position_of(index),
                on_timing=timing_of(index),
            )
            for index, encoder in enumerate(self.sensors.encoders)
        ]
        for name, (error_code, error_register) in self.boot_errors.items():
            slaves[self._index(name)].power_up_with_error(error_code, error_register)
        return slaves

    async def run(
        self,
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
        """Play the rig over `port` until `duration_s` (None: until cancelled).

        One task reads `port.frames()`: NMT commands go to the nodes (so nodes stay
        pre-operational and silent until the gateway starts them; node 0 starts all),
        SDO requests to the nodes' SDO servers; `on_event` sees every classified frame
        received (e.g. the PLC answers). `commands` are device faults told while running
        (`drivers.sim.faults.RigCommand`). Sent frames carry `epoch_s + t_s` (default:
        wall time at start); `on_sent` sees each scheduled frame sent, with its `t_s`.
        `start_s`: the rig's time zero on `clock` (default: now), for a caller that
        keeps time with it.
        """
        nodes = self._new_nodes()
        start_s = clock() if start_s is None else start_s
        epoch_us = _us(time.time() if epoch_s is None else epoch_s)
        wake = asyncio.Event()
        retimed: set[int] = set()

        def t_now() -> float:
            return clock() - start_s

        def on_timing(index: int) -> None:
            # Called inside the SDO server's answer: the schedule is redone on wake-up.
            retimed.add(index)
            wake.set()

        slaves = self._slaves(t_now, on_timing)
        for node, slave in zip(nodes, slaves, strict=True):
            node.refuses_start = slave.refuses_start
        by_node = {slave.node_id: slave for slave in slaves}
        schedule = _LiveSchedule(self, slaves)
        loop = asyncio.get_running_loop()

        async with CanopenLink(port) as link:
            for slave in slaves:
                link.network.add_node(slave.node)

            def to_slave(frame: Frame, slave: EncoderSlave) -> None:
                node = nodes[slaves.index(slave)]
                # CiA 301: no SDO before boot-up, none while stopped.
                if node.mode not in (_NodeMode.OFF, _NodeMode.STOPPED):
                    link.deliver(frame)

            async def receive() -> None:
                async for frame in port.frames():
                    event = classify(frame, self.layout)
                    if isinstance(event, NmtCommand):
                        _apply_nmt(nodes, event.command, event.node_id, t_now())
                    elif isinstance(event, SdoRequest) and event.node_id in by_node:
                        slave = by_node[event.node_id]
                        if slave.sdo_delay_s > 0:
                            loop.call_later(slave.sdo_delay_s, to_slave, frame, slave)
                        else:
                            to_slave(frame, slave)
                    if on_event is not None:
                        on_event(event)

            async def told() -> None:
                assert commands is not None
                while True:
                    self._apply_command(await commands.get(), slaves, nodes, schedule, t_now())
                    wake.set()

            async with asyncio.TaskGroup() as group:
                receiver = group.create_task(receive())
                teller = group.create_task(told()) if commands is not None else None
                try:
                    while True:
                        for index in sorted(retimed):
                            schedule.retime(index, _us(t_now()))
                        retimed.clear()
                        event = schedule.peek()
                        if duration_s is not None and event.t_us >= _us(duration_s):
                            break
                        delay_s = start_s + event.t_us / _US_PER_S - clock()
                        if delay_s > 0:
                            wake.clear()
                            with contextlib.suppress(TimeoutError):
                                async with asyncio.timeout(delay_s):
                                    await wake.wait()
                            continue  # woken or due: look again (a retimed node may be first)
                        schedule.pop()
                        for emission in self._step(event, nodes):
                            frame = self._render(emission, emission.t_us, epoch_us)
                            await port.send(frame)
                            if on_sent is not None:
                                on_sent(frame, emission.t_us / _US_PER_S)
                        if event.kind is _Kind.BOOT:
                            slaves[event.node_index].boot_emergency()
                finally:
                    receiver.cancel()
                    if teller is not None:
                        teller.cancel()

    def _apply_command(
        self,
        command: RigCommand,
        slaves: Sequence[EncoderSlave],
        nodes: Sequence[_Node],
        schedule: _LiveSchedule,
        t_s: float,
    ) -> None:
        index = self._index(command.sensor)
        slave, node = slaves[index], nodes[index]
        if isinstance(command, SwapNode):
            # Another device on the same node id: it powers up, boots, is pre-operational.
            slave.reset(command.serial_number)
            if node.mode is not _NodeMode.OFF:
                node.mode = _NodeMode.PRE_OPERATIONAL
                node.reboot_pending = True
            node.deaf_until_s = -math.inf
            schedule.retime(index, _us(t_s))
        elif isinstance(command, RaiseEmergency):
            slave.emergency(command.error_code, command.error_register)
        elif isinstance(command, ClearEmergency):
            slave.clear_emergency()
        elif isinstance(command, AbortWrites):
            slave.abort_code, slave.abort_index = command.abort_code, command.index
        elif isinstance(command, DelaySdo):
            slave.sdo_delay_s = command.delay_s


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
        self._heap: list[tuple[int, int, int, int, int, _Event]] = []
        self._order = itertools.count()
        # Per node: the generation of its periodic events; older ones are dropped.
        self._generation = [0] * len(slaves)
        self._booted = [False] * len(slaves)
        jitter_us = _us(rig.pdo_jitter_s)
        self._jitter_us = jitter_us
        self._rngs = [
            np.random.default_rng([rig.seed, 0x50D1, index]) for index in range(len(slaves))
        ]
        for event in rig._scripted(()):
            self._push(event, -1)
        for index in range(len(slaves)):
            self._push(_Event(rig._boot_us(index), _Kind.BOOT, index), -1)
            self._push(next(rig._pdo_ticks(index)), 0)

    def _push(self, event: _Event, generation: int) -> None:
        entry = (event.t_us, event.kind.value, event.node_index, next(self._order), generation)
        heapq.heappush(self._heap, (*entry, event))

    def _current(self) -> tuple[int, _Event]:
        while True:
            *_, generation, event = self._heap[0]
            if generation < 0 or generation == self._generation[event.node_index]:
                return generation, event
            heapq.heappop(self._heap)

    def peek(self) -> _Event:
        return self._current()[1]

    def pop(self) -> _Event:
        _, event = self._current()
        heapq.heappop(self._heap)
        index = event.node_index
        if event.kind is _Kind.BOOT:
            self._booted[index] = True
            self._next_heartbeat(index, event.t_us)
        elif event.kind is _Kind.HEARTBEAT:
            self._next_heartbeat(index, event.t_us)
        elif event.kind is _Kind.PDO:
            self._next_pdo(index, event.t_us)
        return event

    def _next_heartbeat(self, index: int, after_us: int) -> None:
        period_ms = self._slaves[index].heartbeat_ms
        if period_ms > 0:  # 0: no heartbeat but the boot-up (CiA 301)
            event = _Event(after_us + period_ms * 1000, _Kind.HEARTBEAT, index)
            self._push(event, self._generation[index])

    def _next_pdo(self, index: int, after_us: int) -> None:
        period_ms = self._slaves[index].pdo_cycle_ms
        if period_ms > 0:  # 0: the event timer is off, no cyclic TPDO1
            jitter = (
                int(self._rngs[index].integers(0, self._jitter_us + 1)) if self._jitter_us else 0
            )
            event = _Event(after_us + period_ms * 1000 + jitter, _Kind.PDO, index)
            self._push(event, self._generation[index])

    def retime(self, index: int, now_us: int) -> None:
        """Drop the node's pending heartbeat and PDO tick; schedule them from now."""
        self._generation[index] += 1
        if self._booted[index]:
            self._next_heartbeat(index, now_us)
        self._next_pdo(index, now_us)


def _apply_nmt(nodes: Sequence[_Node], command: int, node_id: int, t_s: float) -> None:
    for node in nodes:
        if node_id in (NMT_ALL_NODES, node.node_id):
            node.on_nmt(command, t_s)
