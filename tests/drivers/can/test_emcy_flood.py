"""EMCY repeats and floods (drivers.can.watch): one event per change, one per flood.

* repeats are counted, one event per change: `test_repeated_emcys_are_counted_not_announced`;
* a flood is one event, and one when it ends with the count; feeds are served through
  it and nothing is published per frame: `test_an_emcy_flood_is_two_events_and_feeds_go_on`;
* a flood with an error in it refuses until it is over:
  `test_a_flood_with_an_error_in_it_refuses_until_it_is_over`;
* an EMCY of a node that is not configured is a counter:
  `test_an_emcy_of_an_unconfigured_node_is_only_counted`.

That the events which matter survive what chatter is left:
tests/drivers/mqtt/test_event_priorities.py.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from config import RodfeedConfig
from config.links import CanConfig
from drivers.can import reducer as can_reducer
from drivers.can.canopen_frames import NmtState, encode_emcy, encode_heartbeat, encode_tpdo
from drivers.can.frames import Frame
from drivers.can.reducer import CanReducer, EmergencyReceived
from tests.support.gateway_harness import System, running_system, wait_for

LIFT, ANGLE = 0x11, 0x13


def _outputs(reducer: CanReducer, frames: list[tuple[float, Frame]]) -> list[Any]:
    out: list[Any] = []
    for t_s, frame in frames:
        out += reducer.step(frame, t_s)
    return out


def test_repeated_emcys_are_counted_not_announced(config: RodfeedConfig) -> None:
    reducer = CanReducer(config.can, config.sensors)
    reducer.start(0.0)
    # One a second: a node that says its error again and again, no flood.
    same = [(1.0 + k, encode_emcy(ANGLE, 0x4210, 0x09)) for k in range(30)]
    out = _outputs(reducer, same)
    emergencies = [o for o in out if isinstance(o, EmergencyReceived)]
    assert len(emergencies) == 1
    assert emergencies[0].emergency.error_code == 0x4210
    assert reducer.snapshot(31.0).angle.health.value == "emergency"
    assert reducer.frames["emcy"] == 30
    (reset,) = [
        o
        for o in _outputs(reducer, [(31.0, encode_emcy(ANGLE, 0))])
        if isinstance(o, EmergencyReceived)
    ]
    assert reset.emergency.is_reset
    assert reset.repeats == 29
    # A reset when none is active says nothing new either.
    again = _outputs(reducer, [(32.0 + k, encode_emcy(ANGLE, 0)) for k in range(5)])
    assert not [o for o in again if isinstance(o, EmergencyReceived)]
    # Another error is news.
    other = _outputs(reducer, [(40.0, encode_emcy(ANGLE, 0x5000, 0x01))])
    assert [o.emergency.error_code for o in other if isinstance(o, EmergencyReceived)] == [0x5000]
    # A boot-up forgets it: the same error after a reboot is announced again.
    _outputs(reducer, [(41.0, encode_heartbeat(ANGLE, NmtState.BOOT_UP))])
    rebooted = _outputs(reducer, [(42.0, encode_emcy(ANGLE, 0x5000, 0x01))])
    assert len([o for o in rebooted if isinstance(o, EmergencyReceived)]) == 1


def test_an_emcy_of_an_unconfigured_node_is_only_counted(config: RodfeedConfig) -> None:
    reducer = CanReducer(config.can, config.sensors)
    reducer.start(0.0)
    for node in (LIFT, 0x12, ANGLE):
        reducer.step(encode_tpdo(node, 100), 0.01)
    before = reducer.snapshot(0.05)
    frames = [
        (0.01 + k * 1e-5, Frame(0x080 + node, bytes([0x10, 0x42, 0x09, 0, 0, 0, 0, 0])))
        for k, node in enumerate(list(range(0x14, 0x80)) * 20)
    ]
    assert _outputs(reducer, frames) == []
    assert reducer.snapshot(0.05) == before
    assert reducer.frames["unrelated"] == len(frames)
    assert reducer.frames["emcy"] == 0


async def _flood(system: System, frame: Frame, per_s: float, seconds: float) -> int:
    """Send `frame` at `per_s` for `seconds`, in batches every 10 ms; how many went out."""
    sent = 0
    loop = asyncio.get_running_loop()
    start = loop.time()
    while (elapsed := loop.time() - start) < seconds:
        due = int(elapsed * per_s) - sent
        for _ in range(due):
            await system.rig_port.send(frame)
        sent += max(0, due)
        await asyncio.sleep(0.01)
    return sent


def _count_state_publishes(system: System) -> list[int]:
    counter = [0]
    publish = system.gateway.publisher.state

    def counted(*args: Any, **kwargs: Any) -> None:
        counter[0] += 1
        publish(*args, **kwargs)

    system.gateway.publisher.state = counted  # type: ignore[method-assign]
    return counter


@pytest.mark.timeout(60)
async def test_an_emcy_flood_is_two_events_and_feeds_go_on(tmp_path: Path, model: Path) -> None:
    async with running_system(tmp_path, model=model) as system:
        states = _count_state_publishes(system)
        layout = system.gateway.reducer.layout
        flood = asyncio.create_task(
            _flood(system, encode_emcy(LIFT, 0, layout=layout), 2000.0, 1.5)
        )
        await wait_for(lambda: bool(system.events_of("emergency-flood")), 3.0, "the flood")
        # A flood of resets refuses nothing: feeds are served through it.
        assert await system.feed() == [0x00, 0x01, 0x02]
        sent = await flood
        assert sent > 2000
        # Over once within bounds for traffic_clear_ms (5 s).
        await wait_for(lambda: len(system.events_of("emergency-flood")) == 2, 10.0, "its end")
        start, end = system.events_of("emergency-flood")
        assert (start["sensor"], start["node"], start["active"]) == ("lift", LIFT, True)
        assert end["active"] is False
        assert end["frames"] == sent
        assert system.events_of("emergency") == []
        # State publishes: the feed's and the periodic ones, none per frame.
        assert states[0] < 100, states[0]
        assert system.gateway.reducer.frames["emcy"] == sent


def test_a_flood_with_an_error_in_it_refuses_until_it_is_over(config: RodfeedConfig) -> None:
    can = CanConfig(traffic_clear_ms=1000.0)
    reducer = CanReducer(can, config.sensors)
    reducer.start(0.0)
    t_s = 0.0
    out: list[Any] = []
    for k in range(3000):  # raise and reset, alternating, 5000 a second
        t_s = 1.0 + k / 5000
        frame = encode_emcy(ANGLE, 0x4210 if k % 2 == 0 else 0, 0x09 if k % 2 == 0 else 0)
        out += reducer.step(frame, t_s)
        if k % 100 == 0:
            for node in (LIFT, 0x12, ANGLE):
                reducer.step(encode_tpdo(node, 100), t_s)
        if k > 20:
            reading = reducer.snapshot(t_s).angle
            assert reading.health.value == "emergency", (k, reading.detail)
    floods = [o for o in out if isinstance(o, can_reducer.EmergencyFlood)]
    assert [f.active for f in floods] == [True]
    assert len([o for o in out if isinstance(o, EmergencyReceived)]) <= 10
    refusal = reducer.snapshot(t_s).refusal()
    assert refusal is not None
    assert refusal.outcome == 0x81
    assert refusal.name == "sensor_emergency"
    assert "EMCY flood" in refusal.message
    assert "0x4210" in refusal.message
    # Quiet: the PDOs go on, no EMCY; refused within traffic_clear_ms, then the end.
    end: list[Any] = []
    for k in range(1, 100):
        now_s = t_s + k * 0.02
        for node in (LIFT, 0x12, ANGLE):
            end += reducer.step(encode_tpdo(node, 100), now_s)
        health = reducer.snapshot(now_s).angle.health.value
        assert health == ("emergency" if now_s - t_s < 1.0 else "ok"), (now_s - t_s, health)
    (over,) = [o for o in end if isinstance(o, can_reducer.EmergencyFlood)]
    assert over.active is False
    assert over.frames >= 3000 - 20
    # Its last EMCY was a reset: what the flood hid is said, so a dashboard is not left
    # showing an error the node cleared.
    changes = [o for o in out + end if isinstance(o, EmergencyReceived)]
    assert changes[-1].emergency.is_reset
