"""The feed cycle: one request at a time, from the PLC's request to its last answer.

    request → decide (0x81/0x82/0x84/0x85) → interlocks (0x83) → limits (0x84)
            → write the target → 0x00 sent → acknowledged → 0x01 accepted
            → arrived, confirmed by the telegram → 0x02 placed

Any step can end in a refusal (0x83 robot not ready, 0x84 no compensation or a target
beyond the limits, 0x86 no acknowledgement or arrival in time, 0x87 aborted).

Requests wait in a bounded queue behind the one in progress (`max_queued_requests`);
beyond it a request is refused at once (0x88 busy). Abort (interfaces §14) is final: it
ends the request in progress and every request queued behind it, each answered 0x87,
and no target is written afterwards for a request that arrived before it. That is an
`AbortLatch`: every request carries the latch's generation from when it arrived; an
abort advances the generation, and a request of an older generation is refused 0x87 at
each step, the last check right before the mailbox write.

A stuck handshake ends (§14): a target the robot never acknowledged keeps the mailbox
refusing new targets only until the robot's telegram has shown it idle for an
acknowledgement timeout, or until an abort; then the sequence is abandoned.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np

from compensation.limits import TargetLimits, violation
from drivers.can.plc_frames import Outcome, PlcCommand
from drivers.efort import (
    ArrivalTimeout,
    HandshakeTimeout,
    RobotError,
    RobotLinkError,
    RobotNotReady,
    RobotProgramError,
    TargetUnacknowledged,
    UnsafeTarget,
)
from drivers.efort.mailbox import MailboxClient
from drivers.efort.registers import Command as MailboxCommand
from drivers.efort.status_client import StatusClient
from drivers.efort.telegram import Pose
from drivers.mqtt.commands import Command
from gateway.service.feed import Decision
from gateway.shared.poses import pose_json

log = logging.getLogger("rodfeed.gateway")

_T = TypeVar("_T")


@dataclass(frozen=True)
class FeedRequest:
    command: PlcCommand
    rod: int
    received_s: float
    plc_sequence: int | None = None  # None: a command of a face (MQTT, Sparkplug, OPC UA)
    reply_to: Command | None = None  # the command to answer, if any
    generation: int = 0  # the abort latch's generation when it arrived

    @property
    def source(self) -> str:
        if self.plc_sequence is not None:
            return "plc"
        return "mqtt" if self.reply_to is None else self.reply_to.source

    def fields(self) -> dict[str, Any]:
        return {
            "command": self.command.name.lower(),
            "sequence": self.plc_sequence,
            "rod": self.rod,
            "source": self.source,
        }


@dataclass
class FeedRecord:
    """What happened to one request: for state, events, tests and the demo."""

    request: FeedRequest
    outcome: Outcome | None = None
    message: str = ""
    decision: Decision | None = None
    target: Pose | None = None
    arrived: Pose | None = None
    write_started_s: float | None = None  # the mailbox write began: the target may be out
    written_s: float | None = None
    finished_s: float | None = None

    def name_of(self, outcome: Outcome) -> str:
        """`outcome`'s name in events, `state` and metrics: the decision's own when it
        refused with that code (an EMCY's 0x81: `sensor_emergency`), else the outcome's."""
        decision = self.decision
        if decision is not None and decision.reason == outcome and decision.reason_name:
            return decision.reason_name
        return outcome.name.lower()

    @property
    def outcome_name(self) -> str | None:
        return None if self.outcome is None else self.name_of(self.outcome)


class AbortLatch:
    """Generations of requests: an abort ends every one that arrived before it."""

    def __init__(self) -> None:
        self.generation = 0
        self._event = asyncio.Event()

    def abort(self) -> None:
        self.generation += 1
        self._event.set()
        self._event = asyncio.Event()

    def aborted(self, generation: int) -> bool:
        return generation < self.generation

    async def wait(self, generation: int) -> None:
        while not self.aborted(generation):
            await self._event.wait()


class _AbortedError(Exception):
    pass


class Reporter(Protocol):
    """What the cycle tells the world; the gateway implements it."""

    async def answer(self, record: FeedRecord, outcome: Outcome, message: str = "") -> None:
        """Send `outcome` to whoever asked (the PLC); remember it on the record."""
        ...

    def event(self, kind: str, **fields: Any) -> None: ...

    def state_changed(self) -> None: ...

    def target_chosen(self, record: FeedRecord, decision: Decision) -> None: ...

    async def finished(self, record: FeedRecord) -> None:
        """The cycle is over: answer an MQTT request with the record."""
        ...


def _pose_of(values: np.ndarray) -> Pose:
    return Pose(*(float(v) for v in values))


class FeedCycle:
    def __init__(
        self,
        *,
        decide: Callable[[], Decision],
        mailbox: MailboxClient,
        status: StatusClient,
        limits: TargetLimits,
        reporter: Reporter,
        max_queued: int,
        acknowledge_timeout_s: float,
        clock: Callable[[], float] = time.monotonic,
        on_written: Callable[[float], None] = lambda latency_s: None,
    ) -> None:
        self._decide = decide
        self._mailbox = mailbox
        self._status = status
        self._limits = limits
        self._report = reporter
        self._clock = clock
        self._on_written = on_written  # request-to-write seconds of each target written
        self._ack_timeout_s = acknowledge_timeout_s
        self._queue: deque[FeedRequest] = deque()
        self._max_queued = max_queued
        self._ready = asyncio.Event()
        self.latch = AbortLatch()
        self.current: FeedRecord | None = None
        self.history: deque[FeedRecord] = deque(maxlen=1000)
        self.latencies_s: deque[float] = deque(maxlen=100_000)
        # When each abort was taken (the cycle's clock): for the invariants of §14.
        self.aborted_s: deque[float] = deque(maxlen=1000)
        self._stuck_since_s: float | None = None

    @property
    def idle(self) -> bool:
        """No request in progress and none waiting."""
        return self.current is None and not self._queue

    # -- requests in -------------------------------------------------------------------

    def submit(
        self,
        command: PlcCommand,
        rod: int,
        *,
        received_s: float,
        plc_sequence: int | None = None,
        reply_to: Command | None = None,
    ) -> FeedRequest | None:
        """Queue a feed or unload; None when the queue is full (the caller refuses busy)."""
        if len(self._queue) >= self._max_queued:
            return None
        request = FeedRequest(
            command, rod, received_s, plc_sequence, reply_to, self.latch.generation
        )
        self._queue.append(request)
        self._ready.set()
        return request

    async def abort(self, source: str) -> int:
        """End the request in progress and every queued one (0x87); returns how many."""
        self.latch.abort()
        self.aborted_s.append(self._clock())
        ended = 0
        while self._queue:
            request = self._queue.popleft()
            record = FeedRecord(request)
            await self._refuse(record, Outcome.ABORTED, f"aborted ({source}) before it started")
            await self._finish(record)
            ended += 1
        if self.current is not None:
            ended += 1
        pending = self._mailbox.pending_sequence
        if pending is not None and self.current is None:
            self._abandon(pending, f"abort ({source})")
        return ended

    # -- the task ----------------------------------------------------------------------

    async def run(self) -> None:
        """The feed-cycle task: requests one after another, until cancelled."""
        while True:
            while not self._queue:
                self._ready.clear()
                await self._ready.wait()
            request = self._queue.popleft()
            await self.cycle(request)

    async def cycle(self, request: FeedRequest) -> FeedRecord:
        record = FeedRecord(request)
        self.current = record
        self._report.event("requested", **request.fields())
        self._report.state_changed()
        try:
            await self._cycle(record)
        except _AbortedError:
            self._note_possibly_written(record)
            await self._refuse(record, Outcome.ABORTED, "aborted while waiting for the robot")
        except Exception as exc:
            # A bug of ours must end this request, not the service: the PLC gets a
            # refusal, the log gets the traceback, the next request is served.
            log.exception("feed cycle failed")
            outcome = Outcome.ROBOT_TIMEOUT if record.written_s else Outcome.NO_COMPENSATION
            await self._refuse(record, outcome, f"internal error: {exc!r}")
        finally:
            self.current = None
            await self._finish(record)
        return record

    async def _finish(self, record: FeedRecord) -> None:
        record.finished_s = self._clock()
        self.history.append(record)
        if self._mailbox.pending_sequence is not None and self._stuck_since_s is None:
            self._stuck_since_s = self._clock()
        self._report.state_changed()
        await self._report.finished(record)

    async def _refuse(self, record: FeedRecord, outcome: Outcome, message: str) -> None:
        await self._report.answer(record, outcome, message)
        self._report.event(
            "refused",
            reason=int(outcome),
            reason_name=record.name_of(outcome),
            message=message,
            **record.request.fields(),
        )

    def _note_possibly_written(self, record: FeedRecord) -> bool:
        """After a write that did not return: register 14 may have gone out (the mailbox
        holds the sequence as pending; none was pending when the write began), and the
        robot may act on the target. Recorded as written then."""
        out = record.write_started_s is not None and self._mailbox.pending_sequence is not None
        if out and record.written_s is None:
            record.written_s = self._clock()
        return out

    def _check_abort(self, record: FeedRecord) -> None:
        if self.latch.aborted(record.request.generation):
            raise _AbortedError

    async def _abortable(self, record: FeedRecord, awaitable: Awaitable[_T]) -> _T:
        """Await `awaitable` unless an abort of this request's generation comes first."""
        task = asyncio.ensure_future(awaitable)
        aborted = asyncio.ensure_future(self.latch.wait(record.request.generation))
        try:
            done, _ = await asyncio.wait({task, aborted}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            aborted.cancel()
        if task in done:
            return task.result()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, RobotError):
            await task
        raise _AbortedError

    # Longer than a screen: the safety checks of one feed in the order they must happen (decide,
    # interlocks, limits, abort latch, then each handshake step); cut apart, that order
    # would be spread over functions that each look harmless alone.
    async def _cycle(self, record: FeedRecord) -> None:
        self._check_abort(record)
        decision = self._decide()
        record.decision = decision
        if decision.refused:
            assert decision.reason is not None
            await self._refuse(record, Outcome(decision.reason), decision.message)
            return
        assert decision.theoretical is not None
        assert decision.target is not None
        not_ready = self.robot_ready_reason()
        if not_ready is not None:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, not_ready)
            return
        if not await self._handshake_clear():
            pending = self._mailbox.pending_sequence
            await self._refuse(
                record,
                Outcome.ROBOT_NOT_READY,
                f"target sequence {pending} was never acknowledged and the robot has not "
                "been seen idle since; no new target until it is (or an abort)",
            )
            return
        # The one target check, once more right before the write (decide made it too).
        problem = violation(decision.theoretical, decision.target, self._limits)
        if problem is not None:
            await self._refuse(record, Outcome.NO_COMPENSATION, problem)
            return
        target = _pose_of(decision.target)
        record.target = target
        command = (
            MailboxCommand.FEED
            if record.request.command is PlcCommand.FEED
            else MailboxCommand.UNLOAD
        )
        self._report.target_chosen(record, decision)
        self._check_abort(record)
        record.write_started_s = self._clock()
        try:
            sequence = await self._abortable(record, self._mailbox.write_target(target, command))
        except (RobotNotReady, TargetUnacknowledged) as exc:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, str(exc))
            return
        except UnsafeTarget as exc:
            await self._refuse(record, Outcome.NO_COMPENSATION, str(exc))
            return
        except RobotError as exc:
            written = self._note_possibly_written(record)
            outcome = Outcome.ROBOT_TIMEOUT if written else Outcome.ROBOT_NOT_READY
            await self._refuse(record, outcome, f"robot link: {exc}")
            return
        record.written_s = self._clock()
        latency_s = record.written_s - record.request.received_s
        self.latencies_s.append(latency_s)
        self._on_written(latency_s)
        await self._report.answer(record, Outcome.TARGET_SENT)
        self._report.event(
            "sent",
            **record.request.fields(),
            mailbox_sequence=sequence,
            target=_pose_json(target),
        )
        try:
            await self._abortable(record, self._mailbox.wait_acknowledged(sequence))
        except (HandshakeTimeout, RobotLinkError) as exc:
            await self._refuse(record, Outcome.ROBOT_TIMEOUT, str(exc))
            return
        await self._report.answer(record, Outcome.ACCEPTED)
        self._report.event("accepted", **record.request.fields(), mailbox_sequence=sequence)
        try:
            record.arrived = await self._abortable(record, self._mailbox.wait_arrival(sequence))
        except RobotNotReady as exc:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, str(exc))
            return
        except (ArrivalTimeout, RobotProgramError, RobotError) as exc:
            await self._refuse(record, Outcome.ROBOT_TIMEOUT, str(exc))
            return
        await self._report.answer(record, Outcome.PLACED, "placed")
        self._report.event("placed", **record.request.fields(), arrived=_pose_json(record.arrived))

    # -- the robot ---------------------------------------------------------------------

    def robot_ready_reason(self) -> str | None:
        if not self._status.connected:
            return "no status telegram from the robot controller"
        return self._status.interlock_reason()

    @property
    def stuck_sequence(self) -> int | None:
        """An unacknowledged sequence the mailbox still holds between cycles."""
        return None if self.current is not None else self._mailbox.pending_sequence

    def _robot_idle(self) -> bool:
        status = self._status.latest
        return (
            self._status.current_pose() is not None
            and status is not None
            and not status.axes_moving
        )

    def settle(self) -> None:
        """Abandon a stuck sequence once the robot has been idle for an acknowledgement
        timeout since the cycle that left it (called on every telegram)."""
        pending = self.stuck_sequence
        if pending is None:
            if self.current is None:
                self._stuck_since_s = None
            return
        if self._stuck_since_s is None:
            self._stuck_since_s = self._clock()
        if not self._robot_idle():
            self._stuck_since_s = self._clock()
            return
        if self._clock() - self._stuck_since_s >= self._ack_timeout_s:
            self._abandon(pending, "the robot has been idle since")

    async def _handshake_clear(self) -> bool:
        if self._mailbox.pending_sequence is None:
            return True
        with contextlib.suppress(RobotError):
            if await self._mailbox.settle_pending():
                self._stuck_since_s = None
                return True
        self.settle()
        return self._mailbox.pending_sequence is None

    def _abandon(self, sequence: int, why: str) -> None:
        self._mailbox.abandon_pending()
        self._stuck_since_s = None
        self._report.event("handshake-abandoned", mailbox_sequence=sequence, reason=why)
        self._report.state_changed()


def _pose_json(pose: Pose | None) -> dict[str, float] | None:
    return None if pose is None else pose_json(pose.as_tuple())
