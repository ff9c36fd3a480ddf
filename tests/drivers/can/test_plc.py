"""PlcRequestTracker: a retransmission is answered again and never acted on twice."""

from __future__ import annotations

import pytest

from config.links import CanConfig
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc import PlcRequestTracker, RequestKind, answer, answer_frame
from drivers.can.plc_frames import Outcome, PlcAnswer, PlcCommand, PlcRequest, encode_plc_request

WINDOW_S = 10.0


class Robot:
    """A stand-in for the gateway's action: counts how often a request was acted on."""

    def __init__(self, tracker: PlcRequestTracker) -> None:
        self.tracker = tracker
        self.acted: list[PlcRequest] = []
        self.sent: list[PlcAnswer] = []

    def handle(self, request: PlcRequest, now_s: float) -> None:
        decision = self.tracker.decide(request, now_s)
        if decision.kind is RequestKind.RETRANSMISSION:
            self.sent.extend(decision.answers)
            return
        self.acted.append(request)
        for outcome in (Outcome.TARGET_SENT, Outcome.ACCEPTED):
            reply = answer(request, outcome)
            self.tracker.record_answer(reply, now_s)
            self.sent.append(reply)


def test_retransmission_is_answered_again_and_not_acted_twice() -> None:
    robot = Robot(PlcRequestTracker(WINDOW_S))
    feed = classify(encode_plc_request(PlcCommand.FEED, 42, 3), CanLayout())
    assert isinstance(feed, PlcRequest)
    robot.handle(feed, 0.0)
    robot.handle(feed, 0.5)
    robot.handle(feed, 1.0)
    assert robot.acted == [feed]
    expected = [
        PlcAnswer(PlcCommand.FEED, 42, Outcome.TARGET_SENT),
        PlcAnswer(PlcCommand.FEED, 42, Outcome.ACCEPTED),
    ]
    assert robot.sent == expected * 3


def test_retransmission_before_any_answer_gets_nothing_yet() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    request = PlcRequest(PlcCommand.FEED, 1, 7)
    assert tracker.decide(request, 0.0).kind is RequestKind.NEW
    decision = tracker.decide(request, 0.1)
    assert decision.kind is RequestKind.RETRANSMISSION
    assert decision.answers == ()
    tracker.record_answer(answer(request, Outcome.PLACED), 0.2)
    assert tracker.decide(request, 0.3).answers == (answer(request, Outcome.PLACED),)


def test_sequence_wrap_255_to_0_is_a_new_request() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    assert tracker.decide(PlcRequest(PlcCommand.FEED, 255, 1), 0.0).kind is RequestKind.NEW
    assert tracker.decide(PlcRequest(PlcCommand.FEED, 0, 1), 0.1).kind is RequestKind.NEW
    assert tracker.decide(PlcRequest(PlcCommand.FEED, 0, 1), 0.2).kind is RequestKind.RETRANSMISSION


def test_wrap_within_the_window_does_not_match_the_old_number() -> None:
    # A fast PLC goes round all 256 numbers within the window: old 0 is history.
    tracker = PlcRequestTracker(WINDOW_S)
    for step in range(256):
        kind = tracker.decide(PlcRequest(PlcCommand.FEED, step, 1), step * 0.01).kind
        assert kind is RequestKind.NEW
    assert tracker.decide(PlcRequest(PlcCommand.FEED, 0, 1), 2.6).kind is RequestKind.NEW
    # …while a recent one is still matched.
    assert tracker.decide(PlcRequest(PlcCommand.FEED, 250, 1), 2.7).kind is (
        RequestKind.RETRANSMISSION
    )


def test_window_expiry_makes_the_same_number_new() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    request = PlcRequest(PlcCommand.UNLOAD, 5, 2)
    tracker.decide(request, 0.0)
    assert tracker.decide(request, 10.0).kind is RequestKind.RETRANSMISSION
    # The window runs from the last activity (the repeat at 10.0), not the first reception.
    assert tracker.decide(request, 19.9).kind is RequestKind.RETRANSMISSION
    assert tracker.decide(request, 30.0).kind is RequestKind.NEW


def test_an_answer_keeps_the_request_alive() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    request = PlcRequest(PlcCommand.FEED, 9, 2)
    tracker.decide(request, 0.0)
    # A feed that takes 25 s: the PLACED answer at 25 s restarts the window.
    tracker.record_answer(answer(request, Outcome.PLACED), 25.0)
    decision = tracker.decide(request, 30.0)
    assert decision.kind is RequestKind.RETRANSMISSION
    assert decision.answers == (answer(request, Outcome.PLACED),)


def test_reused_sequence_with_other_command_is_new_and_reported() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    feed = PlcRequest(PlcCommand.FEED, 3, 1)
    abort = PlcRequest(PlcCommand.ABORT, 3, 1)
    tracker.decide(feed, 0.0)
    tracker.record_answer(answer(feed, Outcome.TARGET_SENT), 0.1)
    decision = tracker.decide(abort, 0.2)
    assert decision.kind is RequestKind.NEW
    assert decision.replaced == feed
    # The feed's answers belong to the feed, not to the abort.
    assert tracker.answers_for(3) == ()
    other_rod = PlcRequest(PlcCommand.ABORT, 3, 2)
    assert tracker.decide(other_rod, 0.3).kind is RequestKind.NEW


def test_answer_for_a_replaced_or_unknown_request_is_not_kept() -> None:
    tracker = PlcRequestTracker(WINDOW_S)
    tracker.record_answer(PlcAnswer(PlcCommand.FEED, 8, Outcome.PLACED), 0.0)
    assert tracker.answers_for(8) == ()
    tracker.decide(PlcRequest(PlcCommand.ABORT, 8, 0), 0.1)
    tracker.record_answer(PlcAnswer(PlcCommand.FEED, 8, Outcome.PLACED), 0.2)
    assert tracker.answers_for(8) == ()


def test_from_config_and_answer_frame() -> None:
    tracker = PlcRequestTracker.from_config(CanConfig(retransmission_window_s=1.0))
    request = PlcRequest(PlcCommand.FEED, 17, 4)
    tracker.decide(request, 0.0)
    assert tracker.decide(request, 1.5).kind is RequestKind.NEW
    assert answer_frame(request, Outcome.ROBOT_TIMEOUT) == Frame(0x290, bytes([0x01, 17, 0x86]))


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="window"):
        PlcRequestTracker(0.0)
    with pytest.raises(ValueError, match="history"):
        PlcRequestTracker(1.0, history_requests=256)
