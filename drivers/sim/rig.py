"""The simulated rig's CAN side: encoders that move, a scripted PLC, faults, candump logs.

Three layers, pure first:

* motion (`Motion`, `random_motion`): the TRUE sensor values h, l, θ over time;
* sensor truth (`SensorTruth`): each encoder's true coefficient and zero differ a little
  from the configured (corrected) ones, so the gateway's values are slightly off the
  truth, as on a real rig;
* traffic (`SimulatedRig`): what the bus carries — boot-up, heartbeats, TPDO1s, the PLC's
  requests, the faults — either generated offline as a list of `Frame`s (`generate`) or
  played live over a `CanPort` (`run`), where the nodes answer real NMT starts.

Both modes draw on one event schedule (`_schedule`) and one node state machine, so a log
generated offline is what the live rig would have sent given the same NMT starts.

I/O is kept to the edges: `write_candump_log` / `read_candump_log` (python-can's own
candump `-L` writer and reader) and `SimulatedRig.run`. `judge_placement` says whether a
target pose would have put the rod where it really must go (`GroundTruth.pose`).

Times: `t_s` is seconds since the rig powered up; frames carry `epoch_s + t_s`, computed
on whole microseconds so that a candump log (six decimals) round-trips exactly.
"""

from __future__ import annotations

import asyncio
import bisect
import heapq
import itertools
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Literal, NamedTuple

import can
import numpy as np

from compensation.rotations import matrix_from_zyz_deg, rotation_angle_deg
from compensation.sensors import corrected_value
from compensation.teaching import TeachingSet
from drivers.can.bus import frame_from_message
from drivers.can.frames import (
    NMT_ALL_NODES,
    NMT_START_REMOTE_NODE,
    CanLayout,
    Event,
    Frame,
    NmtCommand,
    NmtState,
    PlcCommand,
    classify,
    encode_heartbeat,
    encode_nmt_start,
    encode_plc_request,
    encode_tpdo,
)

if TYPE_CHECKING:
    from config.schema import (
        RodfeedConfig,
        SensorConfig,
        SensorName,
        SensorsConfig,
        WorkingRangeConfig,
    )
    from drivers.can.bus import CanPort
    from drivers.sim.truth import GroundTruth

SENSOR_ORDER: tuple[SensorName, ...] = ("lift", "translation", "angle")
DEFAULT_EPOCH_S = 1_700_000_000.0
# Largest zero error drawn per encoder. One angle count (0.086°) already swings the feed
# point ~0.6 mm at its ~0.4 m from the pivot, so the angle gets less: a zero that far off
# is the "zero never re-taken" fault, which a scenario scripts on purpose.
DEFAULT_ZERO_OFFSET_COUNTS: Mapping[SensorName, int] = MappingProxyType(
    {"lift": 3, "translation": 3, "angle": 1}
)
_US_PER_S = 1_000_000
# NMT command specifiers besides start (CiA 301): a rig that is told to stop or to go
# pre-operational must do so, or a gateway test of those paths would pass vacuously.
_NMT_STOP = 0x02
_NMT_ENTER_PRE_OPERATIONAL = 0x80
_NMT_RESET_NODE = 0x81
_NMT_RESET_COMMUNICATION = 0x82


def _us(t_s: float) -> int:
    return round(t_s * _US_PER_S)


# --------------------------------------------------------------------------- motion


class SensorValues(NamedTuple):
    """True (or read) values of the three sensors."""

    height_mm: float
    translation_mm: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class Hold:
    """Stay where the rig is for `duration_s` (a feed happens during a hold)."""

    duration_s: float


@dataclass(frozen=True, slots=True)
class MoveTo:
    """Move linearly to (height, translation, angle) over `duration_s`."""

    duration_s: float
    height_mm: float
    translation_mm: float
    angle_deg: float

    @property
    def target(self) -> SensorValues:
        return SensorValues(self.height_mm, self.translation_mm, self.angle_deg)


Segment = Hold | MoveTo


@dataclass(frozen=True, slots=True)
class HoldWindow:
    start_s: float
    end_s: float
    values: SensorValues


class Motion:
    """A scripted motion of the true sensor values; after the script the rig stays put."""

    def __init__(self, start: SensorValues | Sequence[float], segments: Iterable[Segment]):
        self.start = SensorValues(*(float(v) for v in start))
        self.segments: tuple[Segment, ...] = tuple(segments)
        # Breakpoints: at _times_s[i] the rig is at _points[i]; linear in between.
        times_s = [0.0]
        points = [self.start]
        holds: list[HoldWindow] = []
        for segment in self.segments:
            if segment.duration_s < 0 or not math.isfinite(segment.duration_s):
                raise ValueError(f"a segment needs a finite duration >= 0, got {segment}")
            here = points[-1]
            end_s = times_s[-1] + segment.duration_s
            if isinstance(segment, Hold):
                holds.append(HoldWindow(times_s[-1], end_s, here))
                nxt = here
            else:
                nxt = segment.target
            times_s.append(end_s)
            points.append(nxt)
        self._times_s = times_s
        self._points = points
        self.holds: tuple[HoldWindow, ...] = tuple(holds)

    @property
    def duration_s(self) -> float:
        return self._times_s[-1]

    def true_values_at(self, t_s: float) -> SensorValues:
        if t_s <= 0.0:
            return self._points[0]
        if t_s >= self._times_s[-1]:
            return self._points[-1]
        i = bisect.bisect_right(self._times_s, t_s) - 1
        t0_s, t1_s = self._times_s[i], self._times_s[i + 1]
        a, b = self._points[i], self._points[i + 1]
        if t1_s <= t0_s:
            return b
        f = (t_s - t0_s) / (t1_s - t0_s)
        return SensorValues(*(va + (vb - va) * f for va, vb in zip(a, b, strict=True)))

    def max_speeds(self) -> tuple[float, float, float]:
        """Highest speed of each axis over the script (mm/s, mm/s, deg/s)."""
        best = [0.0, 0.0, 0.0]
        for i in range(len(self._times_s) - 1):
            dt_s = self._times_s[i + 1] - self._times_s[i]
            if dt_s <= 0:
                continue
            for axis in range(3):
                speed = abs(self._points[i + 1][axis] - self._points[i][axis]) / dt_s
                best[axis] = max(best[axis], speed)
        return best[0], best[1], best[2]


def _in_exclusion(values: SensorValues, working_range: WorkingRangeConfig) -> bool:
    for box in working_range.exclusions:
        inside = all(
            interval is None or interval.contains(value)
            for interval, value in (
                (box.height_mm, values.height_mm),
                (box.translation_mm, values.translation_mm),
                (box.angle_deg, values.angle_deg),
            )
        )
        if inside:
            return True
    return False


def random_motion(
    working_range: WorkingRangeConfig,
    duration_s: float,
    seed: int,
    *,
    max_speed_mm_s: float = 50.0,
    max_speed_deg_s: float = 10.0,
    hold_range_s: tuple[float, float] = (1.0, 3.0),
    margin_mm: float = 5.0,
    margin_deg: float = 1.0,
) -> Motion:
    """Random targets inside the working range (not in an exclusion box), each reached at
    a random speed up to the maximum and held for a while, where a feed would happen.

    The straight path between two targets may cross an exclusion box: the rig's own
    controller avoids those, the encoders only see where it went.
    """
    rng = np.random.default_rng(seed)
    bounds = (
        (working_range.height_mm.min + margin_mm, working_range.height_mm.max - margin_mm),
        (
            working_range.translation_mm.min + margin_mm,
            working_range.translation_mm.max - margin_mm,
        ),
        (working_range.angle_deg.min + margin_deg, working_range.angle_deg.max - margin_deg),
    )

    def target() -> SensorValues:
        for _ in range(1000):
            values = SensorValues(*(float(rng.uniform(lo, hi)) for lo, hi in bounds))
            if not _in_exclusion(values, working_range):
                return values
        raise ValueError("the working range is (nearly) all excluded")

    start = target()
    segments: list[Segment] = []
    here = start
    elapsed_s = 0.0
    while elapsed_s < duration_s:
        hold_s = float(rng.uniform(*hold_range_s))
        segments.append(Hold(hold_s))
        elapsed_s += hold_s
        nxt = target()
        fraction = float(rng.uniform(0.4, 1.0))
        move_s = max(
            abs(nxt.height_mm - here.height_mm) / (max_speed_mm_s * fraction),
            abs(nxt.translation_mm - here.translation_mm) / (max_speed_mm_s * fraction),
            abs(nxt.angle_deg - here.angle_deg) / (max_speed_deg_s * fraction),
            0.1,
        )
        segments.append(MoveTo(move_s, *nxt))
        elapsed_s += move_s
        here = nxt
    return Motion(start, segments)


# --------------------------------------------------------------------- sensor truth


@dataclass(frozen=True, slots=True)
class EncoderTruth:
    """One encoder as it really is: true value = coefficient · (count − zero_count) + v0."""

    name: SensorName
    node_id: int
    coefficient: float
    zero_count: int
    zero_value: float

    def count_for(self, value: float) -> int:
        count = round((value - self.zero_value) / self.coefficient + self.zero_count)
        if not -(2**31) <= count < 2**31:
            raise ValueError(f"{self.name}: {value} maps to {count}, beyond int32")
        return count

    def value_for(self, count: int) -> float:
        return self.coefficient * (count - self.zero_count) + self.zero_value

    @classmethod
    def drawn(
        cls,
        name: SensorName,
        configured: SensorConfig,
        rng: np.random.Generator,
        *,
        relative_error: float = 1e-4,
        zero_offset_counts: int = 3,
    ) -> EncoderTruth:
        """The configured k is the two-point corrected one: right to ~1e-4, not exactly;
        and the zero drifts by a few counts between zeroings."""
        epsilon = float(rng.normal(0.0, relative_error))
        offset = int(rng.integers(-zero_offset_counts, zero_offset_counts + 1))
        return cls(
            name=name,
            node_id=configured.node_id,
            coefficient=configured.coefficient * (1.0 + epsilon),
            zero_count=configured.zero_count + offset,
            zero_value=configured.zero_value,
        )


@dataclass(frozen=True, slots=True)
class SensorTruth:
    lift: EncoderTruth
    translation: EncoderTruth
    angle: EncoderTruth

    @property
    def encoders(self) -> tuple[EncoderTruth, EncoderTruth, EncoderTruth]:
        return (self.lift, self.translation, self.angle)

    def by_name(self, name: SensorName) -> EncoderTruth:
        encoder: EncoderTruth = getattr(self, name)
        return encoder

    def counts_for(self, values: SensorValues) -> tuple[int, int, int]:
        return (
            self.lift.count_for(values.height_mm),
            self.translation.count_for(values.translation_mm),
            self.angle.count_for(values.angle_deg),
        )

    @classmethod
    def from_config(
        cls,
        sensors: SensorsConfig,
        seed: int,
        *,
        relative_error: float = 1e-4,
        zero_offset_counts: Mapping[SensorName, int] | int = DEFAULT_ZERO_OFFSET_COUNTS,
    ) -> SensorTruth:
        rng = np.random.default_rng(seed)
        drawn = [
            EncoderTruth.drawn(
                name,
                getattr(sensors, name),
                rng,
                relative_error=relative_error,
                zero_offset_counts=(
                    zero_offset_counts
                    if isinstance(zero_offset_counts, int)
                    else zero_offset_counts[name]
                ),
            )
            for name in SENSOR_ORDER
        ]
        return cls(*drawn)

    @classmethod
    def exact(cls, sensors: SensorsConfig) -> SensorTruth:
        """Encoders exactly as configured (tests that want no calibration error)."""
        encoders = [
            EncoderTruth(
                name,
                getattr(sensors, name).node_id,
                getattr(sensors, name).coefficient,
                getattr(sensors, name).zero_count,
                getattr(sensors, name).zero_value,
            )
            for name in SENSOR_ORDER
        ]
        return cls(*encoders)


# --------------------------------------------------------------------------- scripts


@dataclass(frozen=True, slots=True)
class PlcRequestScript:
    """The PLC sends this request at `t_s` (a repeat of a sequence is a retransmission)."""

    t_s: float
    command: PlcCommand
    sequence: int
    rod_index: int


@dataclass(frozen=True, slots=True)
class NmtStartScript:
    """Offline only: the gateway sends `[0x01, node_id]` at `t_s` (node 0 = all)."""

    t_s: float
    node_id: int = NMT_ALL_NODES


@dataclass(frozen=True, slots=True)
class StalePdo:
    """The sensor sends no PDO in [start_s, end_s) (cable, or the node hung)."""

    sensor: SensorName
    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class PreOperationalDrop:
    """The node falls back to pre-operational at `at_s`: a 0x7F heartbeat, then no PDOs
    until an NMT start.

    `restart_s`: offline, the gateway's NMT start to this node at that time (None: none);
    live, NMT starts that arrive before it are ignored (the device is not ready yet).
    """

    sensor: SensorName
    at_s: float
    restart_s: float | None = None


@dataclass(frozen=True, slots=True)
class ImplausibleValue:
    """In [start_s, end_s) the sensor reports the count of `reads` (its unit, mapped with
    its true coefficient): a value that cannot be true, e.g. far beyond its min/max."""

    sensor: SensorName
    start_s: float
    end_s: float
    reads: float


@dataclass(frozen=True, slots=True)
class WaterDrift:
    """Water in the sensor: from `start_s` its count drifts by `rate_counts_per_s`;
    after `end_s` the drift stops growing but stays (water does not dry out by itself)."""

    sensor: SensorName
    start_s: float
    rate_counts_per_s: float
    end_s: float | None = None

    def offset_counts(self, t_s: float) -> int:
        if t_s < self.start_s:
            return 0
        until_s = t_s if self.end_s is None else min(t_s, self.end_s)
        return round(self.rate_counts_per_s * (until_s - self.start_s))


MalformedKind = Literal["short_tpdo", "unknown_heartbeat_state", "short_plc_request", "remote_tpdo"]


@dataclass(frozen=True, slots=True)
class MalformedFrame:
    """One frame at `at_s` that breaks interfaces §4.

    short_tpdo: TPDO1 with 2 data bytes; unknown_heartbeat_state: heartbeat byte 0x42;
    short_plc_request: 0x210 with 2 bytes (command, `sequence`); remote_tpdo: a remote
    frame on the TPDO1 id. `sensor` picks the node for the TPDO and heartbeat kinds.
    """

    at_s: float
    kind: MalformedKind
    sensor: SensorName = "lift"
    sequence: int = 0


Fault = StalePdo | PreOperationalDrop | ImplausibleValue | WaterDrift | MalformedFrame


# ------------------------------------------------------------------- node behaviour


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

    def on_nmt(self, command: int, t_s: float) -> None:
        if self.mode is _NodeMode.OFF:
            return
        if command == NMT_START_REMOTE_NODE:
            if t_s >= self.deaf_until_s:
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

    def __post_init__(self) -> None:
        if self.pdo_cycle_s <= 0:
            raise ValueError("pdo_cycle_s must be > 0")
        if not 0 <= self.pdo_jitter_s < self.pdo_cycle_s / 4:
            raise ValueError("pdo_jitter_s must be in [0, pdo_cycle_s / 4)")
        if self.heartbeat_period_s < 0:
            raise ValueError("heartbeat_period_s must be >= 0")
        for fault in self.faults:
            if fault.sensor not in SENSOR_ORDER:
                raise ValueError(f"unknown sensor in {fault}")

    @classmethod
    def from_config(
        cls,
        config: RodfeedConfig,
        motion: Motion,
        *,
        seed: int = 0,
        sensors: SensorTruth | None = None,
        **options: object,
    ) -> SimulatedRig:
        """Layout, node ids and PDO cycle from the config; encoder truth drawn from `seed`
        unless given. `options` are the other fields (plc_requests, faults, ...)."""
        rig = cls(
            motion=motion,
            sensors=sensors or SensorTruth.from_config(config.sensors, seed),
            layout=CanLayout.from_config(config.can, config.sensors),
            pdo_cycle_s=config.can.pdo_cycle_ms / 1000.0,
            bitrate=config.can.bitrate,
            seed=seed,
        )
        return replace(rig, **options)  # type: ignore[arg-type]

    # ----------------------------------------------------------------- pure parts

    def _index(self, name: SensorName) -> int:
        return SENSOR_ORDER.index(name)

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
        name = SENSOR_ORDER[node_index]
        return any(
            isinstance(f, StalePdo) and f.sensor == name and f.start_s <= t_s < f.end_s
            for f in self.faults
        )

    def _pdo_ticks(self, node_index: int) -> Iterator[_Event]:
        # Spread the nodes over the cycle, as unsynchronised devices are.
        cycle_us = _us(self.pdo_cycle_s)
        phase_us = _us(self.boot_s) + (node_index + 1) * cycle_us // (len(SENSOR_ORDER) + 1)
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

    def _schedule(self, nmt_starts: Sequence[NmtStartScript]) -> Iterator[_Event]:
        """Every event, in time order; infinite (the periodic sources never end)."""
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
        sources: list[Iterator[_Event]] = [iter(scripted)]
        for index in range(len(SENSOR_ORDER)):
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

    async def run(
        self,
        port: CanPort,
        clock: Callable[[], float] = time.monotonic,
        *,
        duration_s: float | None = None,
        epoch_s: float | None = None,
        on_event: Callable[[Event], None] | None = None,
    ) -> None:
        """Play the rig over `port` until `duration_s` (None: until cancelled).

        One task reads `port.frames()` and applies NMT commands to the nodes (so nodes
        stay pre-operational and silent until the gateway starts them; node 0 starts
        all); `on_event` sees every classified frame received (e.g. the PLC answers).
        Sent frames carry `epoch_s + t_s` (default: wall time at start).
        """
        nodes = self._new_nodes()
        start_s = clock()
        epoch_us = _us(time.time() if epoch_s is None else epoch_s)
        # No scripted NMT here: starts are the ones that really arrive.
        schedule = self._schedule(())

        async def receive() -> None:
            async for frame in port.frames():
                event = classify(frame, self.layout)
                if isinstance(event, NmtCommand):
                    _apply_nmt(nodes, event.command, event.node_id, clock() - start_s)
                if on_event is not None:
                    on_event(event)

        async with asyncio.TaskGroup() as group:
            receiver = group.create_task(receive())
            try:
                for event in schedule:
                    if duration_s is not None and event.t_us >= _us(duration_s):
                        break
                    delay_s = start_s + event.t_us / _US_PER_S - clock()
                    if delay_s > 0:
                        await asyncio.sleep(delay_s)
                    for emission in self._step(event, nodes):
                        await port.send(self._render(emission, emission.t_us, epoch_us))
            finally:
                receiver.cancel()


def _apply_nmt(nodes: Sequence[_Node], command: int, node_id: int, t_s: float) -> None:
    for node in nodes:
        if node_id in (NMT_ALL_NODES, node.node_id):
            node.on_nmt(command, t_s)


# -------------------------------------------------------------------------- logs


def frames_to_messages(frames: Iterable[Frame], channel: str | None = None) -> list[can.Message]:
    """Frames as `can.Message`s (what python-can's writers take)."""
    return [
        can.Message(
            timestamp=frame.timestamp_s,
            arbitration_id=frame.arbitration_id,
            is_extended_id=frame.is_extended_id,
            is_remote_frame=frame.is_remote,
            is_error_frame=frame.is_error_frame,
            dlc=len(frame.data),
            data=None if frame.is_remote else frame.data,
            channel=channel,
        )
        for frame in frames
    ]


def write_candump_log(frames: Iterable[Frame], path: Path | str, channel: str = "vcan0") -> None:
    """A candump `-L` log written by python-can's own writer, so `can.LogReader` reads it.

    python-can appends the direction (` R`) to each line; candump's `-L` readers and
    canplayer ignore it. An error frame loses its class bits in this format.
    """
    with can.CanutilsLogWriter(str(path), channel=channel) as writer:
        for message in frames_to_messages(frames):
            writer.on_message_received(message)


def read_candump_log(path: Path | str) -> list[Frame]:
    with can.LogReader(str(path)) as reader:
        return [frame_from_message(message) for message in reader]


# --------------------------------------------------------------------- placement


@dataclass(frozen=True, slots=True)
class PlacementVerdict:
    success: bool
    position_error_mm: float
    angle_error_deg: float


def judge_placement(
    target_pose: Sequence[float] | np.ndarray,
    true_values: SensorValues | Sequence[float],
    truth: GroundTruth,
    *,
    position_tolerance_mm: float = 2.0,
    angle_tolerance_deg: float = 1.0,
) -> PlacementVerdict:
    """Would the rod go in if the robot went to `target_pose` (x, y, z mm; A, B, C deg
    Z-Y-Z) while the rig truly stands at `true_values`? The orientation error is the
    angle of the relative rotation: Euler differences mislead near B = 0."""
    target = np.asarray(target_pose, dtype=np.float64).reshape(6)
    true_pose = truth.pose(np.asarray(true_values, dtype=np.float64).reshape(1, 3))[0]
    position_error_mm = float(np.linalg.norm(target[:3] - true_pose[:3]))
    angle_error_deg = float(
        rotation_angle_deg(matrix_from_zyz_deg(target[3:]), matrix_from_zyz_deg(true_pose[3:]))
    )
    return PlacementVerdict(
        success=position_error_mm <= position_tolerance_mm
        and angle_error_deg <= angle_tolerance_deg,
        position_error_mm=position_error_mm,
        angle_error_deg=angle_error_deg,
    )


def read_values(
    true_values: np.ndarray, encoders: SensorTruth, sensors: SensorsConfig
) -> np.ndarray:
    """What the gateway reads (N, 3) at true sensor values (N, 3): the encoders' counts,
    with their true coefficient and zero errors, corrected with the configured ones."""
    rows = []
    for row in np.atleast_2d(np.asarray(true_values, dtype=np.float64)):
        counts = encoders.counts_for(SensorValues(*(float(v) for v in row)))
        rows.append(
            [
                float(corrected_value(count, getattr(sensors, name)))
                for name, count in zip(SENSOR_ORDER, counts, strict=True)
            ]
        )
    return np.array(rows)


def teach_positions(
    true_values: np.ndarray,
    truth: GroundTruth,
    encoders: SensorTruth,
    sensors: SensorsConfig,
    rng: np.random.Generator,
    *,
    exact: bool = False,
) -> TeachingSet:
    """An operator teaching the rod at these true sensor positions: the sensor columns
    are what the gateway reads, the poses what the robot reports (the truth, plus
    teaching noise unless `exact`, which makes a held-out set whose poses ARE truth)."""
    values = np.atleast_2d(np.asarray(true_values, dtype=np.float64))
    poses = truth.pose(values) if exact else truth.teach(values, rng)
    return TeachingSet(read_values(values, encoders, sensors), poses)
