"""`MailboxClient`: the gateway's side of the Modbus TCP target mailbox (interfaces §5),
on the register codec of `drivers.efort.registers`.

Handshake, in three steps the feed cycle reads straight through:

1. `write_target(pose, command)`: interlock and workspace check, registers 0-13 in one
   write request, register 14 (the next sequence, which the client allocates) in a
   second; returns the sequence. The target is out once this returns.
2. `wait_acknowledged(sequence)`: poll 20-22 until register 20 equals it.
3. `wait_arrival(sequence)`: poll until the program reports ARRIVED and the telegram's
   pose confirms it.

A sequence counts as *pending* from the moment its write of register 14 is sent until
the robot acknowledges it; while one is pending no new target is written
(`TargetUnacknowledged`), even across a dropped link, because the robot may already be
acting on it. `abandon_pending()` is the explicit way out, for the caller that has seen
the robot idle (interfaces §14: a stuck handshake ends).

A sequence is never written while register 20 already holds it, and never one the client
has not read register 14 for on this connection: either would make a stale
acknowledgement pass for a new one. The workspace is checked on the float32 values that
are sent, not on the float64 that was asked for.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Awaitable, Callable
from typing import Literal, Protocol, TypeVar

import numpy as np
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException
from pymodbus.pdu import ModbusPDU

from compensation.limits import workspace_violations
from config.links import RobotConfig
from drivers.efort import (
    ArrivalTimeout,
    HandshakeTimeout,
    RobotClosedError,
    RobotConnectError,
    RobotLinkError,
    RobotNotReady,
    RobotProgramError,
    RobotProtocolError,
    RobotTimeoutError,
    TargetUnacknowledged,
    UnsafeTarget,
)
from drivers.efort.registers import (
    REG_ACK,
    REG_POSE,
    REG_SEQUENCE,
    REPLY_REGISTER_COUNT,
    Command,
    MailboxReply,
    ProgramState,
    WordOrder,
    check_u16,
    decode_reply_registers,
    decode_target_registers,
    encode_target_registers,
    next_sequence,
    pose_error,
)
from drivers.efort.telegram import Pose
from drivers.lifecycle import AsyncLifecycle

_READ_HOLDING_REGISTERS = 3
_WRITE_MULTIPLE_REGISTERS = 16


class StatusView(Protocol):
    """What the mailbox needs from the status telegram (`StatusClient` provides it)."""

    def interlock_reason(self) -> str | None:
        """Why the robot must not move now (also: no fresh telegram), or None."""
        ...

    def current_pose(self) -> Pose | None:
        """The pose from a fresh telegram, or None when there is none."""
        ...


_T = TypeVar("_T")


class MailboxClient(AsyncLifecycle):
    """The gateway's side of the mailbox, one handshake at a time.

    Use as ``async with MailboxClient(config, status_view) as mailbox: ...``. The link is
    opened on demand by each call and dropped on any link failure, so the next call
    reconnects; no background task. Single Modbus requests time out after
    `request_timeout_s` (default: `config.status_timeout_ms`, the controller's reply
    timeout; RobotConfig has no separate Modbus request timeout).
    """

    def __init__(
        self,
        config: RobotConfig,
        status: StatusView,
        *,
        request_timeout_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._config = config
        self._status = status
        self._clock = clock
        self._base = config.mailbox_base_register
        self._word_order: WordOrder = config.word_order
        self._request_timeout_s = (
            request_timeout_s if request_timeout_s is not None else config.status_timeout_ms / 1e3
        )
        self._client: AsyncModbusTcpClient | None = None
        self._lost = asyncio.Event()
        self._lock = asyncio.Lock()
        self._pending: int | None = None
        self._last_sequence: int | None = None
        self._targets: dict[int, Pose] = {}
        self._open = False

    async def _on_enter(self) -> None:
        self._open = True

    async def _on_exit(self) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        self._open = False
        self._drop_link()

    @property
    def connected(self) -> bool:
        return self._client is not None and self._client.connected and not self._lost.is_set()

    @property
    def pending_sequence(self) -> int | None:
        """The sequence written to register 14 but not yet acknowledged, if any."""
        return self._pending

    @property
    def last_sequence(self) -> int | None:
        """Register 14 as last written (or sent to be written) or read back on connect."""
        return self._last_sequence

    def abandon_pending(self) -> None:
        """Forget an unacknowledged sequence. Only after confirming the robot is not acting
        on it (e.g. telegram: axes not moving, program idle)."""
        self._pending = None

    # -- link ------------------------------------------------------------------------

    def _drop_link(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    async def connect(self) -> None:
        """Open the link now (the calls do it on demand); `RobotConnectError` if it fails."""
        if not self._open:
            raise RobotClosedError("mailbox client is not open (use 'async with')")
        if self.connected:
            return
        self._drop_link()
        host, port = self._config.host, self._config.modbus_port
        timeout_s = self._config.connect_timeout_ms / 1e3
        lost = asyncio.Event()
        self._lost = lost

        def on_connection_change(up: bool) -> None:
            if not up:
                lost.set()

        # reconnect_delay=0: pymodbus must not reconnect behind our back; retries=0: a
        # write is never silently repeated.
        client = AsyncModbusTcpClient(
            host,
            port=port,
            timeout=self._request_timeout_s,
            retries=0,
            reconnect_delay=0,
            trace_connect=on_connection_change,
        )
        try:
            async with asyncio.timeout(timeout_s):  # not wait_for: see status_client
                ok = await client.connect()
        except (OSError, TimeoutError) as exc:
            client.close()
            raise RobotConnectError(f"Modbus {host}:{port}: cannot connect: {exc!r}") from exc
        if not ok or not client.connected:
            client.close()
            raise RobotConnectError(
                f"Modbus {host}:{port}: connection refused or not answered within {timeout_s} s"
            )
        self._client = client
        # Learn the robot's current sequence so that a restarted gateway never reuses it.
        # Until that read succeeds the link does not count as up: a later call must not
        # skip it and allocate from a sequence it never saw.
        try:
            regs = await self._read(REG_SEQUENCE, 1)
        except BaseException:
            self._drop_link()
            raise
        self._last_sequence = regs[0]

    async def _request(self, what: str, make: Callable[[], Awaitable[_T]]) -> _T:
        client = self._client
        if client is None or not client.connected or self._lost.is_set():
            self._drop_link()
            raise RobotClosedError(f"Modbus link closed before {what}")
        try:
            # pymodbus raises ConnectionException at the call, not in the awaitable, when
            # its transport is gone.
            request = asyncio.ensure_future(make())
        except (ModbusException, OSError) as exc:
            self._drop_link()
            raise RobotLinkError(f"Modbus {what} failed: {exc}") from exc
        lost = asyncio.ensure_future(self._lost.wait())
        try:
            done, _ = await asyncio.wait(
                {request, lost},
                timeout=self._request_timeout_s,
                return_when=asyncio.FIRST_COMPLETED,
            )
        finally:
            lost.cancel()
            if not request.done():
                # Timed out, or the caller was cancelled: a late reply would be handed to
                # the next request on this link, so the link goes with the request.
                request.cancel()
                self._drop_link()
        if request not in done:
            if lost in done:
                raise RobotClosedError(f"Modbus link dropped during {what}")
            raise RobotTimeoutError(f"no Modbus reply to {what} within {self._request_timeout_s} s")
        if request.cancelled():
            # Not our cancellation (that would have ended the wait above): pymodbus gave
            # up on it. Raising CancelledError here would cancel the caller instead.
            self._drop_link()
            raise RobotClosedError(f"Modbus {what} was abandoned by the client library")
        try:
            return request.result()
        except (ModbusException, OSError, TimeoutError) as exc:
            self._drop_link()
            raise RobotLinkError(f"Modbus {what} failed: {exc}") from exc

    @staticmethod
    def _check_pdu(pdu: ModbusPDU, what: str, function_code: int) -> ModbusPDU:
        if pdu.isError():
            code = getattr(pdu, "exception_code", "?")
            raise RobotProtocolError(f"Modbus exception {code} answering {what}")
        if pdu.function_code != function_code:
            raise RobotProtocolError(
                f"Modbus function {pdu.function_code} answering {what} (expected {function_code})"
            )
        return pdu

    async def _read(self, offset: int, count: int) -> list[int]:
        what = f"read of registers {offset}..{offset + count - 1}"
        unit = self._config.modbus_unit

        def make() -> Awaitable[ModbusPDU]:
            assert self._client is not None
            return self._client.read_holding_registers(
                self._base + offset, count=count, device_id=unit
            )

        pdu = await self._request(what, make)
        registers = list(self._check_pdu(pdu, what, _READ_HOLDING_REGISTERS).registers)
        if len(registers) != count:
            raise RobotProtocolError(f"{what} returned {len(registers)} registers")
        return registers

    async def _write(self, offset: int, values: list[int]) -> None:
        what = f"write of registers {offset}..{offset + len(values) - 1}"
        unit = self._config.modbus_unit

        def make() -> Awaitable[ModbusPDU]:
            assert self._client is not None
            return self._client.write_registers(self._base + offset, values, device_id=unit)

        pdu = self._check_pdu(await self._request(what, make), what, _WRITE_MULTIPLE_REGISTERS)
        # The reply echoes what was written; another block means another write happened.
        if (pdu.address, pdu.count) != (self._base + offset, len(values)):
            raise RobotProtocolError(
                f"{what} was answered for {pdu.count} registers at {pdu.address}"
            )

    # -- handshake -------------------------------------------------------------------

    def _refuse_if_interlocked(self) -> None:
        reason = self._status.interlock_reason()
        if reason is not None:
            raise RobotNotReady(reason)

    async def read_reply(self) -> MailboxReply:
        """Registers 20-22 now (connecting if needed)."""
        await self.connect()
        return decode_reply_registers(await self._read(REG_ACK, REPLY_REGISTER_COUNT))

    def _refuse_if_unsafe(self, pose: Pose) -> None:
        problem = workspace_violations(
            np.array(pose.as_tuple()), self._config.workspace_min_mm, self._config.workspace_max_mm
        )[0]
        if problem is not None:
            raise UnsafeTarget(problem)

    def _target_registers(self, pose: Pose, command: Command) -> list[int]:
        """Registers 0-13 for `pose`, checked as the robot will read them: rounding to
        float32 can carry a coordinate on the box's edge outside it."""
        self._refuse_if_unsafe(pose)
        registers = encode_target_registers(
            pose, self._config.configuration_flags, command, self._word_order
        )
        self._refuse_if_unsafe(decode_target_registers(registers, self._word_order).pose)
        return registers

    async def settle_pending(self) -> bool:
        """Read register 20 once: clear the pending sequence if the robot acknowledged it
        meanwhile. True when nothing is pending (any more)."""
        if self._pending is None:
            return True
        async with self._lock:
            await self.connect()
            if self._pending is not None:
                reply = decode_reply_registers(await self._read(REG_ACK, REPLY_REGISTER_COUNT))
                if reply.acknowledged_sequence == self._pending:
                    self._pending = None
        return self._pending is None

    async def write_target(self, pose: Pose, command: Command, sequence: int | None = None) -> int:
        """Write a target: registers 0-13, then the sequence in register 14. Returns the
        sequence written (the next one after register 14 unless `sequence` is given).

        Raises `UnsafeTarget` (not finite or outside the workspace, also once rounded to
        float32; nothing written), `RobotNotReady` (interlock; nothing written),
        `TargetUnacknowledged` (an earlier sequence is pending; nothing written),
        `RobotLinkError` (the sequence stays pending if register 14 may have been
        written), `RobotProtocolError` (also: register 20 already holds `sequence`, so its
        acknowledgement could not be told from a stale one; nothing written),
        `ValueError` (a sequence equal to the one in register 14, which the robot would
        ignore).
        """
        if sequence is not None:
            check_u16(sequence, "sequence")
        registers = self._target_registers(pose, command)
        self._refuse_if_interlocked()
        async with self._lock:
            await self.connect()
            # Read every time, not only when something is pending: the new sequence must
            # differ from what register 20 holds now.
            reply = decode_reply_registers(await self._read(REG_ACK, REPLY_REGISTER_COUNT))
            if self._pending is not None:
                if reply.acknowledged_sequence != self._pending:
                    raise TargetUnacknowledged(self._pending)
                self._pending = None
            acknowledged = reply.acknowledged_sequence
            if sequence is None:
                # 0 is skipped: it is what a register that was never written reads.
                sequence = next_sequence(self._last_sequence or 0) or 1
                if sequence == acknowledged:
                    sequence = next_sequence(sequence) or 1
            elif sequence == self._last_sequence:
                raise ValueError(
                    f"sequence {sequence} is already in register {REG_SEQUENCE}; "
                    "the robot acts only when it changes"
                )
            elif sequence == acknowledged:
                raise RobotProtocolError(
                    f"register {REG_ACK} already holds sequence {sequence} (register "
                    f"{REG_SEQUENCE} holds {self._last_sequence}): an acknowledgement of it "
                    "could not be told from a stale one"
                )
            # The status may have changed while we waited for the link.
            self._refuse_if_interlocked()
            await self._write(REG_POSE, registers)
            self._refuse_if_interlocked()
            self._targets = {sequence: pose}
            # Pending, and register 14's value, from before the write: if its reply is lost
            # the robot may still act on it, and the next sequence must differ from it.
            self._pending = sequence
            self._last_sequence = sequence
            await self._write(REG_SEQUENCE, [sequence])
            return sequence

    async def wait_acknowledged(self, sequence: int) -> None:
        """Poll register 20 until it holds `sequence`; `HandshakeTimeout` after the
        configured acknowledgement timeout (the sequence then stays pending). A link
        that drops meanwhile is a `RobotLinkError`: the handshake is not resumed on
        another connection, whose robot program may have seen the old one die."""
        timeout_s = self._config.acknowledge_timeout_ms / 1e3
        deadline = self._clock() + timeout_s
        poll_s = self._config.poll_period_ms / 1e3
        async with self._lock:
            while True:
                reply = decode_reply_registers(await self._read(REG_ACK, REPLY_REGISTER_COUNT))
                if reply.acknowledged_sequence == sequence:
                    if self._pending == sequence:
                        self._pending = None
                    return
                remaining = deadline - self._clock()
                if remaining <= 0:
                    raise HandshakeTimeout(sequence, timeout_s)
                await asyncio.sleep(min(poll_s, remaining))

    async def send_target(
        self, pose: Pose, command: Command, sequence: int | None = None
    ) -> Literal["accepted"]:
        """`write_target`, then `wait_acknowledged`: one target, acknowledged."""
        written = await self.write_target(pose, command, sequence)
        await self.wait_acknowledged(written)
        return "accepted"

    async def wait_arrival(self, sequence: int, *, timeout_s: float | None = None) -> Pose:
        """Poll until the robot reports ARRIVED for `sequence` and the telegram's pose is
        within the configured tolerances of the target; returns that telegram pose.

        Raises `RobotProgramError` (state ERROR, with its code), `RobotNotReady` (an
        interlock appeared during the motion), `ArrivalTimeout`, `RobotLinkError`,
        `RobotProtocolError` (register 20 moved to another sequence), `ValueError` (not
        the sequence this client last wrote: there is no target to confirm it against).
        """
        if timeout_s is None:
            timeout_s = self._config.arrival_timeout_ms / 1e3
        target = self._targets.get(sequence)
        if target is None:
            raise ValueError(
                f"sequence {sequence} is not the target this client last wrote; "
                "its arrival cannot be confirmed"
            )
        deadline = self._clock() + timeout_s
        poll_s = self._config.poll_period_ms / 1e3
        detail = "robot never reported arrival"
        async with self._lock:
            await self.connect()
            while True:
                reply = decode_reply_registers(await self._read(REG_ACK, REPLY_REGISTER_COUNT))
                if reply.acknowledged_sequence != sequence:
                    raise RobotProtocolError(
                        f"register {REG_ACK} holds sequence {reply.acknowledged_sequence}, "
                        f"not {sequence}"
                    )
                if reply.state is ProgramState.ERROR:
                    raise RobotProgramError(sequence, reply.error_code)
                if reply.state is not ProgramState.ARRIVED:
                    reason = self._status.interlock_reason()
                    if reason is not None:
                        raise RobotNotReady(reason)
                else:
                    actual = self._status.current_pose()
                    if actual is None:
                        detail = "arrived, but there is no fresh status telegram to confirm it"
                    elif not all(math.isfinite(v) for v in actual.as_tuple()):
                        # The StatusView is a protocol: do not trust it to have checked.
                        detail = "arrived, but the telegram pose is not finite"
                    else:
                        # The telegram may lag the register by a period: keep polling.
                        err_mm, err_deg = pose_error(target, actual)
                        if (
                            err_mm <= self._config.arrival_position_tolerance_mm
                            and err_deg <= self._config.arrival_angle_tolerance_deg
                        ):
                            return actual
                        detail = (
                            f"arrived, but the telegram pose is {err_mm:.3f} mm and "
                            f"{err_deg:.3f} deg from the target"
                        )
                remaining = deadline - self._clock()
                if remaining <= 0:
                    raise ArrivalTimeout(sequence, timeout_s, detail)
                await asyncio.sleep(min(poll_s, remaining))
