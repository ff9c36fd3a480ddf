"""The PLC side of the link (interfaces §4): new request or retransmission; no I/O.

The PLC numbers its requests 0..255, wrapping, and repeats a request with the same
sequence number when it missed the answer. A repeat must be answered again with what
was already answered and must never be acted on twice (a second feed moves the robot).

A request is a retransmission of a remembered one when all of these hold:

* same sequence, same command and same rod index — a different request under a reused
  number is a new request, acted on (an abort must never be swallowed);
* the remembered one was active (received, repeated or answered) within
  `retransmission_window_s` — the window runs from the last activity, so a PLC that
  keeps repeating during a 30 s feed is never taken for a new feed;
* it is among the last `history_requests` new requests — so after the sequence has
  wrapped (255 → 0) an old request with the same number is not matched.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING

from drivers.can.frames import Frame
from drivers.can.plc_frames import Outcome, PlcAnswer, PlcCommand, PlcRequest, encode_answer

if TYPE_CHECKING:
    from config.links import CanConfig
    from drivers.can.frames import CanLayout


class RequestKind(Enum):
    NEW = "new"
    RETRANSMISSION = "retransmission"


@dataclass(frozen=True, slots=True)
class RequestDecision:
    """What to do with a PLC request.

    NEW: act on it, then `record_answer` every answer sent.
    RETRANSMISSION: do not act; send `answers` again (empty while the first is still
    being worked on: its answers go out when they are known).
    `replaced` is the different request that last used this sequence number, if any
    within the window (worth a warning: the PLC reused a number).
    """

    kind: RequestKind
    request: PlcRequest
    answers: tuple[PlcAnswer, ...] = ()
    replaced: PlcRequest | None = None


@dataclass(slots=True)
class _Entry:
    request: PlcRequest
    active_s: float
    answers: list[PlcAnswer] = field(default_factory=list)


class PlcRequestTracker:
    def __init__(
        self,
        window_s: float,
        *,
        history_requests: int = 128,
    ) -> None:
        if window_s <= 0:
            raise ValueError("the retransmission window must be positive")
        if not 1 <= history_requests <= 255:
            raise ValueError("history_requests must be 1..255 (sequence numbers wrap at 256)")
        self._window_s = window_s
        self._history = history_requests
        # Keyed by sequence number, oldest new request first.
        self._entries: OrderedDict[int, _Entry] = OrderedDict()

    @classmethod
    def from_config(cls, can: CanConfig, *, history_requests: int = 128) -> PlcRequestTracker:
        return cls(can.retransmission_window_s, history_requests=history_requests)

    def _forget_expired(self, now_s: float) -> None:
        expired = [s for s, e in self._entries.items() if now_s - e.active_s > self._window_s]
        for sequence in expired:
            del self._entries[sequence]

    def decide(self, request: PlcRequest, now_s: float) -> RequestDecision:
        self._forget_expired(now_s)
        entry = self._entries.get(request.sequence)
        if entry is not None and _same_request(entry.request, request):
            entry.active_s = now_s
            return RequestDecision(RequestKind.RETRANSMISSION, request, tuple(entry.answers))
        replaced = None
        if entry is not None:
            replaced = entry.request
            del self._entries[request.sequence]
        self._entries[request.sequence] = _Entry(request, now_s)
        while len(self._entries) > self._history:
            self._entries.popitem(last=False)
        return RequestDecision(RequestKind.NEW, request, replaced=replaced)

    def record_answer(self, answer: PlcAnswer, now_s: float) -> None:
        """Remember an answer sent, so a retransmission gets it again."""
        entry = self._entries.get(answer.sequence)
        if entry is None or entry.request.command is not answer.command:
            # The request expired or was replaced: nothing a retransmission could match.
            return
        entry.answers.append(answer)
        entry.active_s = now_s

    def answers_for(self, sequence: int) -> tuple[PlcAnswer, ...]:
        entry = self._entries.get(sequence)
        return tuple(entry.answers) if entry is not None else ()


def _same_request(a: PlcRequest, b: PlcRequest) -> bool:
    return a.command is b.command and a.rod_index == b.rod_index


def answer(request: PlcRequest, outcome: Outcome) -> PlcAnswer:
    """The answer to `request` with `outcome` (same command and sequence)."""
    return PlcAnswer(request.command, request.sequence, outcome)


def answer_frame(request: PlcRequest, outcome: Outcome, layout: CanLayout | None = None) -> Frame:
    return encode_answer(answer(request, outcome), layout)


__all__ = [
    "PlcAnswer",
    "PlcCommand",
    "PlcRequest",
    "PlcRequestTracker",
    "RequestDecision",
    "RequestKind",
    "answer",
    "answer_frame",
]
