"""`FakeRobot`: an EFORT controller stand-in serving both channels of interfaces §5.

* Status telegram on TCP: every valid 38-byte request is answered with a 788-byte reply
  that echoes the request's heartbeat and reports the fake's live state (pose at byte
  576, axes moving, mode, flags, alarm text). A malformed request closes the connection.
* Target mailbox on a real pymodbus Modbus TCP server (unit `modbus_unit`, holding
  registers `base .. base + 40`), with the robot program behind it: when register 14
  changes, read the target from 0-13, acknowledge (register 20 = sequence, 21 = MOVING),
  move the Cartesian pose linearly to the target (position at `speed_mm_s`, each angle on
  the circle at `speed_deg_s`, all finishing together), then set 21 = ARRIVED.

The fake's own register image (`registers`) is the truth; the pymodbus datastore is
synchronised to it by the device's `action` hook on every request, which is also where
writes are observed. This keeps the fake independent of pymodbus internals and lets a
restarted Modbus listener keep its registers.

Robot-program error codes (register 22): `ERROR_NOT_READY` (a target came while an
interlock was active; nothing moved), `ERROR_BAD_COMMAND` (command not 0, 1, 2),
`ERROR_STOPPED` (an interlock appeared during the motion; the robot stopped). Command 0
is acknowledged and leaves the program IDLE.

Faults (`Faults`, a mutable dataclass; pass one at construction, change it at runtime):

* `refuse_status` / `refuse_modbus`: the listener is closed (connections are refused,
  open ones are dropped) and reopened on the same port when cleared. Attribute changes
  take effect within one tick; `await robot.set_faults(...)` applies them at once.
* `drop_mid_handshake`: on a new sequence, record the target, then close every Modbus
  connection right after answering the write of register 14, without acknowledging.
  The sequence is then ignored for good (a robot program that saw its link die).
* `never_acknowledge`: record the target, never acknowledge.
* `status_delay_ms` / `acknowledge_delay_ms`: answer slowly.
* `alarm` (error text; alarm byte 1), `estop` (byte 23 = 0), `manual_mode` (mode 1),
  `servo_off` (byte 25 = 0).

In-process use::

    async with FakeRobot(status_port=0, modbus_port=0) as robot:
        robot.status_port, robot.modbus_port      # the bound ports
        robot.received                            # every target seen, with its time
        robot.modbus_writes                       # (offset, count) of every Modbus write

From a command line: ``await serve_fake_robot(host, status_port, modbus_port)`` runs
until cancelled (cancel it on SIGTERM).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.efort import RobotProtocolError
from drivers.efort.mailbox import (
    REG_ACK,
    REG_ERROR,
    REG_SEQUENCE,
    REG_STATE,
    TARGET_REGISTER_COUNT,
    Command,
    ProgramState,
    WordOrder,
    decode_target_registers,
)
from drivers.efort.telegram import (
    ERROR_TEXT_LEN,
    REQUEST_LEN,
    Pose,
    RobotMode,
    RobotStatus,
    decode_status_request,
    encode_status_reply,
    interlock_reason,
)

log = logging.getLogger(__name__)

REGISTER_COUNT = 41

ERROR_NOT_READY = 1
ERROR_BAD_COMMAND = 2
ERROR_STOPPED = 3

DEFAULT_HOME = Pose(800.0, 0.0, 1200.0, 0.0, 90.0, 0.0)
_HOME_JOINTS_DEG = (0.0, -90.0, 180.0, 0.0, 90.0, 0.0, 0.0)

_READ_FUNCTIONS = frozenset({3})
_WRITE_FUNCTIONS = frozenset({6, 16})


@dataclass
class Faults:
    """Ways the fake misbehaves; all off by default. Mutable on purpose (runtime faults)."""

    refuse_status: bool = False
    refuse_modbus: bool = False
    drop_mid_handshake: bool = False
    never_acknowledge: bool = False
    status_delay_ms: float = 0.0
    acknowledge_delay_ms: float = 0.0
    alarm: str | None = None
    estop: bool = False
    manual_mode: bool = False
    servo_off: bool = False


@dataclass(frozen=True)
class ReceivedTarget:
    """A target the robot program saw (register 14 changed), at monotonic `time_s`."""

    pose: Pose
    command: int
    flags: int
    sequence: int
    time_s: float
    # What the placement judge (the simulated rig's truth) said of this target, if any.
    verdict: Any = None


def _wrap_deg(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


class FakeRobot:
    """Both channels of §5 and a robot program; see the module docstring."""

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        status_port: int = 0,
        modbus_port: int = 0,
        modbus_unit: int = 1,
        base_register: int = 0,
        word_order: WordOrder = "high_first",
        faults: Faults | None = None,
        home_pose: Pose = DEFAULT_HOME,
        speed_mm_s: float = 500.0,
        speed_deg_s: float = 90.0,
        tick_s: float = 0.01,
        clock: Callable[[], float] = time.monotonic,
        judge: Callable[[Pose, int], Any] | None = None,
    ) -> None:
        """`judge(pose, command)`: asked for each target whether placing the rod there
        would succeed (the simulated rig's `judge_placement` against its truth)."""
        if speed_mm_s <= 0 or speed_deg_s <= 0 or tick_s <= 0:
            raise ValueError("speeds and tick must be positive")
        self.host = host
        self._requested_status_port = status_port
        self._requested_modbus_port = modbus_port
        self._unit = modbus_unit
        self._base = base_register
        self._word_order: WordOrder = word_order
        self.faults = faults if faults is not None else Faults()
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self._tick_s = tick_s
        self._clock = clock
        self._judge = judge

        self.pose = home_pose
        self.received: list[ReceivedTarget] = []
        self.heartbeats_seen: deque[int] = deque(maxlen=1024)
        # (first register relative to the base, register count) of every Modbus write.
        self.modbus_writes: list[tuple[int, int]] = []
        self.registers: list[int] = [0] * REGISTER_COUNT
        self._motion_target: Pose | None = None
        self._started_s = clock()

        self._status_server: asyncio.Server | None = None
        self._status_writers: set[asyncio.StreamWriter] = set()
        self._status_handlers: set[asyncio.Task[Any]] = set()
        self._modbus_server: ModbusTcpServer | None = None
        self._status_port: int | None = None
        self._modbus_port: int | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._tick_task: asyncio.Task[None] | None = None
        self._running = False

    # -- lifecycle -------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        return await self.start()

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.stop()

    async def start(self) -> Self:
        """Bind both listeners (port 0 picks a free port) and start the robot program."""
        if self._running:
            return self
        self._running = True
        # Bind both even if a refusal fault is set, so that the ports are known; the
        # reconcile step closes a refused listener right away.
        await self._open_status()
        await self._open_modbus()
        await self.apply_faults()
        self._tick_task = asyncio.create_task(self._tick_loop(), name="fake-robot-tick")
        return self

    async def stop(self) -> None:
        self._running = False
        tasks = list(self._tasks)
        if self._tick_task is not None:
            tasks.append(self._tick_task)
            self._tick_task = None
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await self._close_status()
        await self._close_modbus()

    @property
    def status_port(self) -> int:
        if self._status_port is None:
            raise RuntimeError("FakeRobot is not started")
        return self._status_port

    @property
    def modbus_port(self) -> int:
        if self._modbus_port is None:
            raise RuntimeError("FakeRobot is not started")
        return self._modbus_port

    # -- faults ----------------------------------------------------------------------

    async def set_faults(self, **changes: Any) -> None:
        """Change faults by name (e.g. ``refuse_modbus=True``) and apply them at once."""
        for name, value in changes.items():
            if not hasattr(self.faults, name):
                raise AttributeError(f"no fault named {name!r}")
            setattr(self.faults, name, value)
        await self.apply_faults()

    async def clear_faults(self) -> None:
        self.faults.__dict__.update(dataclasses.asdict(Faults()))
        await self.apply_faults()

    async def apply_faults(self) -> None:
        """Open or close the listeners to match the refusal faults."""
        if not self._running:
            return
        if self.faults.refuse_status and self._status_server is not None:
            await self._close_status()
        elif not self.faults.refuse_status and self._status_server is None:
            await self._open_status()
        if self.faults.refuse_modbus and self._modbus_server is not None:
            await self._close_modbus()
        elif not self.faults.refuse_modbus and self._modbus_server is None:
            await self._open_modbus()

    # -- the robot's state -----------------------------------------------------------

    @property
    def program_state(self) -> ProgramState:
        return ProgramState(self.registers[REG_STATE])

    @property
    def acknowledged_sequence(self) -> int:
        return self.registers[REG_ACK]

    @property
    def error_code(self) -> int:
        return self.registers[REG_ERROR]

    @property
    def moving(self) -> bool:
        return self._motion_target is not None

    def status(self) -> RobotStatus:
        """What the status telegram reports now."""
        f = self.faults
        return RobotStatus(
            alarm_active=f.alarm is not None,
            estop_clear=not f.estop,
            authority_held=True,
            servo_enabled=not f.servo_off,
            axes_moving=self.moving,
            program_running=True,
            program_loaded=True,
            program_paused=False,
            mode=RobotMode.MANUAL if f.manual_mode else RobotMode.REMOTE,
            speed_override_pct=100,
            project_name="RODFEED",
            program_name="MAILBOX",
            error_text=(f.alarm or "").encode("ascii", "replace")[:ERROR_TEXT_LEN].decode(),
            joint_positions=_HOME_JOINTS_DEG,
            x_mm=self.pose.x_mm,
            y_mm=self.pose.y_mm,
            z_mm=self.pose.z_mm,
            a_deg=self.pose.a_deg,
            b_deg=self.pose.b_deg,
            c_deg=self.pose.c_deg,
            device_run_time=int(self._clock() - self._started_s),
        )

    # -- status telegram channel -----------------------------------------------------

    async def _open_status(self) -> None:
        port = self._status_port if self._status_port is not None else self._requested_status_port
        self._status_server = await asyncio.start_server(self._serve_status, self.host, port)
        self._status_port = self._status_server.sockets[0].getsockname()[1]

    async def _close_status(self) -> None:
        server, self._status_server = self._status_server, None
        if server is not None:
            server.close()
        for writer in list(self._status_writers):
            writer.close()
        handlers = list(self._status_handlers)
        for handler in handlers:
            handler.cancel()
        # Let the handlers finish here, not be cancelled later by whoever ends the loop.
        await asyncio.gather(*handlers, return_exceptions=True)
        if server is not None:
            await server.wait_closed()

    async def _serve_status(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._status_handlers.add(task)
        try:
            await self._serve_status_connection(reader, writer)
        except asyncio.CancelledError:
            # Ends the handler normally: in Python 3.11 asyncio's own done-callback of a
            # start_server handler calls task.exception(), which raises on a cancelled task.
            return
        finally:
            if task is not None:
                self._status_handlers.discard(task)

    async def _serve_status_connection(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> None:
        self._status_writers.add(writer)
        try:
            while True:
                try:
                    request = await reader.readexactly(REQUEST_LEN)
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                try:
                    heartbeat = decode_status_request(request)
                except RobotProtocolError as exc:
                    log.info("fake robot: closing status connection: %s", exc)
                    return
                self.heartbeats_seen.append(heartbeat)
                if self.faults.status_delay_ms > 0:
                    await asyncio.sleep(self.faults.status_delay_ms / 1e3)
                writer.write(encode_status_reply(self.status(), heartbeat))
                await writer.drain()
        except (ConnectionError, OSError):
            return
        finally:
            self._status_writers.discard(writer)
            writer.close()

    # -- Modbus channel --------------------------------------------------------------

    async def _open_modbus(self) -> None:
        port = self._modbus_port if self._modbus_port is not None else self._requested_modbus_port
        device = SimDevice(
            id=self._unit,
            simdata=[
                SimData(
                    address=self._base,
                    count=REGISTER_COUNT,
                    values=0,
                    datatype=DataType.REGISTERS,
                )
            ],
            action=self._on_modbus_access,
        )
        server = ModbusTcpServer(device, address=(self.host, port))
        await server.serve_forever(background=True)
        self._modbus_server = server
        listener = server.transport
        sockets = getattr(listener, "sockets", None)
        if not sockets:
            raise RuntimeError("pymodbus server has no listening socket")
        self._modbus_port = sockets[0].getsockname()[1]

    async def _close_modbus(self) -> None:
        server, self._modbus_server = self._modbus_server, None
        if server is not None:
            # What ModbusBaseServer.shutdown() does, minus its untyped signature: close the
            # listener and every accepted connection.
            server.close()

    def _drop_modbus_connections(self) -> None:
        server = self._modbus_server
        if server is None:
            return
        for connection in list(server.active_connections.values()):
            connection.close()

    async def _on_modbus_access(  # noqa: PLR0917 - positional: pymodbus SimAction calls it so
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code not in _READ_FUNCTIONS | _WRITE_FUNCTIONS:
            return ExcCodes.ILLEGAL_FUNCTION
        current_registers[:REGISTER_COUNT] = self.registers
        if set_values is None:
            return None
        offset = address - start_address
        self.modbus_writes.append((offset, count))
        new = list(self.registers)
        new[offset : offset + count] = [int(v) for v in set_values]
        old_sequence = self.registers[REG_SEQUENCE]
        self.registers = new
        if offset <= REG_SEQUENCE < offset + count and new[REG_SEQUENCE] != old_sequence:
            self._on_new_sequence(new[REG_SEQUENCE])
        return None

    def _on_new_sequence(self, sequence: int) -> None:
        target = decode_target_registers(self.registers[:TARGET_REGISTER_COUNT], self._word_order)
        self.received.append(
            ReceivedTarget(
                pose=target.pose,
                command=target.command,
                flags=target.flags,
                sequence=sequence,
                time_s=self._clock(),
                verdict=None if self._judge is None else self._judge(target.pose, target.command),
            )
        )
        if self.faults.drop_mid_handshake:
            # After this request's reply is sent: the link dies before the acknowledgement.
            asyncio.get_running_loop().call_soon(self._drop_modbus_connections)
            return
        if self.faults.never_acknowledge:
            return
        task = asyncio.create_task(self._acknowledge(sequence, target.pose, target.command))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _acknowledge(self, sequence: int, pose: Pose, command: int) -> None:
        if self.faults.acknowledge_delay_ms > 0:
            await asyncio.sleep(self.faults.acknowledge_delay_ms / 1e3)
        if self.registers[REG_SEQUENCE] != sequence:
            return  # superseded while we waited; the newer sequence is handled on its own
        self.registers[REG_ACK] = sequence
        if interlock_reason(self.status()) is not None:
            self._set_program(ProgramState.ERROR, ERROR_NOT_READY)
        elif command == Command.NONE:
            self._set_program(ProgramState.IDLE, 0)
        elif command not in (Command.FEED, Command.UNLOAD):
            self._set_program(ProgramState.ERROR, ERROR_BAD_COMMAND)
        else:
            self._motion_target = pose
            self._set_program(ProgramState.MOVING, 0)

    def _set_program(self, state: ProgramState, error_code: int) -> None:
        self.registers[REG_STATE] = int(state)
        self.registers[REG_ERROR] = error_code
        if state is not ProgramState.MOVING:
            self._motion_target = None

    # -- motion ----------------------------------------------------------------------

    async def _tick_loop(self) -> None:
        last_s = self._clock()
        while True:
            await asyncio.sleep(self._tick_s)
            now_s = self._clock()
            try:
                await self.apply_faults()
            except OSError as exc:
                # E.g. the port was taken while refused: keep the robot running, retry.
                log.warning("fake robot: cannot reopen a listener: %s", exc)
            self._step(now_s - last_s)
            last_s = now_s

    def _step(self, dt_s: float) -> None:
        target = self._motion_target
        if target is None:
            return
        if interlock_reason(self.status()) is not None:
            self._set_program(ProgramState.ERROR, ERROR_STOPPED)
            return
        now, goal = self.pose.as_tuple(), target.as_tuple()
        deltas = [g - n for g, n in zip(goal[:3], now[:3], strict=True)]
        deltas += [_wrap_deg(g - n) for g, n in zip(goal[3:], now[3:], strict=True)]
        distance_mm = math.hypot(*deltas[:3])
        angle_deg = max(abs(d) for d in deltas[3:])
        # Linear in all six coordinates together: every one arrives at the same time.
        remaining_s = max(distance_mm / self.speed_mm_s, angle_deg / self.speed_deg_s)
        if remaining_s <= dt_s:
            self.pose = target
            self._set_program(ProgramState.ARRIVED, 0)
            return
        fraction = dt_s / remaining_s
        moved = [n + fraction * d for n, d in zip(now, deltas, strict=True)]
        moved[3:] = [_wrap_deg(a) for a in moved[3:]]
        self.pose = Pose(*moved)


async def serve_fake_robot(
    host: str = "127.0.0.1",
    status_port: int = 8008,
    modbus_port: int = 502,
    *,
    faults: Faults | None = None,
    speed_mm_s: float = 500.0,
    speed_deg_s: float = 90.0,
    on_started: Callable[[FakeRobot], None] | None = None,
) -> None:
    """Serve a `FakeRobot` until cancelled (wire SIGTERM to cancelling this task).

    `on_started` is called once both listeners are bound, e.g. to print the ports.
    """
    async with FakeRobot(
        host=host,
        status_port=status_port,
        modbus_port=modbus_port,
        faults=faults,
        speed_mm_s=speed_mm_s,
        speed_deg_s=speed_deg_s,
    ) as robot:
        log.info(
            "fake robot: status on %s:%d, Modbus on %s:%d",
            host,
            robot.status_port,
            host,
            robot.modbus_port,
        )
        if on_started is not None:
            on_started(robot)
        await asyncio.Event().wait()
