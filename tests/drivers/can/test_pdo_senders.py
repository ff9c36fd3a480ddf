"""Two senders on one TPDO (drivers.can.watch): a second node on an encoder's COB-ID,
between the real frames, is refused 0x81 naming the COB-ID, with an event, until its
PDOs are clean again; one sender is never taken for two.

* what the finding was, replayed: a second sender on 0x193, 0.43° off, between the real
  frames: `test_a_second_sender_on_the_angle_tpdo_is_refused_in_replay`;
* the same live, and believed again once clean:
  `test_a_second_sender_live_is_refused_named_and_cleared`;
* the properties: `test_one_sender_with_jitter_never_trips`,
  `test_two_senders_a_value_apart_always_trip`;
* the rate alone, a backlog after a stall, and no false alarm on the simulated rig.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from config import RodfeedConfig
from config.links import CanConfig
from drivers.can import reducer as can_reducer
from drivers.can.canopen_frames import encode_tpdo
from drivers.can.frames import Frame
from drivers.can.plc_frames import PlcCommand
from drivers.can.reducer import CanReducer
from drivers.sim.faults import PlcRequestScript
from drivers.sim.motion import Hold, Motion, MoveTo, random_motion
from drivers.sim.sensors import SensorTruth
from drivers.sim.traffic import SimulatedRig
from gateway.offline import replay
from gateway.shared import models
from tests.envelope import envelope
from tests.support.gateway_harness import FEED_AT, finished, running_system, wait_for

ANGLE, COB_ID = 0x13, 0x193
# 0.43° off the real angle: five counts of 0.0863°.
OFF_COUNTS = 5


def _rig_frames(config: RodfeedConfig, duration_s: float, requests_at: list[float]) -> list[Frame]:
    requests = [
        PlcRequestScript(t_s, PlcCommand.FEED, i + 1, i + 1) for i, t_s in enumerate(requests_at)
    ]
    rig = SimulatedRig.from_config(
        config,
        Motion(FEED_AT, [Hold(3600.0)]),
        sensors=SensorTruth.exact(config.sensors),
        plc_requests=requests,
    )
    return rig.generate(duration_s)


def _with_second_sender(frames: list[Frame], start_s: float, offset_counts: int) -> list[Frame]:
    """A second sender on the angle's TPDO, 10 ms after each real frame from `start_s`."""
    out = list(frames)
    t0 = frames[0].timestamp_s
    for frame in frames:
        if frame.arbitration_id == COB_ID and frame.timestamp_s - t0 >= start_s:
            count = int.from_bytes(frame.data[:4], "little", signed=True) + offset_counts
            out.append(encode_tpdo(ANGLE, count, timestamp_s=frame.timestamp_s + 0.010))
    return sorted(out, key=lambda f: f.timestamp_s)


def test_a_second_sender_on_the_angle_tpdo_is_refused_in_replay(
    config: RodfeedConfig, model: Path
) -> None:
    predictor = models.load_predictor(config, model)
    clean = _rig_frames(config, 6.0, [1.0, 4.0])
    lines = list(replay.replay(config, iter(clean), predictor))
    assert [line["outcome"] for line in lines] == ["target", "target"]

    doubled = _with_second_sender(clean, 2.0, OFF_COUNTS)
    lines = list(replay.replay(config, iter(doubled), predictor))
    assert lines[0]["outcome"] == "target"  # before the second sender
    refused = lines[1]
    assert refused["outcome"] == "refused", refused
    assert refused["reason"] == 0x81
    assert "two senders on TPDO 0x193?" in refused["message"]
    assert "angle sensor (node 0x13)" in refused["message"]


@pytest.mark.timeout(60)
async def test_a_second_sender_live_is_refused_named_and_cleared(
    tmp_path: Path, model: Path
) -> None:
    async with running_system(tmp_path, model=model) as system:
        assert await system.feed() == [0x00, 0x01, 0x02]
        layout = system.gateway.reducer.layout
        count = system.gateway.tracker.snapshot(0.0).angle.count
        assert count is not None

        async def second_sender() -> None:
            while True:
                await system.rig_port.send(encode_tpdo(ANGLE, count + OFF_COUNTS, layout))
                await asyncio.sleep(0.02)

        task = asyncio.create_task(second_sender())
        try:
            await wait_for(lambda: bool(system.events_of("two-senders")), 5.0, "the event")
            answers = await system.feed()
            assert answers == [0x81], answers
            record = system.gateway.history[-1]
            assert "two senders on TPDO 0x193?" in record.message
            (event,) = system.events_of("two-senders")
            assert (event["sensor"], event["cob_id"], event["active"]) == (
                "angle",
                COB_ID,
                True,
            )
            assert "0x193" in event["message"]
        finally:
            task.cancel()
        # Clean for traffic_clear_ms (5 s): believed again, and said so.
        await wait_for(lambda: len(system.events_of("two-senders")) == 2, 10.0, "the all-clear")
        assert system.events_of("two-senders")[-1]["active"] is False
        assert (await system.wait_answer(await system.request(), finished))[-1] == 0x02


# -- the properties --------------------------------------------------------------------------

CYCLE_S = 0.020  # the shipped can.pdo_cycle_ms
NOISE = 3  # the shipped noise_counts
CAN = CanConfig()


def _reducer(config: RodfeedConfig) -> CanReducer:
    return CanReducer(CAN, config.sensors)


def _trips(reducer: CanReducer, frames: list[tuple[float, int]], every: int = 1) -> int | None:
    """Feed the angle's PDOs (time, count); the index of the first that trips, or None.

    Judged every `every` frames: a doubt lasts can.traffic_clear_ms (5 s), so looking
    once a second cannot miss one."""
    for index, (t_s, count) in enumerate(frames):
        reducer.step(encode_tpdo(ANGLE, count, timestamp_s=t_s), t_s)
        if index % every and index != len(frames) - 1:
            continue
        if reducer.snapshot(t_s).angle.health.value == "two_senders":
            refusal = reducer.snapshot(t_s).refusal()
            assert refusal is not None
            assert refusal.outcome == 0x81
            assert "two senders on TPDO 0x193?" in refusal.message
            return index
    return None


@st.composite
def one_sender(draw: st.DrawFn) -> list[tuple[float, int]]:
    """One node: its own clock 20 % fast to 50 % slow, every frame late by up to a bound
    (a loaded bus; the loop stalled, then the frames it held at once: a FIFO keeps their
    order), moving at up to the axis's rate in strokes of at least ten frames, either
    way, with noise of up to noise_counts counts peak to peak."""
    period_s = CYCLE_S * draw(st.sampled_from([0.8, 0.9, 1.0, 1.01, 1.2, 1.5]))
    n = draw(st.integers(20, 600))
    late_s = draw(st.sampled_from([0.0, 0.002, 0.01, 0.5, 1.5]))
    stalls = draw(
        st.lists(st.tuples(st.integers(0, n), st.floats(0.0, late_s)), max_size=4)
        if late_s
        else st.just([])
    )
    # The angle: 50 °/s at 0.0863 °/count is 11 counts per cycle at most.
    max_step = draw(st.sampled_from([0.0, 0.5, 3.0, 11.0]))
    speeds = [-max_step, -max_step / 2, 0.0, max_step / 2, max_step]
    noise = draw(st.integers(0, NOISE))
    rng = draw(st.randoms(use_true_random=False))
    position, speed, stroke_left = 300.0, 0.0, 0
    frames: list[tuple[float, int]] = []
    arrived_s = 0.0
    for k in range(n):
        if stroke_left == 0:
            speed = rng.choice(speeds)
            stroke_left = rng.randint(10, 60)
        stroke_left -= 1
        position += speed * period_s / CYCLE_S
        sent_s = 1000.0 + k * period_s
        delay_s = rng.uniform(0.0, min(late_s, 0.002))
        for first, length_s in stalls:
            stall_s = 1000.0 + first * period_s
            if stall_s <= sent_s < stall_s + length_s:
                delay_s = max(delay_s, stall_s + length_s - sent_s)
        arrived_s = max(arrived_s, sent_s + delay_s)
        frames.append((arrived_s, round(position) + rng.randint(0, noise)))
    return frames


@envelope(examples=100)
@given(frames=one_sender())
def test_one_sender_with_jitter_never_trips(
    config: RodfeedConfig, frames: list[tuple[float, int]]
) -> None:
    assert _trips(_reducer(config), frames, every=25) is None


@st.composite
def two_senders(draw: st.DrawFn) -> tuple[list[tuple[float, int]], int]:
    """The real node and a second one on its id, each at its own rate (the second at one
    to two cycles, at any phase), a value apart beyond their noise, from standstill."""
    noise = draw(st.integers(0, NOISE))
    apart = draw(st.integers(NOISE + noise + 1, 60)) * draw(st.sampled_from([1, -1]))
    ratio = draw(st.floats(1.0, 2.0))
    phase = draw(st.floats(0.2, 0.8))
    real = [
        (1000.0 + k * CYCLE_S + draw(st.floats(0, CYCLE_S / 10)), 300 + draw(st.integers(0, noise)))
        for k in range(60)
    ]
    second = [
        (
            1000.0 + (phase + k * ratio) * CYCLE_S + draw(st.floats(0, CYCLE_S / 10)),
            300 + apart + draw(st.integers(0, noise)),
        )
        for k in range(40)
    ]
    return sorted(real + second), apart


@envelope(examples=150)
@given(case=two_senders())
def test_two_senders_a_value_apart_always_trip(
    config: RodfeedConfig, case: tuple[list[tuple[float, int]], int]
) -> None:
    frames, _ = case
    tripped = _trips(_reducer(config), frames)
    assert tripped is not None
    assert tripped < 40


def test_the_rate_alone_trips_with_equal_values(config: RodfeedConfig) -> None:
    """Two senders that agree: caught by their rate, twice the configured one."""
    reducer = _reducer(config)
    frames = [(1000.0 + k * CYCLE_S / 2, 300) for k in range(400)]
    tripped = _trips(reducer, frames)
    assert tripped is not None
    assert tripped < 300
    refusal = reducer.snapshot(frames[-1][0]).refusal()
    assert refusal is not None
    assert "PDOs in" in refusal.message
    assert "one per 20 ms (can.pdo_cycle_ms)" in refusal.message


def test_a_backlog_after_a_stall_is_not_two_senders(config: RodfeedConfig) -> None:
    """A loop that stalled for almost the 2 s of backlog the watch takes (BURST_S), then
    the frames it held, all at once."""
    reducer = _reducer(config)
    frames = [(1000.0 + k * CYCLE_S, 300) for k in range(100)]
    stall_frames = int((2.0 - CYCLE_S) / CYCLE_S) - 1
    resume_s = frames[-1][0] + stall_frames * CYCLE_S
    frames += [(resume_s, 300)] * stall_frames
    frames += [(resume_s + k * CYCLE_S, 300) for k in range(1, 200)]
    assert _trips(reducer, frames) is None


def test_refused_until_clean_for_traffic_clear_ms(config: RodfeedConfig) -> None:
    can = CanConfig(traffic_clear_ms=2000.0)
    reducer = CanReducer(can, config.sensors)
    outputs = []
    t_s = 1000.0
    for k in range(41):
        t_s = 1000.0 + k * CYCLE_S / 2
        outputs += reducer.step(encode_tpdo(ANGLE, 300 + (k % 2) * OFF_COUNTS), t_s)
    (doubted,) = [o for o in outputs if isinstance(o, can_reducer.SendersDoubted)]
    assert (doubted.sensor, doubted.cob_id, doubted.active) == ("angle", COB_ID, True)
    assert "alternate between" in doubted.message
    # Clean from here on: still refused within traffic_clear_ms, believed after it.
    outputs = []
    for k in range(1, 200):
        now_s = t_s + k * CYCLE_S
        outputs += reducer.step(encode_tpdo(ANGLE, 300), now_s)
        health = reducer.snapshot(now_s).angle.health.value
        assert health == ("two_senders" if now_s - t_s < 2.0 else "ok"), (now_s - t_s, health)
    (cleared,) = [o for o in outputs if isinstance(o, can_reducer.SendersDoubted)]
    assert cleared.active is False
    assert "0x193 clean for 2 s" in cleared.message


def test_no_false_alarm_on_the_simulated_rig(config: RodfeedConfig) -> None:
    """The simulated rig's own traffic, moving at random with its jitter, and at eight
    bytes a PDO: never two senders."""
    motion = random_motion(config.working_range, 40, seed=5)
    rig = SimulatedRig.from_config(
        config, motion, pdo_jitter_s=0.004, pdo_length_bytes=8, heartbeat_period_s=0.1
    )
    reducer = CanReducer(config.can, config.sensors)
    frames = rig.generate(min(motion.duration_s, 120.0))
    reducer.start(frames[0].timestamp_s)
    for frame in frames:
        outputs = reducer.step(frame, frame.timestamp_s)
        assert not any(isinstance(o, can_reducer.SendersDoubted) for o in outputs), frame
    assert reducer.frames["pdo"] > 3000


def test_a_fast_stroke_and_back_is_not_two_senders(config: RodfeedConfig) -> None:
    """The axis at its top rate one way and straight back: one reversal, no alarm."""
    motion = Motion(
        (150.0, 0.0, 0.0),
        [MoveTo(1.0, 150.0, 0.0, 45.0), MoveTo(1.0, 150.0, 0.0, 0.0), Hold(0.5)] * 5,
    )
    rig = SimulatedRig.from_config(config, motion, sensors=SensorTruth.exact(config.sensors))
    reducer = CanReducer(config.can, config.sensors)
    for frame in rig.generate(motion.duration_s):
        reducer.step(frame, frame.timestamp_s)
        assert reducer.snapshot(frame.timestamp_s).angle.health.value != "two_senders"
