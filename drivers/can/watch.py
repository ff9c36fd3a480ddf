"""What a node's own traffic says about it, beyond what each frame says: no I/O, the
time is always the caller's (as in `encoders`).

**Two senders on one TPDO.** A second node sending on an encoder's COB-ID, between the
real frames, makes its reading alternate between two positions; each is believable, so
the jump check of `encoders` does not see it. Either of two signs is enough:

* *too fast*: more PDOs than one per `can.pdo_cycle_ms`, over any window, beyond
  `RATE_SLACK` (a node's own clock, jitter) and a backlog of `BURST_S` (a bus that
  recovered hands over at once what it held: that is no second sender), counted on the
  time each frame was received (its driver's timestamp), so that an event loop that
  stalled, however long, hands over its backlog with the times it came at. A token
  bucket: each PDO adds one; it drains `RATE_SLACK` per cycle; a PDO that finds it
  fuller than `BURST_S` of cycles is one too many. One sender at its configured rate
  never fills it while no frame is later than `BURST_S` less a cycle (at `RATE_SLACK`
  times that rate, `1 / RATE_SLACK` of it);
* *alternating*: `ALTERNATION_TRIP` or more of the last `ALTERNATION_WINDOW` PDOs that
  reverse the step before them, both steps larger than `[sensors.<name>] noise_counts`.
  One sender cannot: with noise of at most that many counts (peak to peak) a reading
  that moves one way never steps back by more, and a real axis reverses once a stroke.

Either makes the sensor `two_senders` (refused 0x81, the COB-ID named, event
`two-senders`) until its PDOs have been clean for `can.traffic_clear_ms`; the end is an
event too.

**EMCY.** An EMCY that says what the last one announced said (the same error code and
register, or a reset when none is active) is counted, not announced: one event per
change, carrying how many repeats came before it. More than `FLOOD_BURST` EMCYs of one
node at once, or more than `FLOOD_PER_S` a second over any longer time, is a flood: one
`emergency-flood` event, no event per frame while it lasts, and one more when the node
has stayed within those bounds for `can.traffic_clear_ms`, with the count (and an
`emergency` event if the flood hid a change). A flood with an error code among its
EMCYs keeps the sensor `emergency` until it is over, whatever its last EMCY said; a
flood of resets refuses nothing. Each repeated EMCY costs the CAN task a few
comparisons; an EMCY from a node that is not configured never gets here (`events`
classifies it as unrelated: a counter).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.can.canopen_frames import Emergency, TpdoPosition

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorConfig

RATE_SLACK = 1.25
BURST_S = 2.0
ALTERNATION_WINDOW = 16
ALTERNATION_TRIP = 4
FLOOD_BURST = 10
FLOOD_PER_S = 2.0

_WINDOW_MASK = (1 << ALTERNATION_WINDOW) - 1


@dataclass(frozen=True, slots=True)
class EmergencyReceived:
    """An EMCY of an encoder node that changes what was announced: a non-zero code
    raises, 0x0000 clears. `repeats`: the EMCYs counted, not announced, since the last."""

    sensor: SensorName
    emergency: Emergency
    repeats: int = 0


@dataclass(frozen=True, slots=True)
class EmergencyFlood:
    """A node's EMCYs became a flood (`active`), or the flood is over: `frames` EMCYs
    over `seconds`."""

    sensor: SensorName
    node_id: int
    active: bool
    frames: int
    seconds: float
    message: str


@dataclass(frozen=True, slots=True)
class SendersDoubted:
    """An encoder's TPDO looks like two senders (`active`), or has been clean again."""

    sensor: SensorName
    node_id: int
    cob_id: int
    active: bool
    message: str


@dataclass(slots=True)
class _Pdos:
    level: float = 0.0
    level_s: float | None = None
    # Since the bucket was last empty: the PDOs that filled it, for the message.
    run_frames: int = 0
    run_s: float = 0.0
    count: int | None = None
    step: int = 0
    reversals: int = 0  # one bit per PDO of the window: it reversed the step before
    bad_s: float | None = None  # the last PDO that was too fast or reversed too often
    why: str = ""
    announced: bool = False


@dataclass(slots=True)
class _Emergencies:
    announced: tuple[int, int] | None = None  # (code, register) announced active
    repeats: int = 0
    last: Emergency | None = None
    level: float = 0.0
    level_s: float | None = None
    run_frames: int = 0  # since the bucket was last empty
    run_error: Emergency | None = None  # the last error code among them
    over_s: float = 0.0  # the last EMCY beyond the flood bounds
    flood_s: float | None = None  # when the flood began; None: none
    flood_frames: int = 0
    flood_error: Emergency | None = None  # an error code among the flood's EMCYs


@dataclass
class TrafficWatch:
    """Per encoder node: its TPDO's senders and its EMCYs. `sensors` is the tracker's own
    table (a zeroing replaces an entry; the node stays), read for messages."""

    can: CanConfig
    sensors: Mapping[SensorName, SensorConfig]
    _pdos: dict[int, _Pdos] = field(init=False)
    _emcy: dict[int, _Emergencies] = field(init=False)
    _names: dict[int, SensorName] = field(init=False)

    def __post_init__(self) -> None:
        self._names = {cfg.node_id: name for name, cfg in self.sensors.items()}
        self._pdos = {node: _Pdos() for node in self._names}
        self._emcy = {node: _Emergencies() for node in self._names}
        cycle_s = self.can.pdo_cycle_ms / 1000.0
        self._cycle_s = cycle_s
        self._drain_per_s = RATE_SLACK / cycle_s
        self._capacity = BURST_S / cycle_s
        self._clear_s = self.can.traffic_clear_ms / 1000.0

    # --- TPDO ---------------------------------------------------------------------------

    def pdo(self, event: TpdoPosition, now_s: float) -> SendersDoubted | None:
        """One PDO of a configured node: a `SendersDoubted` when a doubt begins."""
        state = self._pdos.get(event.node_id)
        if state is None:
            return None
        # The rate runs on the driver's receive time when the frame has one: a stalled
        # event loop hands over its backlog at once, yet each frame keeps when it came (a
        # SocketCAN kernel timestamp; python-can's virtual and UDP buses stamp it too), so
        # a stall of any length is no second sender. Without one (0.0), the caller's time.
        arrived_s = event.timestamp_s if event.timestamp_s > 0.0 else now_s
        too_fast = self._fill(state, arrived_s)
        reversals = self._reverse(state, event.count, self.sensors[self._names[event.node_id]])
        # A PDO is bad when it is one too many, or reverses the step before once too often
        # (a clean PDO after an alternation is clean, whatever the window still holds).
        if not too_fast and (reversals < ALTERNATION_TRIP or not state.reversals & 1):
            return None
        state.bad_s = now_s
        if state.announced:
            return None
        state.announced = True
        state.why = self._why(event, state, too_fast, reversals)
        return SendersDoubted(
            self._names[event.node_id], event.node_id, self._cob_id(event.node_id), True, state.why
        )

    def _fill(self, state: _Pdos, now_s: float) -> bool:
        if state.level_s is not None:
            # A replay's clock may step back: no time passed then.
            drained = state.level - max(0.0, now_s - state.level_s) * self._drain_per_s
            state.level = max(0.0, drained)
        if state.level == 0.0:
            state.run_frames, state.run_s = 0, now_s
        state.level += 1.0
        state.level_s = now_s
        state.run_frames += 1
        if state.level <= self._capacity:
            return False
        state.level = self._capacity
        return True

    @staticmethod
    def _reverse(state: _Pdos, count: int, cfg: SensorConfig) -> int:
        previous, state.count = state.count, count
        if previous is None:
            return 0
        step, before = count - previous, state.step
        state.step = step
        noise = cfg.noise_counts
        reversed_ = step * before < 0 and abs(step) > noise and abs(before) > noise
        state.reversals = ((state.reversals << 1) | reversed_) & _WINDOW_MASK
        return state.reversals.bit_count()

    def _why(self, event: TpdoPosition, state: _Pdos, too_fast: bool, reversals: int) -> str:
        cob_id = self._cob_id(event.node_id)
        name = self._names[event.node_id]
        cfg = self.sensors[name]
        if too_fast:
            seconds = max((state.level_s or 0.0) - state.run_s, self._cycle_s)
            rate = state.run_frames / seconds * self._cycle_s
            sign = (
                f"{state.run_frames} PDOs in {seconds:.2f} s, {rate:.1f} times one per "
                f"{self.can.pdo_cycle_ms:g} ms (can.pdo_cycle_ms): a second node on this id, "
                "or an event timer faster than configured"
            )
        else:
            before = cfg.coefficient * (event.count - state.step - cfg.zero_count) + cfg.zero_value
            after = cfg.coefficient * (event.count - cfg.zero_count) + cfg.zero_value
            sign = (
                f"its readings alternate between {before:.3f} and {after:.3f} {cfg.unit} "
                f"({reversals} reversals in its last {ALTERNATION_WINDOW} PDOs, more than "
                f"noise_counts {cfg.noise_counts} apart)"
            )
        return (
            f"two senders on TPDO {cob_id:#05x}? {sign}; not believed until its PDOs are "
            f"clean for {self._clear_s:g} s"
        )

    def _cob_id(self, node_id: int) -> int:
        return self.can.tpdo1_base + node_id

    def senders_doubt(self, node_id: int, now_s: float) -> str | None:
        """Why the node's PDOs are not believed now (two senders), or None."""
        state = self._pdos.get(node_id)
        if state is None or state.bad_s is None or now_s - state.bad_s >= self._clear_s:
            return None
        return state.why

    # --- EMCY ---------------------------------------------------------------------------

    def emergency(self, event: Emergency, now_s: float) -> list[EmergencyReceived | EmergencyFlood]:
        """One EMCY of a configured node: what to announce (mostly nothing)."""
        state = self._emcy.get(event.node_id)
        if state is None:
            return []
        state.last = event
        over = self._flooding(state, event, now_s)
        if state.flood_s is not None:
            state.flood_frames += 1
            if not event.is_reset:
                state.flood_error = event
            return []
        if over:
            state.flood_s, state.flood_frames = now_s, state.run_frames
            state.flood_error = state.run_error
            name = self._names[event.node_id]
            return [
                EmergencyFlood(
                    name,
                    event.node_id,
                    True,
                    state.flood_frames,
                    0.0,
                    f"EMCY flood from node {event.node_id:#04x}: more than {FLOOD_BURST} at "
                    f"once or {FLOOD_PER_S:g} per s; counted, not announced one by one",
                )
            ]
        key = None if event.is_reset else (event.error_code, event.error_register)
        if key == state.announced:
            state.repeats += 1
            return []
        received = EmergencyReceived(self._names[event.node_id], event, state.repeats)
        state.announced, state.repeats = key, 0
        return [received]

    @staticmethod
    def _flooding(state: _Emergencies, event: Emergency, now_s: float) -> bool:
        if state.level_s is not None:
            drained = state.level - max(0.0, now_s - state.level_s) * FLOOD_PER_S
            state.level = max(0.0, drained)
        if state.level == 0.0:
            state.run_frames, state.run_error = 0, None
        state.level += 1.0
        state.level_s = now_s
        state.run_frames += 1
        if not event.is_reset:
            state.run_error = event
        if state.level <= FLOOD_BURST:
            return False
        state.level = FLOOD_BURST
        state.over_s = now_s
        return True

    def rebooted(self, node_id: int) -> None:
        """A boot-up: the node has no active error until it says so again."""
        state = self._emcy.get(node_id)
        if state is not None:
            state.announced, state.repeats = None, 0

    def flood_doubt(self, node_id: int, now_s: float) -> str | None:
        """Why the node is refused for a flood with an error in it, or None."""
        state = self._emcy.get(node_id)
        if state is None or state.flood_s is None or state.flood_error is None:
            return None
        if now_s - state.over_s >= self._clear_s:
            return None
        error = state.flood_error
        return (
            f"EMCY flood: {state.flood_frames} EMCYs since the flood began, error code "
            f"{error.error_code:#06x} (error register {error.error_register:#04x}) among "
            f"them; refused until the flood is over (at most {FLOOD_BURST} at once and "
            f"{FLOOD_PER_S:g} per s, for {self._clear_s:g} s)"
        )

    # --- time passes --------------------------------------------------------------------

    def poll(self, now_s: float) -> list[SendersDoubted | EmergencyFlood | EmergencyReceived]:
        """The ends: PDOs clean again, floods over (and what a flood hid)."""
        out: list[SendersDoubted | EmergencyFlood | EmergencyReceived] = []
        for node_id, pdos in self._pdos.items():
            if pdos.announced and self.senders_doubt(node_id, now_s) is None:
                pdos.announced = False
                out.append(
                    SendersDoubted(
                        self._names[node_id],
                        node_id,
                        self._cob_id(node_id),
                        False,
                        f"TPDO {self._cob_id(node_id):#05x} clean for {self._clear_s:g} s: "
                        "believed again",
                    )
                )
        for node_id, emcy in self._emcy.items():
            if emcy.flood_s is None or now_s - emcy.over_s < self._clear_s:
                continue
            frames, seconds = emcy.flood_frames, max(0.0, emcy.over_s - emcy.flood_s)
            emcy.flood_s, emcy.flood_error = None, None
            name = self._names[node_id]
            out.append(
                EmergencyFlood(
                    name,
                    node_id,
                    False,
                    frames,
                    seconds,
                    f"EMCY flood from node {node_id:#04x} over: {frames} EMCYs in {seconds:.1f} s",
                )
            )
            last = emcy.last
            key = None if last is None or last.is_reset else (last.error_code, last.error_register)
            if last is not None and key != emcy.announced:
                out.append(EmergencyReceived(name, last, emcy.repeats))
                emcy.announced, emcy.repeats = key, 0
        return out
