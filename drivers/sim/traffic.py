"""The simulated rig's CAN traffic, pure: boot-up, heartbeats, TPDO1s, the PLC's requests
and the faults, from three CANopen encoder nodes that follow a `Motion`. No bus, no
clock, no I/O.

`SimulatedRig.generate` gives the traffic as a list of `Frame`s, as a candump would log
it; `drivers.sim.live.run_live` plays the same rig in real time over a `CanPort`, where
the nodes answer real NMT starts. Both drive one node state machine: `NodeState` (each
node's NMT state, `apply_nmt`), the rig's events (`RigEvent`) and `SimulatedRig.step`,
which applies one event to the nodes and gives the frames it puts on the bus
(`Emission`, stamped by `render`). So a log generated offline is what the live rig
would have sent given the same NMT starts.

Offline there is no SDO: the heartbeat and TPDO1 periods are the rig's fields
(`_schedule`), and the logs it writes are what they were. Live, the nodes are also
CANopen slaves whose object dictionary sets those periods (see `drivers.sim.live`).

Times: `t_s` is seconds since the rig powered up; frames carry `epoch_s + t_s`, computed
on whole microseconds (`to_us`) so that a candump log (six decimals) round-trips
exactly.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import TYPE_CHECKING, Literal, TypedDict, Unpack

import numpy as np

from config.base import SENSOR_NAMES
from drivers.can.canopen_frames import (
    NMT_ALL_NODES,
    NMT_START_REMOTE_NODE,
    NmtState,
    encode_heartbeat,
    encode_nmt_start,
    encode_tpdo,
)
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc_frames import PlcCommand, encode_plc_request
from drivers.sim.faults import (
    Fault,
    ImplausibleValue,
    MalformedFrame,
    NmtStartScript,
    PlcRequestScript,
    PreOperationalDrop,
    StalePdo,
    WaterDrift,
)
from drivers.sim.motion import Motion, SensorValues
from drivers.sim.sensors import SensorTruth

if TYPE_CHECKING:
    from config.base import SensorName
    from config.schema import RodfeedConfig

DEFAULT_EPOCH_S = 1_700_000_000.0
# The serial number a simulated node reports when none is given (interfaces §9): one
# per node id, so that the three differ.
DEFAULT_SERIAL_BASE = 40_600_000
US_PER_S = 1_000_000
# NMT command specifiers besides start (CiA 301): a rig that is told to stop or to go
# pre-operational must do so, or a gateway test of those paths would pass vacuously.
_NMT_STOP = 0x02
_NMT_ENTER_PRE_OPERATIONAL = 0x80
_NMT_RESET_NODE = 0x81
_NMT_RESET_COMMUNICATION = 0x82


def to_us(t_s: float) -> int:
    """Seconds as the whole microseconds every time of the rig is kept in."""
    return round(t_s * US_PER_S)


class NodeMode(Enum):
    """Where a node is in its CANopen life (CiA 301's NMT states, and not booted yet)."""

    OFF = "off"  # not booted yet
    PRE_OPERATIONAL = "pre_operational"
    OPERATIONAL = "operational"
    STOPPED = "stopped"


_HEARTBEAT_OF_MODE = {
    NodeMode.PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
    NodeMode.OPERATIONAL: NmtState.OPERATIONAL,
    NodeMode.STOPPED: NmtState.STOPPED,
}


@dataclass(slots=True)
class NodeState:
    """One encoder node's NMT state: what it does with NMT commands (`on_nmt`)."""

    name: SensorName
    node_id: int
    mode: NodeMode = NodeMode.OFF
    # NMT starts before this are ignored (a PreOperationalDrop that is not over yet).
    deaf_until_s: float = -math.inf
    reboot_pending: bool = False
    # Live: the node's CANopen slave refuses a start now (its error register is set).
    refuses_start: Callable[[], bool] = lambda: False

    def on_nmt(self, command: int, t_s: float) -> None:
        if self.mode is NodeMode.OFF:
            return
        if command == NMT_START_REMOTE_NODE:
            if t_s >= self.deaf_until_s and not self.refuses_start():
                self.mode = NodeMode.OPERATIONAL
        elif command == _NMT_STOP:
            self.mode = NodeMode.STOPPED
        elif command == _NMT_ENTER_PRE_OPERATIONAL:
            self.mode = NodeMode.PRE_OPERATIONAL
        elif command in (_NMT_RESET_NODE, _NMT_RESET_COMMUNICATION):
            # A reset ends in a boot-up message and pre-operational.
            self.mode = NodeMode.PRE_OPERATIONAL
            self.reboot_pending = True


class EventKind(Enum):
    """What a `RigEvent` is."""

    # The value orders events at the same microsecond: state changes first.
    NMT = 0
    BOOT = 1
    DROP = 2
    PLC = 3
    MALFORMED = 4
    HEARTBEAT = 5
    PDO = 6


@dataclass(frozen=True, slots=True)
class RigEvent:
    """Something that happens on the rig at `t_us`: a node's boot, heartbeat or PDO tick
    (`node_index`), or a scripted NMT start, PLC request or fault (`payload`)."""

    t_us: int
    kind: EventKind
    node_index: int = -1
    payload: object = None


@dataclass(frozen=True, slots=True)
class Emission:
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
    return math.ceil((47 + 8 * data_bytes) * 1.2 * US_PER_S / bitrate)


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
    # Live only (`drivers.sim.live`): the serial each encoder node reports in 0x1018
    # sub 4 (default DEFAULT_SERIAL_BASE + node id; `from_config` takes the configured
    # ones).
    serial_numbers: Mapping[SensorName, int] = field(default_factory=dict)
    # Live only (`drivers.sim.live`): (error code, error register) a node has from
    # power-up: its boot EMCY says it, 0x1001/0x1003 hold it, and it refuses NMT start
    # until it clears.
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

    # ------------------- the events and the step (the live runner drives them too)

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

    def pdo_ticks(self, node_index: int) -> Iterator[RigEvent]:
        """The node's PDO ticks at the rig's `pdo_cycle_s`, each jittered; infinite."""
        # Spread the nodes over the cycle, as unsynchronised devices are.
        cycle_us = to_us(self.pdo_cycle_s)
        phase_us = to_us(self.boot_s) + (node_index + 1) * cycle_us // (len(SENSOR_NAMES) + 1)
        rng = np.random.default_rng([self.seed, 0x50D0, node_index])
        jitter_us = to_us(self.pdo_jitter_s)
        for k in itertools.count():
            delay_us = int(rng.integers(0, jitter_us + 1)) if jitter_us else 0
            yield RigEvent(phase_us + k * cycle_us + delay_us, EventKind.PDO, node_index)

    def boot_us(self, node_index: int) -> int:
        """When the node boots (its boot-up message)."""
        # Devices on one power rail still boot a few hundred microseconds apart.
        return to_us(self.boot_s) + 500 + 700 * node_index

    def _heartbeats(self, node_index: int) -> Iterator[RigEvent]:
        boot_us = self.boot_us(node_index)
        yield RigEvent(boot_us, EventKind.BOOT, node_index)
        if self.heartbeat_period_s <= 0:
            return
        period_us = to_us(self.heartbeat_period_s)
        for k in itertools.count(1):
            yield RigEvent(boot_us + k * period_us, EventKind.HEARTBEAT, node_index)

    def scripted_events(self, nmt_starts: Sequence[NmtStartScript]) -> list[RigEvent]:
        """The scripted events (NMT starts offline, PLC requests, faults), in time order."""
        scripted: list[RigEvent] = [
            RigEvent(to_us(s.t_s), EventKind.NMT, payload=s.node_id) for s in nmt_starts
        ]
        scripted += [RigEvent(to_us(r.t_s), EventKind.PLC, payload=r) for r in self.plc_requests]
        for fault in self.faults:
            if isinstance(fault, PreOperationalDrop):
                index = self._index(fault.sensor)
                scripted.append(RigEvent(to_us(fault.at_s), EventKind.DROP, index, fault))
            elif isinstance(fault, MalformedFrame):
                index = self._index(fault.sensor)
                scripted.append(RigEvent(to_us(fault.at_s), EventKind.MALFORMED, index, fault))
        scripted.sort(key=lambda e: (e.t_us, e.kind.value))
        return scripted

    def _schedule(self, nmt_starts: Sequence[NmtStartScript]) -> Iterator[RigEvent]:
        """Every event, in time order; infinite (the periodic sources never end)."""
        sources: list[Iterator[RigEvent]] = [iter(self.scripted_events(nmt_starts))]
        for index in range(len(SENSOR_NAMES)):
            sources.append(self._heartbeats(index))
            sources.append(self.pdo_ticks(index))
        return heapq.merge(*sources, key=lambda e: (e.t_us, e.kind.value, e.node_index))

    def _offline_restarts(self) -> list[NmtStartScript]:
        return [
            NmtStartScript(f.restart_s, self.sensors.by_name(f.sensor).node_id)
            for f in self.faults
            if isinstance(f, PreOperationalDrop) and f.restart_s is not None
        ]

    def new_nodes(self) -> list[NodeState]:
        """The nodes at power-up: not booted yet."""
        return [NodeState(e.name, e.node_id) for e in self.sensors.encoders]

    def step(self, event: RigEvent, nodes: list[NodeState]) -> list[Emission]:
        """Apply one event to the nodes; the frames it puts on the bus."""
        t_s = event.t_us / US_PER_S
        layout = self.layout
        if event.kind is EventKind.NMT:
            assert isinstance(event.payload, int)
            frame = encode_nmt_start(event.payload, layout)
            apply_nmt(nodes, NMT_START_REMOTE_NODE, event.payload, t_s)
            return [Emission(event.t_us, frame)]
        if event.kind is EventKind.PLC:
            request = event.payload
            assert isinstance(request, PlcRequestScript)
            frame = encode_plc_request(request.command, request.sequence, request.rod_index, layout)
            return [Emission(event.t_us, frame)]
        if event.kind is EventKind.MALFORMED:
            assert isinstance(event.payload, MalformedFrame)
            return [Emission(event.t_us, self._malformed(event.payload, t_s))]
        node = nodes[event.node_index]
        out: list[Emission] = []
        if node.reboot_pending:
            node.reboot_pending = False
            out.append(
                Emission(event.t_us, encode_heartbeat(node.node_id, NmtState.BOOT_UP, layout))
            )
        if event.kind is EventKind.BOOT:
            node.mode = NodeMode.PRE_OPERATIONAL
            frame = encode_heartbeat(node.node_id, NmtState.BOOT_UP, layout)
            out.append(Emission(event.t_us, frame))
        elif event.kind is EventKind.DROP:
            assert isinstance(event.payload, PreOperationalDrop)
            if node.mode is not NodeMode.OFF:
                node.mode = NodeMode.PRE_OPERATIONAL
                restart_s = event.payload.restart_s
                node.deaf_until_s = restart_s if restart_s is not None else -math.inf
                frame = encode_heartbeat(node.node_id, NmtState.PRE_OPERATIONAL, layout)
                out.append(Emission(event.t_us, frame))
        elif event.kind is EventKind.HEARTBEAT:
            state = _HEARTBEAT_OF_MODE.get(node.mode)
            if state is not None:
                out.append(Emission(event.t_us, encode_heartbeat(node.node_id, state, layout)))
        elif (
            event.kind is EventKind.PDO
            and node.mode is NodeMode.OPERATIONAL
            and not self._is_stale(event.node_index, t_s)
        ):
            placeholder = Frame(layout.tpdo1_id(node.node_id))
            out.append(Emission(event.t_us, placeholder, event.node_index))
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

    def render(self, emission: Emission, t_us: int, epoch_us: int) -> Frame:
        """The frame of `emission` as sent at `t_us` (a PDO's count sampled then)."""
        timestamp_s = (epoch_us + t_us) / US_PER_S
        if emission.pdo_node_index < 0:
            return replace(emission.frame, timestamp_s=timestamp_s)
        encoder = self.sensors.encoders[emission.pdo_node_index]
        count = self.sample_at(t_us / US_PER_S).counts[emission.pdo_node_index]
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
        nodes = self.new_nodes()
        end_us = to_us(duration_s)
        wanted: list[Emission] = []
        starts = [*nmt_starts, *self._offline_restarts()]
        for event in self._schedule(starts):
            if event.t_us >= end_us:
                break
            wanted.extend(self.step(event, nodes))
        wanted.sort(key=lambda e: (e.t_us, e.frame.arbitration_id))
        epoch_us = to_us(epoch_s)
        frames: list[Frame] = []
        bus_free_us = -1
        for emission in wanted:
            duration_us = _frame_time_us(emission.frame, self.bitrate)
            # A timestamp marks the end of reception: the frame waits for the bus, then
            # takes its own time on the wire.
            t_us = max(emission.t_us, bus_free_us) + duration_us
            bus_free_us = t_us
            frames.append(self.render(emission, t_us, epoch_us))
        return frames

    def serial_number(self, name: SensorName) -> int:
        """The serial the node of `name` reports in 0x1018 sub 4 (live only)."""
        return self.serial_numbers.get(
            name, DEFAULT_SERIAL_BASE + self.sensors.by_name(name).node_id
        )


def apply_nmt(nodes: Sequence[NodeState], command: int, node_id: int, t_s: float) -> None:
    """An NMT command to the nodes it addresses (node 0: every node)."""
    for node in nodes:
        if node_id in (NMT_ALL_NODES, node.node_id):
            node.on_nmt(command, t_s)
