"""`CanReducer`: the CAN side of the gateway as one pure state machine.

Frame and time in; sensor state, PLC requests and actions out. It owns the
classification of frames (`frames.classify`), the encoder tracker, the PLC request
tracker and the bus state, and it is the only thing that turns frames into meaning:
the live gateway (`gateway.service`) drives it with its clock and sends what it says;
`rodfeed replay` drives it with a log's timestamps and judges what it says. So a log
is judged exactly as the rig would have judged it, by construction.

    outputs = reducer.start(now_s)          # NMT start of every node
    outputs = reducer.step(frame, now_s)    # one received frame
    outputs = reducer.tick(now_s)           # time passes (restart silent nodes, when due)
    frame = reducer.answer(request, outcome, now_s)   # an answer to send, remembered
    snapshot = reducer.snapshot(now_s)      # the three sensors, judged

Outputs are data (`Output`): `Send` a frame (NMT starts), `Serve` a new feed or unload,
`Abort`, `Repeat` the answers of a retransmission, `BusChanged`. Nothing here does
I/O or reads a clock; time is always the caller's.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from config.schema import CanConfig, SensorsConfig
from drivers.can.encoders import EncoderTracker, NmtStart, SensorSnapshot
from drivers.can.frames import (
    BusErrorInfo,
    BusState,
    CanLayout,
    Frame,
    Heartbeat,
    Malformed,
    NmtCommand,
    Outcome,
    PlcAnswer,
    PlcCommand,
    PlcRequest,
    TpdoPosition,
    Unrelated,
    classify,
    encode_nmt_start,
)
from drivers.can.plc import PlcRequestTracker, RequestKind, answer, answer_frame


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


Output = Send | Serve | Abort | Repeat | BusChanged

# The kinds of frames counted (for diagnostics and metrics), by event type.
_KIND = {
    TpdoPosition: "pdo",
    Heartbeat: "heartbeat",
    PlcRequest: "plc_request",
    PlcAnswer: "plc_answer",
    NmtCommand: "nmt",
    BusErrorInfo: "error",
    Malformed: "malformed",
    Unrelated: "unrelated",
}
MALFORMED_REASONS_KEPT = 20


class CanReducer:
    def __init__(
        self, can: CanConfig, sensors: SensorsConfig, *, nmt_poll_period_s: float = 0.5
    ) -> None:
        self.layout = CanLayout.from_config(can, sensors)
        self.tracker = EncoderTracker(can, sensors)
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

    def _starts(self, actions: tuple[NmtStart, ...]) -> list[Output]:
        return [Send(encode_nmt_start(a.node_id, self.layout), a.reason) for a in actions]

    def start(self, now_s: float) -> list[Output]:
        """Start every node: nodes already pre-operational when we came up say nothing."""
        self._next_poll_s = now_s + self._poll_period_s
        return self._starts(self.tracker.initial_actions(now_s))

    def tick(self, now_s: float) -> list[Output]:
        """Time passes: start again nodes that send no PDOs, once per poll period."""
        if self._next_poll_s is None:
            self._next_poll_s = now_s + self._poll_period_s
            return []
        if now_s < self._next_poll_s:
            return []
        self._next_poll_s = now_s + self._poll_period_s
        return self._starts(self.tracker.poll(now_s))

    def step(self, frame: Frame, now_s: float) -> list[Output]:
        """One frame received at `now_s`: what it changes, what to do about it."""
        # Most frames are PDOs that ask for nothing: no list is built for them.
        out = self.tick(now_s) if self._next_poll_s is None or now_s >= self._next_poll_s else []
        event = classify(frame, self.layout)
        self.frames[_KIND[type(event)]] += 1
        if isinstance(event, TpdoPosition | Heartbeat):
            starts = self.tracker.observe(event, now_s)
            if starts:
                out += self._starts(starts)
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
