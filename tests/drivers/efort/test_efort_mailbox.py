"""Target mailbox of interfaces §5: register layout by hand, and the handshake against the
fake robot with every fault. Registers are checked with a raw pymodbus client and `struct`,
never with the driver's own codec."""

from __future__ import annotations

import asyncio
import math
import struct
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.exceptions import ConnectionException

from config.links import RobotConfig
from drivers.efort import (
    ArrivalTimeout,
    HandshakeTimeout,
    RobotConnectError,
    RobotLinkError,
    RobotNotReady,
    RobotProgramError,
    RobotProtocolError,
    TargetUnacknowledged,
    UnsafeTarget,
)
from drivers.efort.fake_robot import (
    DEFAULT_HOME,
    ERROR_NOT_READY,
    FakeRobot,
    Faults,
)
from drivers.efort.mailbox import MailboxClient
from drivers.efort.registers import (
    Command,
    MailboxReply,
    ProgramState,
    decode_reply_registers,
    decode_target_registers,
    encode_reply_registers,
    encode_target_registers,
    next_sequence,
    pose_error,
)
from drivers.efort.status_client import StatusClient
from drivers.efort.telegram import Pose
from tests.support import deadline
from tests.support.robot_links import fake_robot_config

POSE = Pose(1234.5, -250.25, 3000.0, 90.0, -45.5, 179.75)
NEAR_HOME = Pose(850.0, 20.0, 1180.0, 5.0, 85.0, -5.0)


# Each test of one link on loopback within the link's deadline.
pytestmark = pytest.mark.timeout(deadline.LINK_DEADLINE_S)


def words(value: float) -> tuple[int, int]:
    """High word, low word of a big-endian float32, by hand."""
    high, low = struct.unpack(">HH", struct.pack(">f", value))
    return high, low


# -- pure codec ----------------------------------------------------------------------


def test_target_registers_layout_high_first() -> None:
    regs = encode_target_registers(POSE, 0x00A5, Command.FEED)
    assert len(regs) == 14
    expected: list[int] = []
    for v in (1234.5, -250.25, 3000.0, 90.0, -45.5, 179.75):
        expected.extend(words(v))
    assert regs[:12] == expected
    # 1234.5 = 0x449A5000: literal words, independent of struct
    assert regs[0:2] == [0x449A, 0x5000]
    assert regs[12] == 0x00A5
    assert regs[13] == 1


def test_target_registers_layout_low_first_and_unload() -> None:
    regs = encode_target_registers(POSE, 0, Command.UNLOAD, "low_first")
    assert regs[0:2] == [0x5000, 0x449A]
    high, low = words(-45.5)
    assert regs[8:10] == [low, high]
    assert regs[13] == 2


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), 1e39])
def test_target_refuses_unsendable_floats(bad: float) -> None:
    with pytest.raises(ValueError, match="float32"):
        encode_target_registers(Pose(0, 0, bad, 0, 0, 0), 0, Command.FEED)


def test_target_refuses_bad_flags() -> None:
    with pytest.raises(ValueError, match="uint16"):
        encode_target_registers(POSE, 0x10000, Command.FEED)


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@given(
    st.builds(Pose, f32, f32, f32, f32, f32, f32),
    st.integers(0, 0xFFFF),
    st.sampled_from(Command),
    st.sampled_from(["high_first", "low_first"]),
)
def test_target_round_trip(pose: Pose, flags: int, command: Command, order: Any) -> None:
    target = decode_target_registers(encode_target_registers(pose, flags, command, order), order)
    assert target.pose == pose
    assert (target.flags, target.command) == (flags, int(command))


@given(st.integers(0, 0xFFFF), st.sampled_from(ProgramState), st.integers(0, 0xFFFF))
def test_reply_round_trip(ack: int, state: ProgramState, code: int) -> None:
    reply = MailboxReply(ack, state, code)
    assert encode_reply_registers(reply) == [ack, int(state), code]
    assert decode_reply_registers([ack, int(state), code]) == reply


def test_reply_rejects_unknown_state_and_length() -> None:
    assert decode_reply_registers([5, 2, 0]).state is ProgramState.ARRIVED
    with pytest.raises(RobotProtocolError, match="state"):
        decode_reply_registers([5, 4, 0])
    with pytest.raises(RobotProtocolError):
        decode_reply_registers([5, 2])


def test_sequence_wraps() -> None:
    assert next_sequence(0) == 1
    assert next_sequence(0xFFFF) == 0


def test_pose_error_compares_rotations_not_triplets() -> None:
    # At B = 0 only A + C matters: (30, 0, -30) is the identity rotation.
    mm, deg = pose_error(Pose(0, 0, 0, 30, 0, -30), Pose(3, 4, 0, 0, 0, 0))
    assert mm == pytest.approx(5.0)
    assert deg == pytest.approx(0.0, abs=1e-6)
    _, deg = pose_error(Pose(0, 0, 0, 0, 90, 0), Pose(0, 0, 0, 0, 92, 0))
    assert deg == pytest.approx(2.0)


# -- against the fake robot ----------------------------------------------------------


@dataclass
class StubStatus:
    """A StatusView with fixed answers (to bypass or force interlocks)."""

    reason: str | None = None
    pose: Pose | None = None

    def interlock_reason(self) -> str | None:
        return self.reason

    def current_pose(self) -> Pose | None:
        return self.pose


# The handshake's timings of these tests, on top of tests/support/robot_links.py's LOOPBACK.
TIMINGS: dict[str, Any] = {
    "status_timeout_ms": 300.0,
    "acknowledge_timeout_ms": 500.0,
    "arrival_timeout_ms": 3000.0,
    "poll_period_ms": 5.0,
    "reconnect_max_ms": 200.0,
}


def config_for(robot: FakeRobot, **overrides: Any) -> RobotConfig:
    return fake_robot_config(robot, **(TIMINGS | overrides))


async def raw_registers(robot: FakeRobot, address: int, count: int) -> list[int]:
    client = AsyncModbusTcpClient("127.0.0.1", port=robot.modbus_port, reconnect_delay=0)
    assert await client.connect()
    try:
        pdu = await client.read_holding_registers(address, count=count, device_id=1)
        assert not pdu.isError()
        return list(pdu.registers)
    finally:
        client.close()


async def until(predicate: Callable[[], bool], timeout_s: float = 2.0) -> None:
    await deadline.eventually(predicate, timeout_s, "condition")


async def with_robot(
    body: Callable[[FakeRobot], Awaitable[None]], faults: Faults | None = None, **kwargs: Any
) -> None:
    async with FakeRobot(faults=faults, **kwargs) as robot:
        await body(robot)


async def test_feed_handshake_writes_the_spec_registers_and_arrives() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, configuration_flags=0x0102)
        async with StatusClient(cfg) as status, MailboxClient(cfg, status) as mailbox:
            await status.wait_for_status(2.0)
            assert await mailbox.send_target(NEAR_HOME, Command.FEED, 7) == "accepted"
            # One write of registers 0-13, then a second write of register 14 alone.
            assert robot.modbus_writes == [(0, 14), (14, 1)]
            regs = await raw_registers(robot, 0, 23)
            expected: list[int] = []
            for v in (850.0, 20.0, 1180.0, 5.0, 85.0, -5.0):
                expected.extend(words(v))
            assert regs[0:12] == expected
            assert regs[12:15] == [0x0102, 1, 7]
            assert regs[20] == 7
            arrived = await mailbox.wait_arrival(7)
            assert pose_error(NEAR_HOME, arrived)[0] < 1.0
            assert robot.program_state is ProgramState.ARRIVED
            assert (await raw_registers(robot, 20, 3))[:2] == [7, 2]
            assert [(t.sequence, t.command, t.flags) for t in robot.received] == [(7, 1, 0x0102)]
            assert robot.received[0].pose == NEAR_HOME
            assert mailbox.pending_sequence is None

    await with_robot(body)


async def test_base_register_and_low_word_first() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, mailbox_base_register=100, word_order="low_first")
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            await mailbox.send_target(POSE, Command.UNLOAD, 1)
        regs = await raw_registers(robot, 100, 15)
        high, low = words(1234.5)
        assert regs[0:2] == [low, high]
        assert regs[13:15] == [2, 1]
        assert robot.received[0].pose == POSE

    await with_robot(body, base_register=100, word_order="low_first")


async def test_two_feeds_in_a_row_and_same_sequence_is_refused() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            await mailbox.send_target(NEAR_HOME, Command.FEED, 1)
            await until(lambda: robot.program_state is ProgramState.ARRIVED)
            with pytest.raises(ValueError, match="already in register 14"):
                await mailbox.send_target(DEFAULT_HOME, Command.FEED, 1)
            await mailbox.send_target(DEFAULT_HOME, Command.UNLOAD, 2)
            assert [t.sequence for t in robot.received] == [1, 2]

    await with_robot(body)


async def test_restarted_client_learns_the_robots_sequence() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            await mailbox.send_target(NEAR_HOME, Command.FEED, 41)
        async with MailboxClient(cfg, StubStatus()) as fresh:
            await fresh.connect()
            assert fresh.last_sequence == 41
            with pytest.raises(ValueError, match="41"):
                await fresh.send_target(NEAR_HOME, Command.FEED, 41)

    await with_robot(body)


async def test_refused_connection_is_a_link_error_and_the_next_call_reconnects() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            with pytest.raises(RobotConnectError) as info:
                await mailbox.send_target(NEAR_HOME, Command.FEED, 1)
            assert isinstance(info.value, RobotLinkError)
            assert not mailbox.connected
            assert robot.received == []
            await robot.set_faults(refuse_modbus=False)
            assert await mailbox.send_target(NEAR_HOME, Command.FEED, 1) == "accepted"
            assert mailbox.connected

    await with_robot(body, Faults(refuse_modbus=True))


async def test_link_dropped_mid_handshake_never_leads_to_a_second_target() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            with pytest.raises(RobotLinkError):
                await mailbox.send_target(NEAR_HOME, Command.FEED, 5)
            assert mailbox.pending_sequence == 5
            await robot.set_faults(drop_mid_handshake=False)
            with pytest.raises(TargetUnacknowledged, match="sequence 5"):
                await mailbox.send_target(DEFAULT_HOME, Command.UNLOAD, 6)
            assert mailbox.connected  # it did reconnect to check
            # Nothing beyond the first target reached the robot.
            assert [t.sequence for t in robot.received] == [5]
            regs = await raw_registers(robot, 0, 15)
            assert regs[0:2] == list(words(850.0))
            assert regs[13:15] == [1, 5]
            assert robot.modbus_writes == [(0, 14), (14, 1)]
            # The explicit way out, once someone has confirmed the robot is idle.
            mailbox.abandon_pending()
            assert await mailbox.send_target(DEFAULT_HOME, Command.UNLOAD, 6) == "accepted"
            assert [t.sequence for t in robot.received] == [5, 6]

    await with_robot(body, Faults(drop_mid_handshake=True))


async def test_never_acknowledged_is_a_handshake_timeout_and_blocks_new_targets() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, acknowledge_timeout_ms=300.0)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            started = time.monotonic()
            with pytest.raises(HandshakeTimeout) as info:
                await mailbox.send_target(NEAR_HOME, Command.FEED, 9)
            assert 0.25 <= time.monotonic() - started < 1.5
            assert info.value.sequence == 9
            with pytest.raises(TargetUnacknowledged):
                await mailbox.send_target(NEAR_HOME, Command.FEED, 10)
            assert [t.sequence for t in robot.received] == [9]
            assert robot.modbus_writes == [(0, 14), (14, 1)]

    await with_robot(body, Faults(never_acknowledge=True))


async def test_slow_acknowledgement_times_out_then_is_picked_up_later() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, acknowledge_timeout_ms=150.0)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            with pytest.raises(HandshakeTimeout):
                await mailbox.send_target(NEAR_HOME, Command.FEED, 3)
            assert robot.acknowledged_sequence == 0
            await until(lambda: robot.acknowledged_sequence == 3)
            robot.faults.acknowledge_delay_ms = 0.0
            # The late acknowledgement clears the pending sequence; the next target goes.
            assert await mailbox.send_target(DEFAULT_HOME, Command.FEED, 4) == "accepted"
            assert [t.sequence for t in robot.received] == [3, 4]

    await with_robot(body, Faults(acknowledge_delay_ms=400.0))


async def test_slow_acknowledgement_within_the_timeout_is_accepted() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, acknowledge_timeout_ms=1000.0)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            started = time.monotonic()
            assert await mailbox.send_target(NEAR_HOME, Command.FEED, 1) == "accepted"
            assert time.monotonic() - started >= 0.2

    await with_robot(body, Faults(acknowledge_delay_ms=200.0))


@pytest.mark.parametrize(
    ("faults", "word"),
    [
        (Faults(alarm="E1042 overload"), "E1042 overload"),
        (Faults(estop=True), "emergency stop"),
        (Faults(manual_mode=True), "manual"),
        (Faults(servo_off=True), "servo"),
        (Faults(refuse_status=True), "no status telegram"),
    ],
    ids=["alarm", "estop", "manual", "servo_off", "no_status"],
)
async def test_interlock_refuses_and_nothing_is_written_or_moves(faults: Faults, word: str) -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        async with StatusClient(cfg) as status, MailboxClient(cfg, status) as mailbox:
            await until(lambda: status.latest is not None or status.last_error is not None)
            reason = status.interlock_reason()
            assert reason is not None
            assert word in reason
            with pytest.raises(RobotNotReady) as info:
                await mailbox.send_target(NEAR_HOME, Command.FEED, 1)
            assert word in info.value.reason
            await asyncio.sleep(0.05)
            assert robot.received == []
            assert robot.modbus_writes == []
            assert await raw_registers(robot, 0, 15) == [0] * 15
            assert robot.pose == DEFAULT_HOME

    await with_robot(body, faults)


async def test_fake_refuses_to_move_when_interlocked_and_reports_program_error() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        # A status view that sees no interlock: the robot program is the last line.
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            assert await mailbox.send_target(NEAR_HOME, Command.FEED, 1) == "accepted"
            with pytest.raises(RobotProgramError) as info:
                await mailbox.wait_arrival(1)
            assert info.value.code == ERROR_NOT_READY
            await asyncio.sleep(0.05)
            assert robot.pose == DEFAULT_HOME

    await with_robot(body, Faults(estop=True))


async def test_estop_during_motion_stops_the_wait() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot)
        far = Pose(1400.0, 0.0, 1200.0, 0.0, 90.0, 0.0)
        async with StatusClient(cfg) as status, MailboxClient(cfg, status) as mailbox:
            await status.wait_for_status(2.0)
            await mailbox.send_target(far, Command.FEED, 1)
            await until(lambda: robot.pose.x_mm > 850.0)
            robot.faults.estop = True
            with pytest.raises((RobotNotReady, RobotProgramError)):
                await mailbox.wait_arrival(1)
            await asyncio.sleep(0.05)
            assert robot.pose.x_mm < 1300.0
            assert not robot.moving

    await with_robot(body, speed_mm_s=500.0)


async def test_arrival_is_confirmed_by_the_telegram_pose() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, arrival_timeout_ms=300.0)
        off = Pose(855.0, 20.0, 1180.0, 5.0, 85.0, -5.0)  # 5 mm from the target
        async with MailboxClient(cfg, StubStatus(pose=off)) as mailbox:
            await mailbox.send_target(NEAR_HOME, Command.FEED, 1)
            with pytest.raises(ArrivalTimeout, match=r"5\.000 mm"):
                await mailbox.wait_arrival(1)
        assert robot.program_state is ProgramState.ARRIVED

    await with_robot(body)


async def test_arrival_timeout_when_the_robot_is_too_slow() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, arrival_timeout_ms=200.0)
        async with StatusClient(cfg) as status, MailboxClient(cfg, status) as mailbox:
            await status.wait_for_status(2.0)
            await mailbox.send_target(Pose(1800.0, 0, 1200.0, 0, 90.0, 0), Command.FEED, 1)
            with pytest.raises(ArrivalTimeout, match="never reported arrival"):
                await mailbox.wait_arrival(1)
            assert robot.moving

    await with_robot(body, speed_mm_s=100.0)


# -- the envelope at the mailbox's edge (interfaces §14) ------------------------------


class FlakyRobot(FakeRobot):
    """A fake whose next read of one register answers a Modbus exception."""

    fail_read_of: int | None = None

    async def _on_modbus_access(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if set_values is None and address - start_address == self.fail_read_of:
            self.fail_read_of = None
            return ExcCodes.DEVICE_BUSY
        return await super()._on_modbus_access(
            function_code, start_address, address, count, current_registers, set_values
        )


async def test_a_failed_read_of_the_sequence_on_connect_is_read_again() -> None:
    async with FlakyRobot() as robot:
        # A previous gateway run left sequence 1, acknowledged and arrived.
        robot.registers[14] = robot.registers[20] = 1
        robot.registers[21] = int(ProgramState.ARRIVED)
        robot.fail_read_of = 14
        async with MailboxClient(config_for(robot), StubStatus()) as mailbox:
            with pytest.raises(RobotProtocolError, match="exception"):
                await mailbox.write_target(NEAR_HOME, Command.FEED)
            assert robot.modbus_writes == []
            # Not sequence 1 again: the robot would not act, and its old
            # acknowledgement would pass for a new one.
            assert await mailbox.send_target(NEAR_HOME, Command.FEED) == "accepted"
            assert [t.sequence for t in robot.received] == [2]


async def test_a_sequence_already_in_the_acknowledgement_register_is_never_written() -> None:
    async def body(robot: FakeRobot) -> None:
        # Register 20 ahead of 14 (a robot program restarted with stale registers): an
        # allocated 5 would look acknowledged before the robot had read the target.
        robot.registers[14], robot.registers[20] = 4, 5
        cfg = config_for(robot, acknowledge_timeout_ms=100.0)
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            with pytest.raises(RobotProtocolError, match="register 20 already holds"):
                await mailbox.write_target(NEAR_HOME, Command.FEED, 5)
            assert robot.modbus_writes == []
            with pytest.raises(HandshakeTimeout):
                await mailbox.send_target(NEAR_HOME, Command.FEED)
            assert [t.sequence for t in robot.received] == [6]
            assert mailbox.pending_sequence == 6

    await with_robot(body, Faults(never_acknowledge=True))


async def test_the_workspace_is_checked_on_the_float32_that_is_sent() -> None:
    async def body(robot: FakeRobot) -> None:
        # 850.00004 is inside this box, but as a float32 it is 850.000061, outside it.
        cfg = config_for(robot, workspace_max_mm=(850.00004, 5000.0, 5000.0))
        target = Pose(850.00004, 20.0, 1180.0, 5.0, 85.0, -5.0)
        assert struct.unpack(">f", struct.pack(">f", target.x_mm))[0] > 850.00004
        async with MailboxClient(cfg, StubStatus()) as mailbox:
            with pytest.raises(UnsafeTarget, match="outside"):
                await mailbox.write_target(target, Command.FEED)
        assert robot.modbus_writes == []

    await with_robot(body)


async def test_wait_arrival_refuses_a_sequence_it_did_not_write() -> None:
    async def body(robot: FakeRobot) -> None:
        robot.registers[14] = robot.registers[20] = 3
        robot.registers[21] = int(ProgramState.ARRIVED)
        async with MailboxClient(config_for(robot), StubStatus(pose=DEFAULT_HOME)) as mailbox:
            # No target to hold the telegram's pose against: nothing to confirm.
            with pytest.raises(ValueError, match="sequence 3"):
                await mailbox.wait_arrival(3)

    await with_robot(body)


async def test_wait_arrival_does_not_take_a_non_finite_pose() -> None:
    async def body(robot: FakeRobot) -> None:
        cfg = config_for(robot, arrival_timeout_ms=150.0)
        broken = Pose(math.nan, 20.0, 1180.0, math.inf, 85.0, -5.0)
        async with MailboxClient(cfg, StubStatus(pose=broken)) as mailbox:
            sequence = await mailbox.send_target(NEAR_HOME, Command.FEED, 1)
            assert sequence == "accepted"
            with pytest.raises(ArrivalTimeout, match="not finite"):
                await mailbox.wait_arrival(1)

    await with_robot(body, speed_mm_s=5000.0)


async def test_a_pymodbus_error_raised_at_the_call_is_translated() -> None:
    async def body(robot: FakeRobot) -> None:
        async with MailboxClient(config_for(robot), StubStatus()) as mailbox:
            await mailbox.connect()
            client = mailbox._client
            assert client is not None

            def not_connected(*args: Any, **kwargs: Any) -> Any:
                # What pymodbus does when its transport is gone: raise, not return.
                raise ConnectionException("Not connected")

            client.read_holding_registers = not_connected  # type: ignore[method-assign]
            with pytest.raises(RobotLinkError) as info:
                await mailbox.read_reply()
            assert isinstance(info.value.__cause__, ConnectionException)
            assert not mailbox.connected

    await with_robot(body)
