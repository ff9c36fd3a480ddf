"""Status telegram of interfaces §5: expected bytes built by hand at the spec's offsets."""

from __future__ import annotations

import dataclasses
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.efort import RobotProtocolError
from drivers.efort.telegram import (
    Pose,
    RobotMode,
    RobotStatus,
    decode_status_reply,
    decode_status_request,
    encode_status_reply,
    encode_status_request,
    interlock_reason,
)
from tests.support.robot_links import HEAD16, POSE_F32, TAIL16, f32, hand_request


def hand_reply() -> bytearray:
    """A 788-byte reply with a distinct value in every field, offsets straight from §5."""
    b = bytearray(788)
    b[0:16] = HEAD16
    struct.pack_into("<H", b, 16, 788)
    struct.pack_into("<H", b, 18, 1001)
    struct.pack_into("<H", b, 20, 4242)
    b[22:30] = bytes([1, 1, 1, 1, 1, 0, 1, 0])
    struct.pack_into("<H", b, 30, 3)
    struct.pack_into("<H", b, 32, 75)
    for i in range(32):
        b[34 + i] = i % 2
        b[66 + i] = (i + 1) % 2
        struct.pack_into("<i", b, 100 + 4 * i, 1000 + i)
        struct.pack_into("<i", b, 228 + 4 * i, -2000 - i)
    b[356 : 356 + 7] = b"PROJ_01"
    b[388 : 388 + 6] = b"FEED_A"
    b[420 : 420 + 14] = b"E1042 overload"
    for i in range(7):
        struct.pack_into("<f", b, 548 + 4 * i, 10.5 + i)
        struct.pack_into("<f", b, 600 + 4 * i, 0.25 * i)
        struct.pack_into("<f", b, 628 + 4 * i, -0.5 * i)
        struct.pack_into("<f", b, 656 + 4 * i, 2.0 * i)
        struct.pack_into("<f", b, 684 + 4 * i, -3.0 - i)
        struct.pack_into("<i", b, 712 + 4 * i, 7 * i - 3)
        struct.pack_into("<i", b, 740 + 4 * i, 100_000 + i)
    struct.pack_into("<6f", b, 576, 1234.5, -250.25, 3000.0, 90.0, -45.5, 179.75)
    struct.pack_into("<i", b, 768, 987_654)
    b[772:788] = TAIL16
    return b


def test_request_matches_hand_built_bytes() -> None:
    assert encode_status_request(0) == hand_request(0)
    assert encode_status_request(0xBEEF) == hand_request(0xBEEF)
    req = encode_status_request(513)
    assert len(req) == 38
    assert req[20:22] == b"\x01\x02"  # little-endian 0x0201


@given(st.integers(0, 0xFFFF))
def test_request_any_heartbeat(heartbeat: int) -> None:
    assert encode_status_request(heartbeat) == hand_request(heartbeat)
    assert decode_status_request(hand_request(heartbeat)) == heartbeat


@pytest.mark.parametrize("heartbeat", [-1, 0x10000])
def test_request_rejects_heartbeat_out_of_range(heartbeat: int) -> None:
    with pytest.raises(ValueError, match="uint16"):
        encode_status_request(heartbeat)


def test_decode_hand_built_reply_field_by_field() -> None:
    s = decode_status_reply(bytes(hand_reply()))
    assert s.heartbeat == 4242
    assert (s.alarm_active, s.estop_clear, s.authority_held, s.servo_enabled) == (
        True,
        True,
        True,
        True,
    )
    assert (s.axes_moving, s.program_running, s.program_loaded, s.program_paused) == (
        True,
        False,
        True,
        False,
    )
    assert s.mode is RobotMode.REMOTE
    assert s.speed_override_pct == 75
    assert s.digital_outputs == tuple(i % 2 for i in range(32))
    assert s.digital_inputs == tuple((i + 1) % 2 for i in range(32))
    assert s.int_outputs == tuple(1000 + i for i in range(32))
    assert s.int_inputs == tuple(-2000 - i for i in range(32))
    assert (s.project_name, s.program_name, s.error_text) == ("PROJ_01", "FEED_A", "E1042 overload")
    assert s.joint_positions == tuple(10.5 + i for i in range(7))
    assert s.joint_speeds == tuple(0.25 * i for i in range(7))
    assert s.joint_accelerations == tuple(-0.5 * i for i in range(7))
    assert s.joint_jerks == tuple(2.0 * i for i in range(7))
    assert s.joint_torques == tuple(-3.0 - i for i in range(7))
    assert s.direction_counts == tuple(7 * i - 3 for i in range(7))
    assert s.axis_run_times == tuple(100_000 + i for i in range(7))
    assert s.device_run_time == 987_654
    assert s.pose == Pose(1234.5, -250.25, 3000.0, 90.0, -45.5, 179.75)
    assert (s.x_mm, s.c_deg) == (1234.5, 179.75)


def test_encode_reply_places_every_field_at_its_spec_offset() -> None:
    decoded = decode_status_reply(bytes(hand_reply()))
    # Round-trip through the encoder must give back exactly the hand-built bytes.
    assert encode_status_reply(decoded, 4242) == bytes(hand_reply())


def test_encode_reply_spot_checks_by_offset() -> None:
    status = RobotStatus(
        estop_clear=True,
        servo_enabled=True,
        mode=RobotMode.AUTOMATIC,
        x_mm=-1.5,
        c_deg=33.0,
        device_run_time=-7,
        error_text="X",
    )
    b = encode_status_reply(status, 7)
    assert len(b) == 788
    assert b[0:16] == HEAD16
    assert b[772:788] == TAIL16
    assert struct.unpack_from("<HHH", b, 16) == (788, 1001, 7)
    assert b[22:30] == bytes([0, 1, 0, 1, 0, 0, 0, 0])
    assert struct.unpack_from("<H", b, 30) == (2,)
    assert struct.unpack_from("<f", b, 576) == (-1.5,)
    assert struct.unpack_from("<f", b, 596) == (33.0,)
    assert struct.unpack_from("<i", b, 768) == (-7,)
    assert b[420:422] == b"X\0"
    assert b[98:100] == b"\0\0"


@pytest.mark.parametrize(
    ("offset", "value"),
    [(0, b"X"), (772, b"Y"), (16, b"\x13"), (18, b"\xe8\x04")],
    ids=["head", "tail", "length", "command"],
)
def test_decode_rejects_broken_markers_and_fields(offset: int, value: bytes) -> None:
    b = hand_reply()
    b[offset : offset + len(value)] = value
    with pytest.raises(RobotProtocolError):
        decode_status_reply(bytes(b))


@pytest.mark.parametrize("length", [0, 38, 787, 789])
def test_decode_rejects_wrong_length(length: int) -> None:
    data = bytes(hand_reply()) + b"\0" if length == 789 else bytes(hand_reply())[:length]
    with pytest.raises(RobotProtocolError, match="788"):
        decode_status_reply(data)


@pytest.mark.parametrize("mode", [0, 4, 0xFFFF])
def test_decode_rejects_unknown_mode(mode: int) -> None:
    b = hand_reply()
    struct.pack_into("<H", b, 30, mode)
    with pytest.raises(RobotProtocolError, match="mode"):
        decode_status_reply(bytes(b))


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("index", range(6), ids=list("XYZABC"))
def test_decode_rejects_a_non_finite_pose(index: int, value: float) -> None:
    # No controller sends one: it is corruption, and must never be taught or compared.
    b = hand_reply()
    struct.pack_into("<f", b, 576 + 4 * index, value)
    with pytest.raises(RobotProtocolError, match="pose"):
        decode_status_reply(bytes(b))


def test_decode_accepts_an_absurd_but_finite_pose() -> None:
    # Plausibility (1e30 mm) is the teaching code's business, not the codec's.
    b = hand_reply()
    struct.pack_into("<f", b, 576, 1e30)
    assert decode_status_reply(bytes(b)).x_mm == pytest.approx(1e30, rel=1e-6)


def test_safety_flags_are_read_conservatively() -> None:
    b = hand_reply()
    b[22] = 5  # any non-zero alarm byte is an alarm
    b[23] = 2  # only 1 means "no e-stop"
    b[25] = 255  # only 1 means "servo enabled"
    s = decode_status_reply(bytes(b))
    assert s.alarm_active
    assert not s.estop_clear
    assert not s.servo_enabled


@pytest.mark.parametrize("bad", [b"\x00\x01\x00", b"Massage"])
def test_decode_request_rejects_malformed(bad: bytes) -> None:
    req = bytearray(hand_request(1))
    req[0 : len(bad)] = bad
    with pytest.raises(RobotProtocolError):
        decode_status_request(bytes(req))
    with pytest.raises(RobotProtocolError):
        decode_status_request(hand_request(1)[:37])


def test_encode_reply_rejects_values_that_do_not_fit() -> None:
    with pytest.raises(ValueError, match="fit"):
        encode_status_reply(RobotStatus(speed_override_pct=70_000), 0)
    with pytest.raises(ValueError, match="ASCII"):
        encode_status_reply(RobotStatus(program_name="x" * 33), 0)


def test_status_rejects_wrong_array_lengths() -> None:
    with pytest.raises(ValueError, match="joint_positions"):
        RobotStatus(joint_positions=(0.0,) * 6)


GOOD = RobotStatus(estop_clear=True, servo_enabled=True, mode=RobotMode.REMOTE)


def test_interlock_none_when_ready() -> None:
    assert interlock_reason(GOOD) is None
    assert interlock_reason(dataclasses.replace(GOOD, mode=RobotMode.AUTOMATIC)) is None
    assert GOOD.interlock_reason() is None


@pytest.mark.parametrize(
    ("change", "word"),
    [
        ({"estop_clear": False}, "emergency stop"),
        ({"alarm_active": True, "error_text": "E77 collision"}, "E77 collision"),
        ({"alarm_active": True}, "alarm"),
        ({"servo_enabled": False}, "servo"),
        ({"mode": RobotMode.MANUAL}, "manual"),
    ],
)
def test_interlock_reasons(change: dict[str, object], word: str) -> None:
    reason = interlock_reason(dataclasses.replace(GOOD, **change))  # type: ignore[arg-type]
    assert reason is not None
    assert word in reason


u8s = st.lists(st.integers(0, 255), min_size=32, max_size=32).map(tuple)
i32 = st.integers(-(2**31), 2**31 - 1)
i32s = lambda n: st.lists(i32, min_size=n, max_size=n).map(tuple)  # noqa: E731
f32s = st.lists(f32, min_size=7, max_size=7).map(tuple)
text = lambda n: st.text(  # noqa: E731
    alphabet=st.characters(min_codepoint=1, max_codepoint=127), max_size=n
)

statuses = st.builds(
    RobotStatus,
    heartbeat=st.integers(0, 0xFFFF),
    alarm_active=st.booleans(),
    estop_clear=st.booleans(),
    authority_held=st.booleans(),
    servo_enabled=st.booleans(),
    axes_moving=st.booleans(),
    program_running=st.booleans(),
    program_loaded=st.booleans(),
    program_paused=st.booleans(),
    mode=st.sampled_from(RobotMode),
    speed_override_pct=st.integers(0, 0xFFFF),
    digital_outputs=u8s,
    digital_inputs=u8s,
    int_outputs=i32s(32),
    int_inputs=i32s(32),
    project_name=text(32),
    program_name=text(32),
    error_text=text(128),
    joint_positions=f32s,
    **POSE_F32,
    joint_speeds=f32s,
    joint_accelerations=f32s,
    joint_jerks=f32s,
    joint_torques=f32s,
    direction_counts=i32s(7),
    axis_run_times=i32s(7),
    device_run_time=i32,
)


@settings(max_examples=150)
@given(statuses)
def test_reply_round_trip(status: RobotStatus) -> None:
    data = encode_status_reply(status, status.heartbeat)
    assert len(data) == 788
    assert decode_status_reply(data) == status
