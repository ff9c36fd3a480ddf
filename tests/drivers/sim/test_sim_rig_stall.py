"""The simulated rig after a stall of its own process: its nodes go on from now, as
real encoders' timers do, instead of sending what they missed in one burst (which the
gateway's watch rightly takes for a second sender, 0x81)."""

from __future__ import annotations

import asyncio
import time
import uuid

import pytest

from config.links import CanConfig
from config.schema import RodfeedConfig
from drivers.can.bus import PythonCanPort
from drivers.can.canopen_frames import encode_nmt_start
from drivers.can.frames import CanLayout, Frame
from drivers.sim import live
from drivers.sim.live import run_live
from drivers.sim.motion import Hold, Motion
from drivers.sim.traffic import SimulatedRig

STALL_S = 1.0
CYCLE_S = 0.020  # the shipped pdo_cycle_ms


def _burst_after_stall(config: RodfeedConfig) -> int:
    """The most TPDOs one node sent within 0.1 s after the loop came back."""
    can_config = CanConfig(interface="virtual", channel=f"stall-{uuid.uuid4().hex}")
    rig = SimulatedRig.from_config(config, Motion((150.0, 120.0, 25.0), [Hold(5.0)]), seed=3)
    layout = CanLayout()
    sent: list[tuple[float, Frame]] = []

    async def scenario() -> float:
        async with PythonCanPort(can_config) as rig_port, PythonCanPort(can_config) as plc:
            task = asyncio.create_task(
                run_live(rig, rig_port, on_sent=lambda f, _t: sent.append((time.monotonic(), f)))
            )
            await asyncio.sleep(0.4)
            await plc.send(encode_nmt_start(0, layout))
            await asyncio.sleep(0.4)
            time.sleep(STALL_S)  # the whole loop stalls: the rig's timers fall behind
            resumed_s = time.monotonic()
            await asyncio.sleep(0.3)
            task.cancel()
            return resumed_s

    resumed_s = asyncio.run(scenario())
    tpdo_ids = {layout.tpdo1_base + node for node in (0x11, 0x12, 0x13)}
    per_node: dict[int, int] = {}
    for at_s, frame in sent:
        if frame.arbitration_id in tpdo_ids and resumed_s <= at_s < resumed_s + 0.1:
            per_node[frame.arbitration_id] = per_node.get(frame.arbitration_id, 0) + 1
    assert per_node, "the rig sent no TPDO after the stall"
    return max(per_node.values())


def test_after_a_stall_a_node_sends_at_its_rate_not_its_backlog(config: RodfeedConfig) -> None:
    # 0.1 s holds 5 cycles; the backlog of a 1 s stall would be 50.
    assert _burst_after_stall(config) <= 0.1 / CYCLE_S + 2


def test_the_backlog_is_sent_when_nothing_is_missed(
    config: RodfeedConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The control: with no lateness counted as missed, the same stall is a burst.
    monkeypatch.setattr(live, "MISSED_S", 1e9)
    assert _burst_after_stall(config) >= STALL_S / CYCLE_S / 2
