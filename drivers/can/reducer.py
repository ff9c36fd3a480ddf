"""`CanReducer`: the CAN side of the gateway as one pure state machine.

Frame and time in; sensor state, PLC requests and actions out. It owns the
classification of frames (`events.classify`), the encoder tracker, the PLC request
tracker and the bus state, and it is the only thing that turns frames into meaning:
the live gateway (`gateway.service.root`) drives it with its clock and sends what it says;
`rodfeed replay` drives it with a log's timestamps and judges what it says. So a log
is judged exactly as the rig would have judged it, by construction.

    outputs = reducer.start(now_s)          # NMT start of every node
    outputs = reducer.step(frame, now_s)    # one received frame
    outputs = reducer.tick(now_s)           # time passes (restart silent nodes, when due)
    frame = reducer.answer(request, outcome, now_s)   # an answer to send, remembered
    snapshot = reducer.snapshot(now_s)      # the three sensors, judged

Outputs are data (`Output`): `Send` a frame (NMT starts), `Serve` a new feed or unload,
`Abort`, `Repeat` the answers of a retransmission, `BusChanged`, `EmergencyReceived`
(an encoder's EMCY that changes what was announced; repeats are counted),
`EmergencyFlood` and `SendersDoubted` (what a node's own traffic says, `watch`). Nothing
here does I/O or reads a clock; time is always the caller's.

With device management (interfaces §9, `device_management=True`: the live gateway with
a CANopen master) a node that boots, or that the gateway starts up with, or that is
first heard of after it answered nothing, is not started at once: the output is
`Identify`, the caller runs the SDO transfers off the feed path and hands the report to
`identified`, which judges it (`DeviceJudged`) and then outputs the NMT start, or none
for a node that is not used or was never heard on the bus (`devices.DeviceBook`). A
node that stays pre-operational after its start has its errors read again
(`CheckErrors`, the report to `errors_checked`; `DeviceErrorsRead` when they changed).
SDO responses come out as `ForMaster` (the caller's CANopen master must see them).
`rodfeed replay` has no SDO: without device management every node is started as before.

    outputs = reducer.identified(report, now_s)       # a node's identification is done
    outputs = reducer.errors_checked(report, now_s)   # its errors read again
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from config.base import SENSOR_NAMES, SensorName
from config.links import CanConfig
from config.schema import SensorsConfig
from drivers.can.canopen_frames import (
    Emergency,
    Heartbeat,
    NmtCommand,
    NmtState,
    SdoRequest,
    SdoResponse,
    TpdoPosition,
    encode_nmt_start,
)
from drivers.can.devices import (
    CheckErrors,
    DeviceBook,
    DeviceErrors,
    DeviceReport,
    ErrorsReport,
    Identify,
    Verdict,
    VerdictKind,
)
from drivers.can.encoders import EncoderTracker, NmtStart, SensorHealth, SensorSnapshot
from drivers.can.error_frames import BusErrorInfo, BusState
from drivers.can.events import Unrelated, classify
from drivers.can.frames import CanLayout, Frame, Malformed
from drivers.can.plc import PlcRequestTracker, RequestKind, answer, answer_frame
from drivers.can.plc_frames import Outcome, PlcAnswer, PlcCommand, PlcRequest
from drivers.can.watch import EmergencyFlood, EmergencyReceived, SendersDoubted


@dataclass(frozen=True, slots=True)
class Send:
    """Send this frame (an NMT start), for `why`."""

    frame: Frame
    why: str


@dataclass(frozen=True, slots=True)
class Serve:
    """A new feed or unload request to serve."""

    request: PlcRequest


@dataclass(frozen=True, slots=True)
class Abort:
    request: PlcRequest


@dataclass(frozen=True, slots=True)
class Repeat:
    """A retransmission: send `answers` again (none yet while the first is worked on)."""

    request: PlcRequest
    answers: tuple[PlcAnswer, ...]


@dataclass(frozen=True, slots=True)
class BusChanged:
    state: BusState
    detail: str


@dataclass(frozen=True, slots=True)
class ForMaster:
    """A frame the CANopen master must see (an SDO response to its request)."""

    frame: Frame


@dataclass(frozen=True, slots=True)
class DeviceJudged:
    """A node's identification is done: what was found and what it means."""

    sensor: SensorName
    report: DeviceReport
    verdict: Verdict


@dataclass(frozen=True, slots=True)
class DeviceErrorsRead:
    """A node that stays pre-operational after its start had its errors read again, and
    they changed."""

    sensor: SensorName
    node_id: int
    errors: DeviceErrors


Output = (
    Send
    | Serve
    | Abort
    | Repeat
    | BusChanged
    | EmergencyReceived
    | EmergencyFlood
    | SendersDoubted
    | Identify
    | CheckErrors
    | ForMaster
    | DeviceJudged
    | DeviceErrorsRead
)

# The kinds of frames counted (for diagnostics and metrics), by event type.
_KIND = {
    TpdoPosition: "pdo",
    Heartbeat: "heartbeat",
    PlcRequest: "plc_request",
    PlcAnswer: "plc_answer",
    NmtCommand: "nmt",
    BusErrorInfo: "error",
    Emergency: "emcy",
    SdoRequest: "sdo",
    SdoResponse: "sdo",
    Malformed: "malformed",
    Unrelated: "unrelated",
}
MALFORMED_REASONS_KEPT = 20


class CanReducer:
    def __init__(
        self,
        can: CanConfig,
        sensors: SensorsConfig,
        *,
        nmt_poll_period_s: float = 0.5,
        device_management: bool = False,
        identify_retry_s: float = 5.0,
    ) -> None:
        self.layout = CanLayout.from_config(can, sensors)
        self.tracker = EncoderTracker(can, sensors)
        self.watch = self.tracker.watch
        self.devices: DeviceBook | None = None
        if device_management:
            expected = {
                getattr(sensors, name).node_id: getattr(sensors, name).serial_number
                for name in SENSOR_NAMES
            }
            self.devices = DeviceBook(expected, identify_retry_s)
        self.requests = PlcRequestTracker.from_config(can)
        self.bus_state = BusState.ACTIVE
        self.frames = Counter[str]()
        self.malformed_reasons: list[str] = []
        self._poll_period_s = nmt_poll_period_s
        self._next_poll_s: float | None = None

    @property
    def malformed(self) -> int:
        return self.frames["malformed"]

    def snapshot(self, now_s: float) -> SensorSnapshot:
        return self.tracker.snapshot(now_s)

    def _start(self, node_id: int, why: str, now_s: float) -> Send:
        """The one place an NMT start is made: to one configured node, never node 0."""
        if self.devices is not None:
            self.devices.started(node_id, now_s)
        return Send(encode_nmt_start(node_id, self.layout), why)

    def _starts(self, actions: tuple[NmtStart, ...], now_s: float) -> list[Output]:
        if self.devices is None:
            return [self._start(a.node_id, a.reason, now_s) for a in actions]
        out: list[Output] = []
        for action in actions:
            node_id = action.node_id
            if action.reason == "boot-up":
                out.append(self._ask(node_id, "boot-up", now_s))
            elif self.devices.may_start(node_id):
                if self.tracker.heartbeat_state(node_id) is NmtState.PRE_OPERATIONAL:
                    # Still pre-operational a while after its start: why, says the node.
                    check = self.devices.check_due(node_id, now_s)
                    if check is not None:
                        out.append(check)
                out.append(self._start(node_id, action.reason, now_s))
            elif action.reason != "no PDO":
                # Heard of (a heartbeat) and not startable: identified, if it gave no
                # identity. A silent node ("no PDO") is not asked: it may not be there.
                again = self._heard(node_id, now_s)
                if again is not None:
                    out.append(again)
        return out

    def _note(self, node_id: int) -> None:
        """What the sensor's health says besides (while it is not OK): a node not on the
        bus yet, or the error register that keeps it from starting."""
        assert self.devices is not None
        verdict = self.devices.verdict(node_id)
        errors = self.devices.errors(node_id)
        note = ""
        if verdict is not None and verdict.kind is VerdictKind.ABSENT:
            if not self.devices.heard(node_id):
                note = verdict.message
        elif errors is not None and errors.active:
            note = errors.describe(node_id)
        self.tracker.set_device_note(node_id, note)

    def _ask(self, node_id: int, reason: str, now_s: float) -> Identify:
        assert self.devices is not None
        identify = self.devices.ask(node_id, reason, now_s)
        expected = self.devices.expected[node_id]
        # With a serial to check, a node is not believed until it is identified (it may
        # already be operational, from before the gateway started).
        self.tracker.set_device(
            node_id,
            identity=self.devices.identity(node_id),
            health=None if expected is None else SensorHealth.NOT_IDENTIFIED,
            detail=f"not identified yet: serial {expected} expected",
        )
        return identify

    def _heard(self, node_id: int, now_s: float) -> Identify | None:
        """A node that answered nothing is heard of again: identify it (first seen)."""
        assert self.devices is not None
        if not self.devices.wants(node_id, now_s):
            return None
        return self._ask(node_id, "first seen", now_s)

    def start(self, now_s: float) -> list[Output]:
        """Start every node: nodes already pre-operational when we came up say nothing.
        With device management: identify every node first."""
        self._next_poll_s = now_s + self._poll_period_s
        actions = self.tracker.initial_actions(now_s)
        if self.devices is None:
            return self._starts(actions, now_s)
        return [self._ask(a.node_id, "gateway start-up", now_s) for a in actions]

    def identified(self, report: DeviceReport, now_s: float) -> list[Output]:
        """The master's report on a node: judged, then the NMT start if it is used."""
        if self.devices is None:
            return []
        verdict = self.devices.settle(report)
        sensor = self.tracker.sensor_of(report.node_id)
        if verdict is None or sensor is None:
            return []  # an older request's report: a newer one is running
        health, detail = None, verdict.message
        expected = self.devices.expected[report.node_id]
        if verdict.kind is VerdictKind.WRONG_DEVICE:
            health = SensorHealth.WRONG_DEVICE
        elif verdict.kind is VerdictKind.NOT_IDENTIFIED:
            health = SensorHealth.NOT_IDENTIFIED
        elif verdict.kind is VerdictKind.ABSENT and expected is not None:
            # Why it is absent is the note; not believed until identified, as at start-up.
            health, detail = (
                SensorHealth.NOT_IDENTIFIED,
                f"not identified: serial {expected} expected",
            )
        self.tracker.set_device(
            report.node_id, identity=report.identity, health=health, detail=detail
        )
        self._note(report.node_id)
        out: list[Output] = [DeviceJudged(sensor, report, verdict)]
        if self.devices.may_start(report.node_id):
            self.tracker.note_start(report.node_id, now_s)
            out.append(self._start(report.node_id, "identified", now_s))
        return out

    def errors_checked(self, report: ErrorsReport, now_s: float) -> list[Output]:
        """The errors of a node that stays pre-operational, read again: said in its
        health (whatever they are: a clear register says it is not that), and an output
        when the register changed to or from an error."""
        if self.devices is None:
            return []
        change = self.devices.note_errors(report)
        sensor = self.tracker.sensor_of(report.node_id)
        if change is None or sensor is None:
            return []
        before, errors = change
        self.tracker.set_device_note(report.node_id, errors.describe(report.node_id))
        was = None if before is None else before.error_register
        if errors.error_register == was or not (errors.active or was):
            return []
        return [DeviceErrorsRead(sensor, report.node_id, errors)]

    def _heard_emergency(self, event: Emergency) -> None:
        """An EMCY: the node is on the bus, and its error register is as the EMCY says."""
        if self.devices is None or self.tracker.sensor_of(event.node_id) is None:
            return
        heard, known = self.devices.heard(event.node_id), self.devices.errors(event.node_id)
        self.devices.hear(event.node_id)
        if self.devices.note_register(event.node_id, event.error_register) != known or not heard:
            self._note(event.node_id)

    def tick(self, now_s: float) -> list[Output]:
        """Time passes: start again nodes that send no PDOs, once per poll period."""
        if self._next_poll_s is None:
            self._next_poll_s = now_s + self._poll_period_s
            return []
        if now_s < self._next_poll_s:
            return []
        self._next_poll_s = now_s + self._poll_period_s
        out = self._starts(self.tracker.poll(now_s), now_s)
        out += self.watch.poll(now_s)
        return out

    def step(self, frame: Frame, now_s: float) -> list[Output]:
        """One frame received at `now_s`: what it changes, what to do about it."""
        # Most frames are PDOs that ask for nothing: no list is built for them.
        out = self.tick(now_s) if self._next_poll_s is None or now_s >= self._next_poll_s else []
        event = classify(frame, self.layout)
        self.frames[_KIND[type(event)]] += 1
        if isinstance(event, TpdoPosition | Heartbeat):
            if self.devices is not None:
                self.devices.hear(event.node_id)
            if type(event) is TpdoPosition:
                doubted = self.watch.pdo(event, now_s)
                if doubted is not None:
                    out.append(doubted)
            starts = self.tracker.observe(event, now_s)
            if starts:
                out += self._starts(starts, now_s)
            elif self.devices is not None and not (
                isinstance(event, Heartbeat) and event.state is NmtState.BOOT_UP
            ):
                first = self._heard(event.node_id, now_s)
                if first is not None:
                    out.append(first)
        elif isinstance(event, SdoResponse):
            if self.devices is not None:
                self.devices.hear(event.node_id)
                out.append(ForMaster(frame))
        elif isinstance(event, Emergency):
            # A repeat costs a few comparisons and says nothing (watch, _heard_emergency).
            self._heard_emergency(event)
            self.tracker.observe(event, now_s)
            out += self.watch.emergency(event, now_s)
        elif isinstance(event, PlcRequest):
            out.append(self._request(event, now_s))
        elif isinstance(event, BusErrorInfo):
            state = event.state
            if state is not None and state is not self.bus_state:
                self.bus_state = state
                out.append(BusChanged(state, event.describe()))
        elif isinstance(event, Malformed) and len(self.malformed_reasons) < MALFORMED_REASONS_KEPT:
            self.malformed_reasons.append(event.reason)
        return out

    def _request(self, request: PlcRequest, now_s: float) -> Output:
        decision = self.requests.decide(request, now_s)
        if decision.kind is RequestKind.RETRANSMISSION:
            return Repeat(request, decision.answers)
        if request.command is PlcCommand.ABORT:
            return Abort(request)
        return Serve(request)

    def answer(self, request: PlcRequest, outcome: Outcome, now_s: float) -> Frame:
        """The answer frame to send for `request`, remembered for its retransmissions."""
        self.requests.record_answer(answer(request, outcome), now_s)
        return answer_frame(request, outcome, self.layout)
