"""Interfaces §14 for frames that are none of ours, and for ours with any content.

* Any frame from an id that is no configured node's and not the PLC's (any 11-bit or
  29-bit id, 0 to 8 bytes, remote or error flags, any data), mixed into any traffic of
  the rig, is to the CAN side only the passing of time: every sensor's value and health,
  every feed decision and everything sent are what they are without it; an error frame
  may change the bus state, nothing else
  (`test_frames_of_other_ids_change_nothing_but_time`).
* Frames on the configured ids with any content never raise, in the reducer or in a
  decision made from what it holds (`test_our_ids_with_any_content_never_raise`).

The reducer is what both the live gateway and `rodfeed replay` drive
(tests/drivers/can/test_one_reducer.py), so this holds for both.
"""

from __future__ import annotations

from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from config import RodfeedConfig
from drivers.can.canopen_frames import NmtState, encode_emcy, encode_heartbeat, encode_tpdo
from drivers.can.frames import CanLayout, Frame
from drivers.can.plc_frames import PlcCommand, encode_plc_request
from drivers.can.reducer import BusChanged, CanReducer, Serve
from gateway.service.feed import FeedPlanner
from tests.envelope import envelope

LAYOUT = CanLayout()
NODES = (0x11, 0x12, 0x13)
OURS = frozenset(LAYOUT.routes)
COUNTS = {0x11: 3105, 0x12: 2482, 0x13: 290}  # 150 mm, 120 mm, 25°: inside the range


@st.composite
def rig_traffic(draw: st.DrawFn) -> list[Frame]:
    """What the rig's own nodes and PLC might send: PDOs walking or jumping, heartbeats
    in any state, EMCYs raised and reset, requests, retransmissions and aborts."""
    t_s = 1_700_000_000.0
    counts = dict(COUNTS)
    frames = [encode_heartbeat(node, NmtState.OPERATIONAL, LAYOUT, t_s) for node in NODES]
    for _ in range(draw(st.integers(1, 40))):
        t_s += draw(st.sampled_from([0.0, 0.001, 0.007, 0.02, 0.02, 0.02, 0.3, 1.1]))
        kind = draw(st.sampled_from(["pdo", "pdo", "pdo", "heartbeat", "emcy", "request"]))
        node = draw(st.sampled_from(NODES))
        if kind == "pdo":
            counts[node] += draw(st.sampled_from([0, 0, 1, -1, 4, -9, 3000]))
            for each in NODES:
                frames.append(encode_tpdo(each, counts[each], LAYOUT, t_s))
        elif kind == "heartbeat":
            state = draw(st.sampled_from(list(NmtState)))
            frames.append(encode_heartbeat(node, state, LAYOUT, t_s))
        elif kind == "emcy":
            code = draw(st.sampled_from([0, 0x4210, 0x5000]))
            frames.append(encode_emcy(node, code, 1 if code else 0, timestamp_s=t_s))
        else:
            command = draw(st.sampled_from(list(PlcCommand)))
            sequence = draw(st.integers(0, 3))
            frames.append(encode_plc_request(command, sequence, sequence, LAYOUT, t_s))
    return frames


def foreign_ids() -> st.SearchStrategy[tuple[int, bool]]:
    """(id, extended): 11-bit ids of nobody configured (other nodes' EMCY, PDOs, SDO,
    heartbeats; SYNC, TIME; anything) and any 29-bit id, ours as low bits included."""
    other_nodes = [n for n in range(1, 128) if n not in NODES]
    standard = st.one_of(
        st.builds(
            lambda base, node: base + node,
            st.sampled_from([0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x600, 0x700]),
            st.sampled_from(other_nodes),
        ),
        st.integers(0, 0x7FF),
    ).filter(lambda i: i not in OURS)
    extended = st.one_of(st.sampled_from(sorted(OURS)), st.integers(0, 2**29 - 1))
    return st.one_of(
        st.tuples(standard, st.just(False)),
        st.tuples(extended, st.just(True)),
    )


@st.composite
def mixed(draw: st.DrawFn) -> tuple[list[Frame], list[bool]]:
    """The rig's traffic with foreign frames in between: frames, and which are foreign."""
    frames = draw(rig_traffic())
    foreign = [False] * len(frames)
    inserts = draw(
        st.lists(
            st.tuples(
                st.integers(1, len(frames)),
                foreign_ids(),
                st.binary(max_size=8),
                st.sampled_from(["data"] * 6 + ["remote", "error"]),
            ),
            max_size=40,
        )
    )
    for at, (can_id, extended), data, flag in sorted(inserts, key=lambda i: -i[0]):
        error = flag == "error"
        frame = Frame(
            can_id,
            data,
            frames[at - 1].timestamp_s,
            is_error_frame=error,
            is_remote=flag == "remote",
            is_extended_id=extended and not error,
        )
        frames.insert(at, frame)
        foreign.insert(at, True)
    return frames, foreign


def _planner(config: RodfeedConfig) -> FeedPlanner:
    return FeedPlanner.from_config(config, None, allow_uncompensated=True)


def _decided(planner: FeedPlanner, reducer: CanReducer, now_s: float) -> tuple[Any, ...]:
    decision = planner.decide(reducer.snapshot(now_s))
    target = None if decision.target is None else tuple(decision.target)
    return decision.reason, decision.message, target


@envelope(examples=150)
@given(case=mixed(), device_management=st.booleans())
def test_frames_of_other_ids_change_nothing_but_time(
    config: RodfeedConfig, case: tuple[list[Frame], list[bool]], device_management: bool
) -> None:
    frames, foreign = case
    planner = _planner(config)
    clean = CanReducer(config.can, config.sensors, device_management=device_management)
    mixed_in = CanReducer(config.can, config.sensors, device_management=device_management)
    start_s = frames[0].timestamp_s
    assert clean.start(start_s) == mixed_in.start(start_s)
    for frame, theirs in zip(frames, foreign, strict=True):
        now_s = frame.timestamp_s
        got = mixed_in.step(frame, now_s)
        if theirs:
            # Only what time alone brings (NMT starts due now), and for an error frame
            # the bus state.
            assert [o for o in got if not isinstance(o, BusChanged)] == clean.tick(now_s), frame
            assert not any(isinstance(o, BusChanged) for o in got) or frame.is_error_frame
        else:
            want = clean.step(frame, now_s)
            assert got == want, frame
            if any(isinstance(o, Serve) for o in got):
                assert _decided(planner, mixed_in, now_s) == _decided(planner, clean, now_s)
        assert mixed_in.snapshot(now_s) == clean.snapshot(now_s), frame
    assert mixed_in.frames["unrelated"] + mixed_in.frames["error"] >= sum(foreign)


@st.composite
def our_ids_any_content(draw: st.DrawFn) -> list[Frame]:
    t_s = 1_700_000_000.0
    frames = []
    for _ in range(draw(st.integers(1, 80))):
        t_s += draw(st.sampled_from([0.0, 0.001, 0.02, 0.5]))
        frames.append(
            Frame(
                draw(st.sampled_from(sorted(OURS))),
                draw(st.binary(max_size=8)),
                t_s,
                is_error_frame=draw(st.integers(0, 19)) == 0,
                is_remote=draw(st.integers(0, 4)) == 0,
                is_extended_id=draw(st.integers(0, 9)) == 0,
            )
        )
    return frames


@envelope(examples=100)
@given(frames=our_ids_any_content(), device_management=st.booleans())
def test_our_ids_with_any_content_never_raise(
    config: RodfeedConfig, frames: list[Frame], device_management: bool
) -> None:
    planner = _planner(config)
    reducer = CanReducer(config.can, config.sensors, device_management=device_management)
    reducer.start(frames[0].timestamp_s)
    for frame in frames:
        for output in reducer.step(frame, frame.timestamp_s):
            if isinstance(output, Serve):
                decision = planner.decide(reducer.snapshot(frame.timestamp_s))
                assert decision.refused or decision.target is not None
        snapshot = reducer.snapshot(frame.timestamp_s)
        refusal = snapshot.refusal()
        assert refusal is None or (refusal.outcome in (0x81, 0x85) and refusal.message)
    reducer.tick(frames[-1].timestamp_s + 10.0)
    assert sum(reducer.frames.values()) == len(frames)
