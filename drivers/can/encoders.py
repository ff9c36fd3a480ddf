"""The three draw-wire encoders' state, from their TPDO1s and heartbeats: no I/O.

Every method takes the time (`now_s`, seconds as float) from the caller, so the live
gateway passes its clock and a log replayer passes the log's timestamps. Ages are
measured only on that one clock: a frame's own `timestamp_s` is not mixed in, because
on a live bus it is the kernel's epoch time while the gateway may run on a monotonic one.

Staleness comes from PDOs alone: many devices send no heartbeat (producer time 0x1017
is 0) apart from the boot-up message. A PDO received after a non-operational heartbeat
means the node is operational now (CANopen nodes send PDOs only when operational), so a
device that announced boot-up once and then was started is not held NOT_OPERATIONAL.

Jumps (interfaces §14): a PDO whose count moved further since the previous one than the
axis can move (`max_rate_per_s` times the time between them, that time taken as at
least one PDO cycle, because frames can arrive in bursts, plus two counts of
quantisation) makes the sensor IMPLAUSIBLE, until `stale_after_cycles` PDOs in a row
agree with each other again. The rate is taken on counts times the coefficient, so a
new zero point is never a jump.

Devices (interfaces §9): an EMCY with a non-zero error code makes the sensor EMERGENCY
until an EMCY with code 0x0000 (or the node's boot-up: a rebooted node starts without
the error). What device management found out about the node (`set_device`: a wrong
device, a serial that could not be verified, the identity read) is set by the reducer.

A node's own traffic (`watch.TrafficWatch`, which the reducer feeds): two senders on its
TPDO make the sensor TWO_SENDERS, an EMCY flood with an error in it EMERGENCY, each
until that traffic has been clean for `can.traffic_clear_ms`. Every refusal of a sensor
is 0x81 but for an implausible value (0x85); its name in answers, events and metrics is
`SensorHealth.refusal_name` (an emergency is `sensor_emergency`, not a stale sensor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

from compensation.sensors import corrected_value
from config.base import SENSOR_NAMES
from drivers.can.canopen_frames import Emergency, Heartbeat, NmtState, TpdoPosition
from drivers.can.plc_frames import Outcome
from drivers.can.watch import TrafficWatch

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorConfig, SensorsConfig
    from drivers.can.devices import DeviceIdentity
    from drivers.can.events import Event


class SensorHealth(Enum):
    OK = "ok"
    NEVER_SEEN = "never_seen"
    STALE = "stale"
    HEARTBEAT_LOST = "heartbeat_lost"
    NOT_OPERATIONAL = "not_operational"
    IMPLAUSIBLE = "implausible"
    # Device management (interfaces §9): another device than the configured serial; a
    # serial expected that could not be read (yet); an active EMCY.
    WRONG_DEVICE = "wrong_device"
    NOT_IDENTIFIED = "not_identified"
    EMERGENCY = "emergency"
    # Another node sends on its TPDO's COB-ID, or faster than can.pdo_cycle_ms (watch).
    TWO_SENDERS = "two_senders"

    @property
    def refusal_outcome(self) -> Outcome | None:
        if self is SensorHealth.OK:
            return None
        if self is SensorHealth.IMPLAUSIBLE:
            return Outcome.IMPLAUSIBLE
        return Outcome.SENSOR_STALE

    @property
    def refusal_name(self) -> str | None:
        """The refusal's name in the answer's event, `state` and the metrics' `outcome`
        label: its outcome's, but an EMCY is no stale sensor. The PLC byte stays 0x81
        (interfaces §4), so the name cannot be the enum's: this is the one place."""
        if self is SensorHealth.EMERGENCY:
            return "sensor_emergency"
        outcome = self.refusal_outcome
        return None if outcome is None else outcome.name.lower()


@dataclass(frozen=True, slots=True)
class NmtStart:
    """Action: send an NMT start to this node (`canopen_frames.encode_nmt_start`)."""

    node_id: int
    reason: str


@dataclass(frozen=True, slots=True)
class SensorReading:
    name: SensorName
    node_id: int
    unit: str
    health: SensorHealth
    count: int | None
    value: float | None
    age_ms: float | None
    nmt_state: NmtState | None
    heartbeat_age_ms: float | None
    detail: str
    # What device management read of the node (None: not identified, or replay).
    identity: DeviceIdentity | None = None
    # The active EMCY (error code, error register), if any.
    emergency: tuple[int, int] | None = None


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a request cannot be served now; `outcome` is the PLC answer's byte 2, `name`
    its name (`SensorHealth.refusal_name`)."""

    outcome: Outcome
    sensor: SensorName
    message: str
    name: str = ""


@dataclass(frozen=True, slots=True)
class SensorSnapshot:
    taken_s: float
    lift: SensorReading
    translation: SensorReading
    angle: SensorReading

    @property
    def readings(self) -> tuple[SensorReading, SensorReading, SensorReading]:
        return (self.lift, self.translation, self.angle)

    @property
    def all_ok(self) -> bool:
        return all(r.health is SensorHealth.OK for r in self.readings)

    def refusal(self) -> Refusal | None:
        """The reason to refuse a request, or None when every sensor is OK.

        Stale or not operational (0x81) wins over implausible (0x85): a value from a
        sensor that is not reporting says nothing, and the fix is on the bus first.
        """
        failing = [r for r in self.readings if r.health is not SensorHealth.OK]
        if not failing:
            return None
        failing.sort(key=lambda r: r.health is SensorHealth.IMPLAUSIBLE)
        first = failing[0]
        outcome, name = first.health.refusal_outcome, first.health.refusal_name
        assert outcome is not None
        assert name is not None
        message = "; ".join(f"{r.name} sensor (node {r.node_id:#04x}): {r.detail}" for r in failing)
        return Refusal(outcome, first.name, message, name)


# Counts of quantisation a PDO may move beyond the axis's rate without being a jump.
JUMP_SLACK_COUNTS = 2


@dataclass(slots=True)
class _NodeState:
    count: int | None = None
    pdo_s: float | None = None
    jump: str | None = None  # why the last readings are not believed, while they are not
    agreeing: int = 0
    # The last reading inside min..max and its time: what a jump is measured from (a
    # reading out of range is no position to move from).
    baseline_count: int | None = None
    baseline_s: float = 0.0
    heartbeat_state: NmtState | None = None
    heartbeat_s: float | None = None
    pdo_since_heartbeat: bool = False
    last_start_s: float | None = None
    boot_s: float | None = None  # the last boot-up answered with a start
    boot_pending: bool = False  # boot-ups came since, too soon to answer: `poll` does
    emergency: Emergency | None = None
    # Set by device management: why the node is not used (WRONG_DEVICE, NOT_IDENTIFIED).
    device_health: SensorHealth | None = None
    device_detail: str = ""
    identity: DeviceIdentity | None = None
    # Set by device management: said after the detail while the sensor is not OK (a
    # node not on the bus yet, the error register that keeps it from starting).
    device_note: str = ""


class EncoderTracker:
    """Per encoder node: last count and its time, NMT state, last heartbeat time."""

    def __init__(
        self,
        can: CanConfig,
        sensors: SensorsConfig,
        *,
        nmt_retry_s: float = 1.0,
        start_s: float | None = None,
    ) -> None:
        """`nmt_retry_s`: least time between two NMT starts to one node.

        `start_s`: when listening began; the heartbeat timeout of a node that never
        sent one counts from here (default: the first call that passes a time).
        """
        self._stale_after_s = can.stale_after_cycles * can.pdo_cycle_ms / 1000.0
        self._heartbeat_timeout_s = can.heartbeat_timeout_ms / 1000.0
        self._nmt_retry_s = nmt_retry_s
        self._start_s = start_s
        self._sensors: dict[SensorName, SensorConfig] = {
            name: getattr(sensors, name) for name in SENSOR_NAMES
        }
        self._by_node: dict[int, SensorName] = {
            cfg.node_id: name for name, cfg in self._sensors.items()
        }
        self._nodes: dict[int, _NodeState] = {node: _NodeState() for node in self._by_node}
        self._cycle_s = can.pdo_cycle_ms / 1000.0
        self._agree_after = math.ceil(can.stale_after_cycles)
        # The reducer feeds it; it reads this table, so a zeroing is seen there too.
        self.watch = TrafficWatch(can, self._sensors)

    def set_calibration(self, name: SensorName, sensor: SensorConfig) -> None:
        """Use a new coefficient or zero point for a sensor (after zeroing); same node."""
        if sensor.node_id != self._sensors[name].node_id:
            raise ValueError(f"{name}: a calibration cannot move the sensor to another node")
        self._sensors[name] = sensor

    def calibration(self, name: SensorName) -> SensorConfig:
        return self._sensors[name]

    def sensor_of(self, node_id: int) -> SensorName | None:
        return self._by_node.get(node_id)

    def set_device(
        self,
        node_id: int,
        *,
        identity: DeviceIdentity | None,
        health: SensorHealth | None = None,
        detail: str = "",
    ) -> None:
        """What device management found: the identity read, and `health` (WRONG_DEVICE,
        NOT_IDENTIFIED) with its `detail` while the node must not be used (None: usable)."""
        state = self._nodes[node_id]
        state.identity = identity
        state.device_health = health
        state.device_detail = detail

    def set_device_note(self, node_id: int, note: str) -> None:
        """What device management adds to the detail of a sensor that is not OK."""
        self._nodes[node_id].device_note = note

    def heartbeat_state(self, node_id: int) -> NmtState | None:
        """What the node's last heartbeat said, unless a PDO came since."""
        state = self._nodes[node_id]
        return None if state.pdo_since_heartbeat else state.heartbeat_state

    def note_start(self, node_id: int, now_s: float) -> None:
        """An NMT start went to the node outside `observe`/`poll` (after identifying it)."""
        self._nodes[node_id].last_start_s = now_s

    def identity(self, name: SensorName) -> DeviceIdentity | None:
        return self._nodes[self._sensors[name].node_id].identity

    @property
    def stale_after_s(self) -> float:
        return self._stale_after_s

    def _started(self, now_s: float) -> float:
        if self._start_s is None:
            self._start_s = now_s
        return self._start_s

    def initial_actions(self, now_s: float) -> tuple[NmtStart, ...]:
        """Start every node: nodes already pre-operational when we came up say nothing."""
        self._started(now_s)
        actions = []
        for node_id, state in self._nodes.items():
            state.last_start_s = now_s
            actions.append(NmtStart(node_id, "gateway start-up"))
        return tuple(actions)

    def observe(self, event: Event, now_s: float) -> tuple[NmtStart, ...]:
        """Take in one classified frame received at `now_s`; return what to send."""
        self._started(now_s)
        if isinstance(event, TpdoPosition):
            tpdo_state = self._nodes.get(event.node_id)
            if tpdo_state is not None:
                self._check_jump(self._by_node[event.node_id], tpdo_state, event.count, now_s)
                tpdo_state.count = event.count
                tpdo_state.pdo_s = now_s
                tpdo_state.pdo_since_heartbeat = True
            return ()
        if isinstance(event, Emergency):
            emcy_state = self._nodes.get(event.node_id)
            if emcy_state is not None:
                emcy_state.emergency = None if event.is_reset else event
            return ()
        if isinstance(event, Heartbeat):
            state = self._nodes.get(event.node_id)
            if state is None:
                return ()
            state.heartbeat_state = event.state
            state.heartbeat_s = now_s
            state.pdo_since_heartbeat = False
            if event.state is NmtState.BOOT_UP:
                # A rebooted node has no active error until it says so again.
                state.emergency = None
                self.watch.rebooted(event.node_id)
                # A reboot: start it now, whatever was sent before; but at most once per
                # nmt_retry_s, or a flood of boot-ups is answered frame for frame. The
                # last one is never lost: `poll` answers it once that time is up.
                since_s = None if state.boot_s is None else now_s - state.boot_s
                if since_s is not None and 0 <= since_s < self._nmt_retry_s:
                    state.boot_pending = True
                    return ()
                state.boot_s = state.last_start_s = now_s
                state.boot_pending = False
                return (NmtStart(event.node_id, "boot-up"),)
            if event.state is NmtState.PRE_OPERATIONAL and self._may_start(state, now_s):
                state.last_start_s = now_s
                return (NmtStart(event.node_id, "pre-operational"),)
        return ()

    def _check_jump(self, name: SensorName, state: _NodeState, count: int, now_s: float) -> None:
        cfg = self._sensors[name]
        # Plain arithmetic of compensation.sensors.corrected_value: this runs for every PDO.
        value = cfg.coefficient * (count - cfg.zero_count) + cfg.zero_value
        if not cfg.min_value <= value <= cfg.max_value:
            return  # implausible by its value already
        previous, previous_s = state.baseline_count, state.baseline_s
        state.baseline_count, state.baseline_s = count, now_s
        if previous is None:
            return
        dt_s = max(now_s - previous_s, self._cycle_s)
        moved = abs(count - previous) * abs(cfg.coefficient)
        allowed = cfg.max_rate_per_s * dt_s + JUMP_SLACK_COUNTS * abs(cfg.coefficient)
        if moved > allowed:
            before = float(corrected_value(previous, cfg))
            after = float(corrected_value(count, cfg))
            state.jump = (
                f"jumped from {before:.3f} to {after:.3f} {cfg.unit} in "
                f"{(now_s - previous_s) * 1000:.0f} ms, faster than the axis can move "
                f"(max_rate_per_s {cfg.max_rate_per_s:g}); not believed until "
                f"{self._agree_after} readings agree"
            )
            state.agreeing = 0
        elif state.jump is not None:
            state.agreeing += 1
            if state.agreeing >= self._agree_after:
                state.jump, state.agreeing = None, 0

    def poll(self, now_s: float) -> tuple[NmtStart, ...]:
        """Call periodically: start again nodes that send no PDOs and say nothing why.

        An NMT start to an operational node is harmless; a node that missed the start
        (or rebooted while we were deaf) otherwise stays silent for good.
        """
        self._started(now_s)
        actions = []
        for node_id, state in self._nodes.items():
            if state.boot_pending and state.boot_s is not None:
                if now_s - state.boot_s >= self._nmt_retry_s:
                    state.boot_pending = False
                    state.boot_s = state.last_start_s = now_s
                    actions.append(NmtStart(node_id, "boot-up"))
                continue
            silent = state.pdo_s is None or now_s - state.pdo_s > self._stale_after_s
            stopped = state.heartbeat_state is NmtState.STOPPED and not state.pdo_since_heartbeat
            if silent and not stopped and self._may_start(state, now_s):
                state.last_start_s = now_s
                actions.append(NmtStart(node_id, "no PDO"))
        return tuple(actions)

    def _may_start(self, state: _NodeState, now_s: float) -> bool:
        return state.last_start_s is None or now_s - state.last_start_s >= self._nmt_retry_s

    def snapshot(self, now_s: float) -> SensorSnapshot:
        start_s = self._started(now_s)
        readings = {
            name: self._reading(name, cfg, self._nodes[cfg.node_id], now_s, start_s)
            for name, cfg in self._sensors.items()
        }
        return SensorSnapshot(now_s, readings["lift"], readings["translation"], readings["angle"])

    def _reading(
        self, name: SensorName, cfg: SensorConfig, state: _NodeState, now_s: float, start_s: float
    ) -> SensorReading:
        value = None
        age_ms = None
        if state.count is not None:
            value = float(corrected_value(state.count, cfg))
        if state.pdo_s is not None:
            age_ms = max(0.0, now_s - state.pdo_s) * 1000.0
        heartbeat_age_ms = None
        if state.heartbeat_s is not None:
            heartbeat_age_ms = max(0.0, now_s - state.heartbeat_s) * 1000.0
        nmt_state = state.heartbeat_state
        if state.pdo_since_heartbeat:
            nmt_state = NmtState.OPERATIONAL

        health, detail = self._judge(
            cfg,
            state=state,
            nmt_state=nmt_state,
            value=value,
            age_ms=age_ms,
            now_s=now_s,
            start_s=start_s,
        )
        if health is not SensorHealth.OK and state.device_note:
            detail = f"{detail}; {state.device_note}"
        emcy = state.emergency
        return SensorReading(
            name=name,
            node_id=cfg.node_id,
            unit=cfg.unit,
            health=health,
            count=state.count,
            value=value,
            age_ms=age_ms,
            nmt_state=nmt_state,
            heartbeat_age_ms=heartbeat_age_ms,
            detail=detail,
            identity=state.identity,
            emergency=None if emcy is None else (emcy.error_code, emcy.error_register),
        )

    def _judge(
        self,
        cfg: SensorConfig,
        *,
        state: _NodeState,
        nmt_state: NmtState | None,
        value: float | None,
        age_ms: float | None,
        now_s: float,
        start_s: float,
    ) -> tuple[SensorHealth, str]:
        # Most fundamental first: a node that is not ours says nothing of our axis; a lost
        # heartbeat makes the last NMT state (and the last EMCY) old news.
        if state.device_health is not None:
            return state.device_health, state.device_detail
        if self._heartbeat_timeout_s > 0:
            since_s = state.heartbeat_s if state.heartbeat_s is not None else start_s
            silence_s = now_s - since_s
            if silence_s > self._heartbeat_timeout_s:
                return (
                    SensorHealth.HEARTBEAT_LOST,
                    f"no heartbeat for {silence_s * 1000:.0f} ms "
                    f"(timeout {self._heartbeat_timeout_s * 1000:.0f} ms)",
                )
        flood = self.watch.flood_doubt(cfg.node_id, now_s)
        if flood is not None:
            return SensorHealth.EMERGENCY, flood
        senders = self.watch.senders_doubt(cfg.node_id, now_s)
        if senders is not None:
            return SensorHealth.TWO_SENDERS, senders
        if state.emergency is not None:
            emcy = state.emergency
            return (
                SensorHealth.EMERGENCY,
                f"emergency: error code {emcy.error_code:#06x}, error register "
                f"{emcy.error_register:#04x} (until the node sends error code 0x0000)",
            )
        if nmt_state is not None and nmt_state is not NmtState.OPERATIONAL:
            return SensorHealth.NOT_OPERATIONAL, f"heartbeat says {nmt_state.name.lower()}"
        if age_ms is None or value is None:
            return SensorHealth.NEVER_SEEN, "no position PDO received yet"
        if age_ms > self._stale_after_s * 1000.0:
            return (
                SensorHealth.STALE,
                f"last position PDO {age_ms:.0f} ms ago "
                f"(stale after {self._stale_after_s * 1000:.0f} ms)",
            )
        if not cfg.min_value <= value <= cfg.max_value:
            return (
                SensorHealth.IMPLAUSIBLE,
                f"value {value:.3f} {cfg.unit} outside {cfg.min_value}..{cfg.max_value}",
            )
        if state.jump is not None:
            return SensorHealth.IMPLAUSIBLE, state.jump
        return SensorHealth.OK, "ok"
