"""EncoderTracker: corrected values, staleness from PDOs alone, heartbeats, NMT starts."""

from __future__ import annotations

import pytest

from config.links import CanConfig
from config.schema import SensorConfig, SensorsConfig
from drivers.can.canopen_frames import (
    Heartbeat,
    NmtState,
    TpdoPosition,
    encode_heartbeat,
    encode_tpdo,
)
from drivers.can.encoders import EncoderTracker, NmtStart, SensorHealth
from drivers.can.events import classify
from drivers.can.frames import CanLayout
from drivers.can.plc_frames import Outcome

LIFT, TRANSLATION, ANGLE = 0x11, 0x12, 0x13


def sensors(*, lift_zero_count: int = 0, lift_zero_value: float = 0.0) -> SensorsConfig:
    # The shipped default's coefficients and ranges (config/default.toml).
    return SensorsConfig(
        lift=_sensor(
            "mm", 0.048303345, (-10.0, 410.0), LIFT, 250.0, lift_zero_count, lift_zero_value
        ),
        translation=_sensor("mm", 0.048348992, (-450.0, 450.0), TRANSLATION, 250.0),
        angle=_sensor("deg", 0.086289549, (-95.0, 95.0), ANGLE, 50.0),
    )


def _sensor(
    unit: str,
    coefficient: float,
    limits: tuple[float, float],
    node_id: int,
    max_rate_per_s: float,
    zero_count: int = 0,
    zero_value: float = 0.0,
) -> SensorConfig:
    """An encoder of the shipped default, its factory coefficient 50/1024 mm or 90/1024 °."""
    return SensorConfig(
        unit=unit,
        coefficient=coefficient,
        factory_coefficient=FACTORY_COEFFICIENT[unit],
        zero_count=zero_count,
        zero_value=zero_value,
        min_value=limits[0],
        max_value=limits[1],
        node_id=node_id,
        max_rate_per_s=max_rate_per_s,
    )


FACTORY_COEFFICIENT = {"mm": 0.048828125, "deg": 0.087890625}


# 20 ms cycle, stale after 5 cycles = 100 ms.
CAN = CanConfig(pdo_cycle_ms=20.0, stale_after_cycles=5.0)


def feed_all(tracker: EncoderTracker, now_s: float, counts: tuple[int, int, int]) -> None:
    for node, count in zip((LIFT, TRANSLATION, ANGLE), counts, strict=True):
        assert tracker.observe(TpdoPosition(node, count, now_s), now_s) == ()


def test_corrected_values_worked_numbers() -> None:
    tracker = EncoderTracker(CAN, sensors())
    feed_all(tracker, 1.0, (4151, 2068, 116))
    snap = tracker.snapshot(1.01)
    assert snap.lift.value == pytest.approx(200.507, abs=5e-4)
    assert snap.translation.value == pytest.approx(99.986, abs=5e-4)
    assert snap.angle.value == pytest.approx(10.010, abs=5e-4)
    assert (snap.lift.count, snap.translation.count, snap.angle.count) == (4151, 2068, 116)
    assert snap.lift.age_ms == pytest.approx(10.0)
    assert snap.all_ok
    assert snap.refusal() is None


def test_zero_count_and_zero_value_apply() -> None:
    # value = coefficient · (count − zero_count) + zero_value
    tracker = EncoderTracker(CAN, sensors(lift_zero_count=1000, lift_zero_value=50.0))
    feed_all(tracker, 0.0, (5151, 0, 0))
    assert tracker.snapshot(0.0).lift.value == pytest.approx(0.048303345 * 4151 + 50.0)


def test_values_come_from_frames_through_classify() -> None:
    layout = CanLayout()
    tracker = EncoderTracker(CAN, sensors())
    for frame in (encode_tpdo(LIFT, 4151), encode_tpdo(TRANSLATION, -2068), encode_tpdo(ANGLE, 0)):
        tracker.observe(classify(frame, layout), 2.0)
    snap = tracker.snapshot(2.0)
    assert snap.translation.value == pytest.approx(-99.986, abs=5e-4)
    assert snap.all_ok


def test_never_seen_before_first_pdo() -> None:
    tracker = EncoderTracker(CAN, sensors())
    snap = tracker.snapshot(0.0)
    assert [r.health for r in snap.readings] == [SensorHealth.NEVER_SEEN] * 3
    refusal = snap.refusal()
    assert refusal is not None
    assert refusal.outcome is Outcome.SENSOR_STALE
    assert refusal.sensor == "lift"


def test_stale_from_pdos_alone_no_heartbeat_configured() -> None:
    tracker = EncoderTracker(CAN, sensors())
    feed_all(tracker, 10.0, (100, 100, 100))
    tracker.observe(TpdoPosition(LIFT, 100, 10.5), 10.5)
    tracker.observe(TpdoPosition(ANGLE, 100, 10.5), 10.5)
    # Translation's last PDO is 100 ms old at 10.1: exactly the limit, not yet stale.
    assert tracker.snapshot(10.1).translation.health is SensorHealth.OK
    snap = tracker.snapshot(10.55)
    assert snap.translation.health is SensorHealth.STALE
    assert snap.translation.age_ms == pytest.approx(550.0)
    assert snap.lift.health is SensorHealth.OK
    refusal = snap.refusal()
    assert refusal is not None
    assert refusal.outcome == 0x81
    assert refusal.sensor == "translation"
    assert "translation sensor (node 0x12)" in refusal.message
    assert "550 ms" in refusal.message


def test_stale_threshold_follows_config() -> None:
    tracker = EncoderTracker(CanConfig(pdo_cycle_ms=10.0, stale_after_cycles=2.0), sensors())
    feed_all(tracker, 0.0, (1, 1, 1))
    assert tracker.snapshot(0.02).lift.health is SensorHealth.OK
    assert tracker.snapshot(0.021).lift.health is SensorHealth.STALE


def test_heartbeat_lost_only_when_a_timeout_is_configured() -> None:
    with_timeout = EncoderTracker(CanConfig(heartbeat_timeout_ms=300.0), sensors(), start_s=0.0)
    without = EncoderTracker(CanConfig(heartbeat_timeout_ms=0.0), sensors(), start_s=0.0)
    for tracker in (with_timeout, without):
        for node in (LIFT, TRANSLATION, ANGLE):
            tracker.observe(Heartbeat(node, NmtState.OPERATIONAL), 0.0)
        # PDOs keep coming, but the lift's heartbeat stops after t = 0.
        for step in range(1, 51):
            now_s = step * 0.02
            feed_all(tracker, now_s, (100, 100, 100))
            for node in (TRANSLATION, ANGLE):
                tracker.observe(Heartbeat(node, NmtState.OPERATIONAL), now_s)
    assert with_timeout.snapshot(0.25).lift.health is SensorHealth.OK
    snap = with_timeout.snapshot(1.0)
    assert snap.lift.health is SensorHealth.HEARTBEAT_LOST
    assert snap.translation.health is SensorHealth.OK
    refusal = snap.refusal()
    assert refusal is not None
    assert refusal.outcome is Outcome.SENSOR_STALE
    assert "heartbeat" in refusal.message
    assert without.snapshot(1.0).all_ok


def test_heartbeat_lost_when_none_ever_came() -> None:
    tracker = EncoderTracker(CanConfig(heartbeat_timeout_ms=300.0), sensors(), start_s=0.0)
    feed_all(tracker, 0.5, (1, 1, 1))
    assert tracker.snapshot(0.5).lift.health is SensorHealth.HEARTBEAT_LOST


@pytest.mark.parametrize("state", [NmtState.BOOT_UP, NmtState.PRE_OPERATIONAL])
def test_boot_up_and_pre_operational_ask_for_nmt_start(state: NmtState) -> None:
    tracker = EncoderTracker(CAN, sensors())
    actions = tracker.observe(classify(encode_heartbeat(ANGLE, state), CanLayout()), 1.0)
    assert [type(a) for a in actions] == [NmtStart]
    assert actions[0].node_id == ANGLE
    snap = tracker.snapshot(1.0)
    assert snap.angle.health is SensorHealth.NOT_OPERATIONAL
    assert snap.angle.nmt_state is state


def test_operational_and_stopped_do_not_ask_for_start() -> None:
    tracker = EncoderTracker(CAN, sensors())
    assert tracker.observe(Heartbeat(LIFT, NmtState.OPERATIONAL), 0.0) == ()
    assert tracker.observe(Heartbeat(LIFT, NmtState.STOPPED), 0.1) == ()
    assert tracker.snapshot(0.1).lift.health is SensorHealth.NOT_OPERATIONAL
    # Heartbeats of nodes that are not our encoders are ignored.
    assert tracker.observe(Heartbeat(0x40, NmtState.BOOT_UP), 0.1) == ()


def test_pre_operational_start_is_rate_limited_but_boot_up_is_not() -> None:
    tracker = EncoderTracker(CAN, sensors(), nmt_retry_s=1.0)
    assert len(tracker.observe(Heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.0)) == 1
    assert tracker.observe(Heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.5) == ()
    assert len(tracker.observe(Heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 1.0)) == 1
    # A reboot is always answered at once.
    assert len(tracker.observe(Heartbeat(LIFT, NmtState.BOOT_UP), 1.1)) == 1


def test_pdo_after_boot_up_means_operational_without_further_heartbeats() -> None:
    # Producer time 0: the device sends its boot-up message and never a heartbeat again.
    tracker = EncoderTracker(CAN, sensors())
    for node in (LIFT, TRANSLATION, ANGLE):
        tracker.observe(Heartbeat(node, NmtState.BOOT_UP), 0.0)
    assert tracker.snapshot(0.0).lift.health is SensorHealth.NOT_OPERATIONAL
    feed_all(tracker, 0.05, (10, 10, 10))
    snap = tracker.snapshot(0.06)
    assert snap.all_ok
    assert snap.lift.nmt_state is NmtState.OPERATIONAL


def test_implausible_value_refused_with_0x85() -> None:
    tracker = EncoderTracker(CAN, sensors())
    # lift 0.048303345 · 9000 = 434.7 mm > 410 mm
    feed_all(tracker, 0.0, (9000, 0, 0))
    snap = tracker.snapshot(0.01)
    assert snap.lift.health is SensorHealth.IMPLAUSIBLE
    refusal = snap.refusal()
    assert refusal is not None
    assert refusal.outcome is Outcome.IMPLAUSIBLE
    assert int(refusal.outcome) == 0x85
    assert refusal.sensor == "lift"
    assert "434.730 mm outside -10.0..410.0" in refusal.message
    # Limits are inclusive: -10 mm is still plausible.
    tracker.observe(TpdoPosition(LIFT, round(-10 / 0.048303345) + 1, 0.02), 0.02)
    assert tracker.snapshot(0.02).lift.health is SensorHealth.OK


def test_stale_outranks_implausible_in_refusal() -> None:
    tracker = EncoderTracker(CAN, sensors())
    feed_all(tracker, 0.0, (9000, 0, 0))
    tracker.observe(TpdoPosition(LIFT, 9000, 1.0), 1.0)
    tracker.observe(TpdoPosition(TRANSLATION, 0, 1.0), 1.0)
    refusal = tracker.snapshot(1.0).refusal()
    assert refusal is not None
    assert (refusal.outcome, refusal.sensor) == (Outcome.SENSOR_STALE, "angle")
    assert "lift sensor" in refusal.message


def test_poll_restarts_silent_nodes_rate_limited() -> None:
    tracker = EncoderTracker(CAN, sensors(), nmt_retry_s=1.0)
    assert {a.node_id for a in tracker.initial_actions(0.0)} == {LIFT, TRANSLATION, ANGLE}
    assert tracker.poll(0.5) == ()
    feed_all(tracker, 0.9, (1, 1, 1))
    tracker.observe(TpdoPosition(LIFT, 1, 1.2), 1.2)
    tracker.observe(TpdoPosition(TRANSLATION, 1, 1.2), 1.2)
    actions = tracker.poll(1.25)
    assert [a.node_id for a in actions] == [ANGLE]
    # A node an operator stopped is left stopped.
    tracker.observe(Heartbeat(ANGLE, NmtState.STOPPED), 1.3)
    assert tracker.poll(5.0) == (NmtStart(LIFT, "no PDO"), NmtStart(TRANSLATION, "no PDO"))


def test_replay_clock_going_backwards_gives_zero_age_not_negative() -> None:
    tracker = EncoderTracker(CAN, sensors())
    feed_all(tracker, 5.0, (1, 1, 1))
    assert tracker.snapshot(4.9).lift.age_ms == 0.0
