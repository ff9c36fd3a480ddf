"""A stalled event loop is no second sender: the PDO rate is counted on each frame's
receive time (the driver's timestamp), not on when the loop got to it.

Found when a test blocked the gateway's loop for about 3 s under load: every TPDO's
backlog was handed over at once ("101 PDOs in 0.02 s") and all three sensors were
refused as `two_senders` for `can.traffic_clear_ms` after the loop came back."""

from __future__ import annotations

from config.links import CanConfig
from config.schema import RodfeedConfig
from drivers.can.canopen_frames import encode_tpdo
from drivers.can.reducer import CanReducer

CYCLE_S = 0.020  # the shipped can.pdo_cycle_ms
ANGLE = 0x13


def _two_senders(reducer: CanReducer, now_s: float) -> bool:
    return reducer.snapshot(now_s).angle.health.value == "two_senders"


def _stalled(config: RodfeedConfig, *, stamped: bool, second_sender: bool) -> bool:
    """One sender at its rate, a loop stalled for 5 s (past BURST_S), then the backlog
    handed over at one instant; with `second_sender`, a second node between the frames
    of the backlog. Whether the angle ends `two_senders`."""
    reducer = CanReducer(CanConfig(), config.sensors)
    t_s = 1000.0
    for k in range(100):
        t_s = 1000.0 + k * CYCLE_S
        reducer.step(encode_tpdo(ANGLE, 300, timestamp_s=t_s), t_s)
    resume_s = t_s + 5.0
    backlog = [t_s + k * CYCLE_S for k in range(1, int(5.0 / CYCLE_S))]
    if second_sender:
        backlog = sorted(backlog + [s + CYCLE_S / 2 for s in backlog])
    for sent_s in backlog:
        reducer.step(encode_tpdo(ANGLE, 300, timestamp_s=sent_s if stamped else 0.0), resume_s)
    return _two_senders(reducer, resume_s)


def test_a_stall_longer_than_the_burst_is_not_two_senders(config: RodfeedConfig) -> None:
    assert not _stalled(config, stamped=True, second_sender=False)


def test_without_receive_times_the_same_backlog_looks_like_two_senders(
    config: RodfeedConfig,
) -> None:
    # The fallback (a frame without a timestamp) counts on the caller's time: what the
    # watch did for every frame before, and why the stall above was refused.
    assert _stalled(config, stamped=False, second_sender=False)


def test_a_second_sender_inside_a_backlog_is_still_caught(config: RodfeedConfig) -> None:
    assert _stalled(config, stamped=True, second_sender=True)
