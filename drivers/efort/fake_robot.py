"""`FakeRobot`: an EFORT controller stand-in serving both channels of interfaces §5.

* Status telegram on TCP: every valid 38-byte request is answered with a 788-byte reply
  that echoes the request's heartbeat and reports the fake's live state (pose at byte
  576, axes moving, mode, flags, alarm text). A malformed request closes the connection.
* Target mailbox on a real pymodbus Modbus TCP server (unit `modbus_unit`, holding
  registers `base .. base + 40`), with the robot program behind it (`RobotProgram`,
  drivers.efort.fake_program: the register image, the acknowledgement, the motion, the
  error codes). `FakeRobot` is that program with the two listeners around it and a tick
  task that moves it.

The program's register image (`registers`) is the truth; the pymodbus datastore is
synchronised to it by the device's `action` hook on every request, which is also where
writes are observed. This keeps the fake independent of pymodbus internals and lets a
restarted Modbus listener keep its registers.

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

The listeners read `refuse_status`, `refuse_modbus` and `status_delay_ms`; the rest are
the program's (`fake_program.ProgramFaults`).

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
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Self

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.efort import RobotProtocolError
from drivers.efort.fake_program import (
    DEFAULT_HOME,
    ERROR_BAD_COMMAND,
    ERROR_NOT_READY,
    ERROR_STOPPED,
    REGISTER_COUNT,
    ReceivedTarget,
    RobotProgram,
)
from drivers.efort.registers import WordOrder
from drivers.efort.telegram import (
    REQUEST_LEN,
    Pose,
    decode_status_request,
    encode_status_reply,
)
from drivers.lifecycle import AsyncLifecycle

__all__ = [
    "DEFAULT_HOME",
    "ERROR_BAD_COMMAND",
    "ERROR_NOT_READY",
    "ERROR_STOPPED",
    "REGISTER_COUNT",
    "FakeRobot",
    "Faults",
    "ReceivedTarget",
    "serve_fake_robot",
]

log = logging.getLogger(__name__)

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


class FakeRobot(RobotProgram[Faults], AsyncLifecycle):
    """Both channels of §5 around a robot program; see the module docstring."""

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
        judge: Callable[[Pose, int], object] | None = None,
    ) -> None:
        """`judge(pose, command)`: asked for each target whether placing the rod there
        would succeed (the simulated rig's `judge_placement` against its truth)."""
        if speed_mm_s <= 0 or speed_deg_s <= 0 or tick_s <= 0:
            raise ValueError("speeds and tick must be positive")
        super().__init__(
            faults if faults is not None else Faults(),
            word_order=word_order,
            home_pose=home_pose,
            speed_mm_s=speed_mm_s,
            speed_deg_s=speed_deg_s,
            clock=clock,
            judge=judge,
        )
        self.host = host
        self._requested_status_port = status_port
        self._requested_modbus_port = modbus_port
        self._unit = modbus_unit
        self._base = base_register
        self._tick_s = tick_s

        self.heartbeats_seen: deque[int] = deque(maxlen=1024)
        # (first register relative to the base, register count) of every Modbus write.
        self.modbus_writes: list[tuple[int, int]] = []

        self._status_server: asyncio.Server | None = None
        self._status_writers: set[asyncio.StreamWriter] = set()
        self._status_handlers: set[asyncio.Task[object]] = set()
        self._modbus_server: ModbusTcpServer | None = None
        self._status_port: int | None = None
        self._modbus_port: int | None = None
        self._tick_task: asyncio.Task[None] | None = None
        self._running = False
        self._applying = asyncio.Lock()

    # -- lifecycle -------------------------------------------------------------------

    async def _on_enter(self) -> None:
        await self.start()

    async def _on_exit(self) -> None:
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
        tasks: list[asyncio.Task[None]] = list(self._acknowledging)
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

    async def set_faults(self, **changes: object) -> None:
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
        """Open or close the listeners to match the refusal faults. One at a time: the
        tick loop applies faults set as plain attributes, and a second opener racing the
        first to its port fails with "address already in use" (seen in CI)."""
        async with self._applying:
            await self._apply_faults()

    async def _apply_faults(self) -> None:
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

    def _drop_link(self) -> None:
        # After this request's reply is sent: the link dies before the acknowledgement.
        asyncio.get_running_loop().call_soon(self._drop_modbus_connections)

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
        self.write(offset, set_values)
        return None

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
            self.step(now_s - last_s)
            last_s = now_s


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
