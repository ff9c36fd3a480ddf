"""The fake EFORT controller, checked with raw sockets and raw Modbus at the offsets of
interfaces §5, and the StatusClient against it with every status-side fault."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import random
import struct
import time
from collections.abc import Callable
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient

from config.links import RobotConfig
from drivers.efort import RobotConnectError, RobotError, RobotProtocolError, RobotTimeoutError
from drivers.efort.fake_robot import DEFAULT_HOME, FakeRobot, Faults, serve_fake_robot
from drivers.efort.mailbox import MailboxClient
from drivers.efort.registers import Command
from drivers.efort.status_client import StatusClient
from drivers.efort.telegram import Pose, RobotMode, RobotStatus, encode_status_reply
from tests.support import deadline
from tests.support.robot_links import (
    HEAD16,
    TAIL16,
    LoopbackServer,
    fake_robot_config,
    hand_request,
    loopback_config,
)

# Each test of one link on loopback within the link's deadline.
pytestmark = pytest.mark.timeout(deadline.LINK_DEADLINE_S)


async def ask(port: int, heartbeats: list[int]) -> list[bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        replies = []
        for hb in heartbeats:
            writer.write(hand_request(hb))
            replies.append(await asyncio.wait_for(reader.readexactly(788), 2.0))
        return replies
    finally:
        writer.close()


def pose_at_576(reply: bytes) -> tuple[float, ...]:
    return struct.unpack_from("<6f", reply, 576)


async def until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    await deadline.eventually(predicate, timeout_s, "condition")


# The status timings of these tests, on top of tests/support/robot_links.py's LOOPBACK.
TIMINGS: dict[str, Any] = {"status_timeout_ms": 150.0, "reconnect_max_ms": 160.0}


def config_for(robot: FakeRobot, **overrides: Any) -> RobotConfig:
    return fake_robot_config(robot, **(TIMINGS | overrides))


# -- the telegram channel, byte by byte ----------------------------------------------


async def test_reply_layout_byte_by_byte_in_the_default_state() -> None:
    async with FakeRobot() as robot:
        (reply,) = await ask(robot.status_port, [0xA55A])
    assert len(reply) == 788
    assert reply[0:16] == HEAD16
    assert reply[772:788] == TAIL16
    assert struct.unpack_from("<HHH", reply, 16) == (788, 1001, 0xA55A)
    # alarm, e-stop clear, authority, servo, moving, running, loaded, paused
    assert list(reply[22:30]) == [0, 1, 1, 1, 0, 1, 1, 0]
    assert struct.unpack_from("<H", reply, 30) == (3,)
    assert struct.unpack_from("<H", reply, 32) == (100,)
    assert pose_at_576(reply) == (800.0, 0.0, 1200.0, 0.0, 90.0, 0.0)
    assert reply[420:548] == b"\0" * 128
    assert reply[388:395] == b"MAILBOX"
    assert struct.unpack_from("<7f", reply, 548)[1] == -90.0


async def test_each_request_gets_its_heartbeat_echoed_on_one_connection() -> None:
    async with FakeRobot() as robot:
        replies = await ask(robot.status_port, [0, 1, 0xFFFF, 7])
        assert list(robot.heartbeats_seen) == [0, 1, 0xFFFF, 7]
    assert [struct.unpack_from("<H", r, 20)[0] for r in replies] == [0, 1, 0xFFFF, 7]


@pytest.mark.parametrize(
    "bad",
    [
        b"MassageHead\0\0\0\0\0" + struct.pack("<HHH", 38, 1001, 1) + TAIL16,
        HEAD16 + struct.pack("<HHH", 38, 1002, 1) + TAIL16,
        HEAD16 + struct.pack("<HHH", 40, 1001, 1) + TAIL16,
        HEAD16 + struct.pack("<HHH", 38, 1001, 1) + b"MessageTale\0\0\0\0\0",
    ],
    ids=["head", "command", "length", "tail"],
)
async def test_malformed_request_closes_the_connection(bad: bytes) -> None:
    async with FakeRobot() as robot:
        reader, writer = await asyncio.open_connection("127.0.0.1", robot.status_port)
        writer.write(bad)
        assert await asyncio.wait_for(reader.read(788), 2.0) == b""
        writer.close()
        assert robot.heartbeats_seen == type(robot.heartbeats_seen)(maxlen=1024)


@pytest.mark.parametrize(
    ("faults", "offset", "value"),
    [
        (Faults(alarm="E1042 overload"), 22, 1),
        (Faults(estop=True), 23, 0),
        (Faults(servo_off=True), 25, 0),
        (Faults(manual_mode=True), 30, 1),
    ],
    ids=["alarm", "estop", "servo_off", "manual"],
)
async def test_faults_show_in_the_telegram(faults: Faults, offset: int, value: int) -> None:
    async with FakeRobot() as robot:
        (before,) = await ask(robot.status_port, [1])
        robot.faults.__dict__.update(faults.__dict__)
        (after,) = await ask(robot.status_port, [2])
    assert before[offset] != value
    assert after[offset] == value
    if faults.alarm:
        assert after[420 : 420 + 14] == b"E1042 overload"
        assert after[434] == 0


async def test_status_delay_fault_answers_late() -> None:
    async with FakeRobot(faults=Faults(status_delay_ms=200.0)) as robot:
        started = time.monotonic()
        await ask(robot.status_port, [1])
        assert time.monotonic() - started >= 0.19


async def test_refused_listeners_refuse_and_come_back_on_the_same_ports() -> None:
    async with FakeRobot(faults=Faults(refuse_status=True, refuse_modbus=True)) as robot:
        status_port, modbus_port = robot.status_port, robot.modbus_port
        with pytest.raises(ConnectionRefusedError):
            await asyncio.open_connection("127.0.0.1", status_port)
        client = AsyncModbusTcpClient("127.0.0.1", port=modbus_port, reconnect_delay=0)
        assert not await client.connect()
        client.close()
        await robot.set_faults(refuse_status=False, refuse_modbus=False)
        assert (robot.status_port, robot.modbus_port) == (status_port, modbus_port)
        (reply,) = await ask(status_port, [3])
        assert reply[0:16] == HEAD16
        client = AsyncModbusTcpClient("127.0.0.1", port=modbus_port, reconnect_delay=0)
        assert await client.connect()
        client.close()
        # Set at runtime as a plain attribute: applied within a tick, open links dropped.
        reader, writer = await asyncio.open_connection("127.0.0.1", status_port)
        robot.faults.refuse_status = True
        assert await asyncio.wait_for(reader.read(1), 2.0) == b""
        writer.close()
        with pytest.raises(ConnectionRefusedError):
            await asyncio.open_connection("127.0.0.1", status_port)


async def test_faults_applied_twice_at_once_reopen_the_listener_once() -> None:
    # CI saw "address already in use": the tick loop applied the faults while
    # set_faults did, and the second opener lost the race for the port.
    async with FakeRobot(faults=Faults(refuse_modbus=True)) as robot:
        port = robot.modbus_port
        await asyncio.gather(
            robot.set_faults(refuse_modbus=False), robot.apply_faults(), robot.apply_faults()
        )
        assert robot.modbus_port == port
        client = AsyncModbusTcpClient("127.0.0.1", port=port, reconnect_delay=0)
        assert await client.connect()
        client.close()


# -- the robot program behind the mailbox ---------------------------------------------


def hand_target(values: tuple[float, ...], command: int) -> list[int]:
    regs: list[int] = []
    for v in values:
        regs.extend(struct.unpack(">HH", struct.pack(">f", v)))
    return [*regs, 0, command]


async def test_robot_program_moves_linearly_and_reports_live_pose() -> None:
    async with FakeRobot(speed_mm_s=500.0, speed_deg_s=90.0) as robot:
        client = AsyncModbusTcpClient("127.0.0.1", port=robot.modbus_port, reconnect_delay=0)
        assert await client.connect()
        target = (900.0, 0.0, 1200.0, 10.0, 90.0, 0.0)  # 100 mm and 10 deg: 0.2 s
        await client.write_registers(0, hand_target(target, 1), device_id=1)
        started = time.monotonic()
        await client.write_registers(14, [1], device_id=1)
        await until(lambda: robot.acknowledged_sequence == 1)
        regs = (await client.read_holding_registers(20, count=3, device_id=1)).registers
        assert list(regs) == [1, 1, 0]
        await until(lambda: robot.pose.x_mm > 810.0)
        (mid,) = await ask(robot.status_port, [1])
        assert mid[26] == 1  # axes moving
        x, _, _, a, _, _ = pose_at_576(mid)
        assert 800.0 < x < 900.0
        # Linear: the angle has covered the same fraction as the position.
        assert (a / 10.0) == pytest.approx((x - 800.0) / 100.0, abs=0.05)
        while True:
            regs = (await client.read_holding_registers(20, count=3, device_id=1)).registers
            if regs[1] == 2:
                break
            await asyncio.sleep(0.005)
        assert 0.15 <= time.monotonic() - started < 1.5
        (end,) = await ask(robot.status_port, [2])
        assert end[26] == 0
        assert pose_at_576(end) == target
        client.close()


async def test_angles_move_the_short_way_round_the_circle() -> None:
    home = Pose(800.0, 0.0, 1200.0, -170.0, 90.0, 0.0)
    async with FakeRobot(home_pose=home, speed_deg_s=100.0) as robot:
        client = AsyncModbusTcpClient("127.0.0.1", port=robot.modbus_port, reconnect_delay=0)
        assert await client.connect()
        await client.write_registers(0, hand_target((800.0, 0.0, 1200.0, 170.0, 90.0, 0.0), 1))
        await client.write_registers(14, [1], device_id=1)
        seen: list[float] = []
        while robot.program_state != 2:
            seen.append(robot.pose.a_deg)
            await asyncio.sleep(0.01)
        # 20 degrees through ±180 (about 0.2 s), never back through 0.
        assert len(seen) >= 5
        assert all(abs(a) >= 169.9 for a in seen)
        assert any(a < 0 for a in seen)
        assert any(a > 0 for a in seen)
        assert robot.pose.a_deg == 170.0
        client.close()


async def test_bad_command_and_command_none() -> None:
    async with FakeRobot() as robot:
        client = AsyncModbusTcpClient("127.0.0.1", port=robot.modbus_port, reconnect_delay=0)
        assert await client.connect()
        await client.write_registers(0, hand_target((900.0, 0, 1200.0, 0, 90.0, 0), 7))
        await client.write_registers(14, [1])
        await until(lambda: robot.acknowledged_sequence == 1)
        assert (await client.read_holding_registers(21, count=2)).registers == [3, 2]
        await client.write_registers(0, hand_target((900.0, 0, 1200.0, 0, 90.0, 0), 0))
        await client.write_registers(14, [2])
        await until(lambda: robot.acknowledged_sequence == 2)
        assert (await client.read_holding_registers(21, count=2)).registers == [0, 0]
        assert robot.pose == DEFAULT_HOME
        assert [t.command for t in robot.received] == [7, 0]
        client.close()


async def test_serve_fake_robot_runs_until_cancelled() -> None:
    started: asyncio.Future[FakeRobot] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(serve_fake_robot("127.0.0.1", 0, 0, on_started=started.set_result))
    robot = await asyncio.wait_for(started, 2.0)
    port = robot.status_port
    (reply,) = await ask(port, [5])
    assert struct.unpack_from("<H", reply, 20) == (5,)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    assert task.cancelled()
    with pytest.raises(ConnectionRefusedError):
        await asyncio.open_connection("127.0.0.1", port)


# -- StatusClient against the fake ----------------------------------------------------


async def test_status_client_polls_with_incrementing_heartbeat() -> None:
    async with FakeRobot() as robot:
        async with StatusClient(config_for(robot)) as client:
            first = await client.wait_for_status(2.0)
            assert client.connected
            assert client.interlock_reason() is None
            assert first.mode is RobotMode.REMOTE
            assert client.current_pose() == DEFAULT_HOME
            t1 = client.received_s
            await until(lambda: len(robot.heartbeats_seen) >= 5)
            seen = list(robot.heartbeats_seen)
            assert seen[:5] == [0, 1, 2, 3, 4]
            assert client.received_s is not None
            assert t1 is not None
            assert client.received_s >= t1
            snap = client.snapshot()
            assert snap.connected
            assert snap.last_error is None
        assert not client.connected


async def test_status_heartbeat_wraps() -> None:
    async with FakeRobot() as robot:
        client = StatusClient(config_for(robot))
        client._heartbeat = 0xFFFE  # start near the wrap rather than polling 65535 times
        async with client:
            await until(lambda: len(robot.heartbeats_seen) >= 3)
        assert list(robot.heartbeats_seen)[:3] == [0xFFFE, 0xFFFF, 0]


async def recovers(client: StatusClient, timeout_s: float) -> None:
    """A status within `timeout_s`, and with it a client connected and ready."""
    await client.wait_for_status(timeout_s)
    assert client.connected
    assert client.interlock_reason() is None


async def test_refused_status_is_state_with_exponential_backoff_and_recovers() -> None:
    async with FakeRobot(faults=Faults(refuse_status=True)) as robot:
        cfg = config_for(robot)
        async with StatusClient(cfg, rng=random.Random(1)) as client:
            await until(lambda: len(client.recent_backoffs_s) >= 5)
            assert not client.connected
            assert isinstance(client.last_error, RobotConnectError)
            reason = client.interlock_reason()
            assert reason is not None
            assert "no status telegram" in reason
            waits = list(client.recent_backoffs_s)[:5]
            steps = [min(0.02 * 2**k, 0.16) for k in range(5)]
            for wait, step in zip(waits, steps, strict=True):
                assert 0.5 * step <= wait <= step
            assert waits[3] > waits[0]
            await robot.set_faults(refuse_status=False)
            await recovers(client, 2.0)


async def test_slow_status_reply_is_a_timeout_then_recovers() -> None:
    async with FakeRobot() as robot:
        cfg = config_for(robot)
        async with StatusClient(cfg) as client:
            await client.wait_for_status(2.0)
            robot.faults.status_delay_ms = 400.0
            await until(lambda: isinstance(client.last_error, RobotTimeoutError))
            await until(lambda: not client.connected)
            assert client.interlock_reason() is not None
            assert client.current_pose() is None
            robot.faults.status_delay_ms = 0.0
            await recovers(client, 3.0)


async def test_updates_reports_link_changes_as_data() -> None:
    async with FakeRobot() as robot, StatusClient(config_for(robot)) as client:
        await client.wait_for_status(2.0)
        seen_down = False
        await robot.set_faults(refuse_status=True)
        async for snap in client.updates():
            if not snap.connected:
                seen_down = True
                assert snap.last_error is not None
                assert snap.status is not None  # last known status kept
                break
        assert seen_down


async def test_wait_for_status_times_out_naming_the_link_error() -> None:
    async with (
        FakeRobot(faults=Faults(refuse_status=True)) as robot,
        StatusClient(config_for(robot)) as client,
    ):
        with pytest.raises(RobotTimeoutError, match="last error"):
            await client.wait_for_status(0.2)


async def test_a_crash_of_the_background_task_is_not_silent() -> None:
    calls = {"n": 0}

    def exploding_clock() -> float:
        calls["n"] += 1
        if calls["n"] > 6:
            raise ZeroDivisionError("bug in a clock")
        return time.monotonic()

    async def keep_waiting(client: StatusClient) -> None:
        for _ in range(50):
            await client.wait_for_status(1.0)

    async with FakeRobot() as robot:
        client = StatusClient(config_for(robot), clock=exploding_clock)
        await client.__aenter__()
        with pytest.raises(RobotError, match="stopped"):
            await keep_waiting(client)
        reason = client.interlock_reason()
        # Closing re-raises the crash: it is not swallowed there either.
        with pytest.raises(ZeroDivisionError):
            await client.aclose()
    assert reason is not None
    assert "stopped" in reason
    assert calls["n"] > 6


async def test_the_judge_tells_whether_a_placement_would_succeed() -> None:
    verdicts: list[tuple[float, int]] = []

    def judge(pose: Pose, command: int) -> str:
        verdicts.append((pose.x_mm, command))
        return "hit" if abs(pose.x_mm - 500.0) < 2.0 else "collision"

    async with FakeRobot(judge=judge) as robot:
        status = StatusClient(config_for(robot))
        async with status, MailboxClient(config_for(robot), status) as mailbox:
            await status.wait_for_status(timeout_s=2.0)
            await mailbox.send_target(Pose(500.5, 0, 1200, 0, 90, 0), Command.FEED, 1)
            await mailbox.send_target(Pose(520.0, 0, 1200, 0, 90, 0), Command.UNLOAD, 2)
        assert [r.verdict for r in robot.received] == ["hit", "collision"]
    assert verdicts == [(pytest.approx(500.5), 1), (520.0, 2)]


# -- StatusClient against a scripted telegram server ----------------------------------


class ScriptedTelegrams(LoopbackServer):
    """A status-telegram server whose answer to each request the test chooses.

    `answer(n, heartbeat)` is called for the n-th request (counted over all connections)
    and returns the bytes to send, or None to close the connection without answering.
    It runs in the event loop of the client under test, so it can look at the client
    synchronously: by the time a request arrives, the client has dealt with every
    earlier answer.
    """

    def __init__(self, answer: Callable[[int, int], bytes | None]) -> None:
        self._answer = answer
        self.requests = 0

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while True:
            request = await reader.readexactly(38)
            n, self.requests = self.requests, self.requests + 1
            reply = self._answer(n, struct.unpack_from("<H", request, 20)[0])
            if reply is None:
                return
            writer.write(reply)
            await writer.drain()


READY = RobotStatus(estop_clear=True, servo_enabled=True, mode=RobotMode.REMOTE, x_mm=800.0)


def scripted_config(port: int) -> RobotConfig:
    return loopback_config(**(TIMINGS | {"reconnect_max_ms": 40.0}), status_port=port)


async def test_a_reply_with_another_heartbeat_is_a_protocol_error_and_is_not_taken() -> None:
    def answer(n: int, heartbeat: int) -> bytes:
        if n == 3:  # a stale reply, or another client's: not the answer to this request
            return encode_status_reply(dataclasses.replace(READY, x_mm=999.0), heartbeat ^ 0x5555)
        return encode_status_reply(READY, heartbeat)

    async with ScriptedTelegrams(answer) as server:
        client = StatusClient(scripted_config(server.port))
        seen = []
        async with client:

            async def watch() -> None:
                async for snap in client.updates():
                    seen.append(snap)

            watcher = asyncio.create_task(watch())
            await until(lambda: server.requests >= 6)
            await until(lambda: client.interlock_reason() is None)
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
        assert server.connections == 2  # dropped, then reconnected
    assert all(s.status is None or s.status.x_mm == 800.0 for s in seen)
    errors = [s for s in seen if s.last_error is not None]
    assert errors
    assert isinstance(errors[0].last_error, RobotProtocolError)
    assert "heartbeat" in str(errors[0].last_error)
    assert not errors[0].connected


async def test_after_a_reconnect_the_old_status_is_not_taken_as_fresh() -> None:
    reasons: list[str | None] = []
    client: StatusClient | None = None

    def answer(n: int, heartbeat: int) -> bytes | None:
        if n == 2:
            return None  # the link dies without an answer
        if n == 3:  # the first request on the new connection: nothing fresh yet
            assert client is not None
            reasons.append(client.interlock_reason())
        return encode_status_reply(READY, heartbeat)

    async def body() -> None:
        nonlocal client
        async with ScriptedTelegrams(answer) as server:
            # Staleness by age must not hide it: the last status is young.
            client = StatusClient(scripted_config(server.port), stale_after_s=30.0)
            async with client:
                await until(lambda: server.requests >= 5)
                assert client.interlock_reason() is None
            assert server.connections == 2

    await body()
    assert len(reasons) == 1
    assert reasons[0] is not None
    assert "no status telegram" in reasons[0]


async def test_a_broken_link_is_reported_before_it_is_closed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    server: ScriptedTelegrams | None = None
    client: StatusClient | None = None
    while_closing: list[str | None] = []
    wait_closed = asyncio.StreamWriter.wait_closed

    async def spy(self: asyncio.StreamWriter) -> None:
        # Closing can wait up to the reply timeout for a peer that stopped reading.
        if server is not None and client is not None and server.requests == 4:
            while_closing.append(client.interlock_reason())
        await wait_closed(self)

    monkeypatch.setattr(asyncio.StreamWriter, "wait_closed", spy)

    def answer(n: int, heartbeat: int) -> bytes:
        return b"\0" * 788 if n == 3 else encode_status_reply(READY, heartbeat)

    async def body() -> None:
        nonlocal server, client
        async with ScriptedTelegrams(answer) as server:
            client = StatusClient(scripted_config(server.port), stale_after_s=30.0)
            async with client:
                await until(lambda: server is not None and server.requests >= 6)

    await body()
    assert while_closing
    assert all(reason is not None for reason in while_closing)
