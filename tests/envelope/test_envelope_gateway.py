"""Interfaces §14 on the CAN side and in the running service: generated frames, generated
sequences of requests, aborts and faults.

* Frames: any sequence of frames through the live decision path (`rodfeed replay`
  drives the same tracker, request tracker and planner) never raises, and every target
  it hands out keeps the limits, from sensors that were all healthy.
* The service: the real gateway on a virtual bus, the simulated rig, the fake robot;
  generated scripts of feeds, unloads, aborts, encoder jumps, malformed frames and robot
  faults. After each: the service still runs, every request got a final answer, every
  target the robot received keeps the limits and is one the gateway decided, and no
  target was written for a request that arrived before an abort taken before the write.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from compensation.limits import violations
from config import RodfeedConfig
from drivers.can.canopen_frames import NmtState, encode_heartbeat, encode_tpdo
from drivers.can.error_frames import encode_error_frame
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc_frames import PlcCommand, encode_plc_request
from drivers.efort.fake_robot import Faults
from gateway.offline import replay
from gateway.shared import models
from tests.envelope import envelope
from tests.support.deadline import run
from tests.support.gateway_harness import finished, running_system

LAYOUT = CanLayout()
NODES = (0x11, 0x12, 0x13)

# -- frames through the decision path -------------------------------------------------------


def _count_for(node: int, value: float) -> int:
    coefficient = {0x11: 0.048303345, 0x12: 0.048348992, 0x13: 0.086289549}[node]
    return round(value / coefficient)


frame_kinds = st.sampled_from(["pdo", "pdo_walk", "heartbeat", "request", "raw", "error"])


@st.composite
def frame_scripts(draw: st.DrawFn) -> list[Frame]:
    t_s = 1_700_000_000.0
    position = {0x11: 150.0, 0x12: 120.0, 0x13: 25.0}
    frames: list[Frame] = []
    if draw(st.booleans()):
        # A rig that is up, so that requests can get targets and the limits are tested.
        for node in NODES:
            frames.append(encode_tpdo(node, _count_for(node, position[node]), LAYOUT, t_s))
    for _ in range(draw(st.integers(1, 80))):
        t_s += draw(st.sampled_from([0.0, 0.001, 0.02, 0.02, 0.2, 1.5]))
        kind = draw(frame_kinds)
        node = draw(st.sampled_from(NODES))
        if kind == "pdo":
            count = draw(st.integers(-(2**31), 2**31 - 1))
            frames.append(encode_tpdo(node, count, LAYOUT, t_s))
        elif kind == "pdo_walk":
            position[node] += draw(st.floats(-3.0, 3.0))
            frames.append(encode_tpdo(node, _count_for(node, position[node]), LAYOUT, t_s))
        elif kind == "heartbeat":
            frames.append(
                encode_heartbeat(node, draw(st.sampled_from(list(NmtState))), LAYOUT, t_s)
            )
        elif kind == "request":
            command = draw(st.sampled_from(list(PlcCommand)))
            frames.append(
                encode_plc_request(
                    command, draw(st.integers(0, 255)), draw(st.integers(0, 65535)), LAYOUT, t_s
                )
            )
        elif kind == "raw":
            can_id = draw(st.sampled_from([0x191, 0x192, 0x193, 0x711, 0x210, 0x290, 0x000, 0x7FF]))
            frames.append(
                Frame(can_id, draw(st.binary(max_size=8)), t_s, is_remote=draw(st.booleans()))
            )
        else:
            frames.append(encode_error_frame(draw(st.integers(0, 0x3FF)), timestamp_s=t_s))
    return frames


@pytest.fixture(scope="module")
def paper_predictor(config: RodfeedConfig, model: Path) -> models.Predictor:
    return models.load_predictor(config, model)


@envelope(examples=300)
@given(frames=frame_scripts(), compensated=st.booleans())
def test_no_frame_sequence_gets_a_target_past_the_limits(
    config: RodfeedConfig,
    paper_predictor: models.Predictor,
    frames: list[Frame],
    compensated: bool,
) -> None:
    limits = models.target_limits(config)
    stats = replay.ReplayStats()
    predictor = paper_predictor if compensated else None
    for line in replay.replay(config, iter(frames), predictor, stats):
        assert line["outcome"] in ("target", "refused")
        if line["outcome"] == "refused":
            assert 0x81 <= line["reason"] <= 0x88, line
            assert line["message"]
            continue
        theoretical = [line["theoretical"][k] for k in "xyzabc"]
        target = [line["target"][k] for k in "xyzabc"]
        assert violations(np.array([theoretical]), np.array([target]), limits) == [None]
        sensors = line["sensors"]
        assert all(sensors[k] is not None for k in ("height_mm", "translation_mm", "angle_deg"))
        event("a target was handed out")
    assert stats.frames == len(frames)


# -- the running service ----------------------------------------------------------------------

actions = st.lists(
    st.one_of(
        st.tuples(st.just("feed"), st.integers(0, 3)),
        st.tuples(st.just("unload"), st.integers(0, 3)),
        st.tuples(st.just("abort"), st.just(0)),
        st.tuples(st.just("sleep"), st.sampled_from([10, 50, 150, 400])),
        st.tuples(st.just("jump"), st.sampled_from([0x11, 0x12, 0x13])),
        st.tuples(st.just("garbage"), st.integers(0, 2**16)),
        st.tuples(st.just("slow_ack"), st.sampled_from([0, 300, 900])),
        st.tuples(st.just("estop"), st.booleans()),
        st.tuples(st.just("never_ack"), st.booleans()),
    ),
    min_size=1,
    max_size=12,
)


@envelope(examples=25)
@given(script=actions)
def test_the_running_service_keeps_the_envelope(
    tmp_path_factory: pytest.TempPathFactory, model: Path, script: list[tuple[str, int]]
) -> None:
    tmp = tmp_path_factory.mktemp("envelope")

    async def body() -> None:
        async with running_system(
            tmp, model=model, faults=Faults(), extra_config="max_queued_requests = 4\n"
        ) as system:
            gateway, robot = system.gateway, system.robot
            layout = CanLayout.from_config(system.config.can, system.config.sensors)
            sent: list[int] = []
            for action, value in script:
                if action in ("feed", "unload"):
                    command = PlcCommand.FEED if action == "feed" else PlcCommand.UNLOAD
                    sent.append(await system.request(command, rod=value))
                elif action == "abort":
                    sent.append(await system.request(PlcCommand.ABORT))
                elif action == "sleep":
                    await asyncio.sleep(value / 1000)
                elif action == "jump":
                    await system.rig_port.send(encode_tpdo(value, 2**20, layout))
                elif action == "garbage":
                    data = value.to_bytes(3, "little")
                    await system.rig_port.send(Frame(0x210, data))
                elif action == "slow_ack":
                    robot.faults.acknowledge_delay_ms = float(value)
                elif action == "estop":
                    robot.faults.estop = bool(value)
                else:
                    robot.faults.never_acknowledge = bool(value)
            await robot.clear_faults()
            for sequence in sent:
                await system.wait_answer(sequence, finished, timeout_s=15.0)
            await asyncio.sleep(0.1)
            assert gateway.state.value != "fault"
            limits = models.target_limits(system.config)
            decided = {}
            for record in gateway.history:
                if record.write_started_s is None:
                    continue
                assert record.decision is not None
                assert record.target is not None
                theoretical = np.asarray(record.decision.theoretical)
                target = np.array(record.target.as_tuple())
                assert violations(theoretical[None], target[None], limits) == [None]
                decided[round(record.target.x_mm, 2)] = record
                for aborted_s in gateway.cycle.aborted_s:
                    started_s = record.write_started_s
                    assert not record.request.received_s < aborted_s < started_s, (
                        "a target was written after an abort for a request from before it"
                    )
            for received in robot.received:
                assert round(received.pose.x_mm, 2) in decided, "a target nobody decided"
            assert len(robot.received) == sum(r.written_s is not None for r in gateway.history)

    run(body(), timeout_s=90.0)


async def test_the_service_suite_checks_something(tmp_path: Path, model: Path) -> None:
    """The invariants above are not vacuous: a plain script writes targets and aborts."""

    async with running_system(
        tmp_path, model=model, faults=Faults(acknowledge_delay_ms=500)
    ) as system:
        first, _ = await system.abort_once_written()
        assert (await system.wait_answer(first, finished))[-1] == 0x87
        assert len(system.gateway.cycle.aborted_s) == 1
        assert system.gateway.history[-1].written_s is not None
        assert time.monotonic() > system.gateway.cycle.aborted_s[0]
