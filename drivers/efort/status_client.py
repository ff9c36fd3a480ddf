"""`StatusClient`: polls the EFORT status telegram (interfaces §5) and keeps the latest.

One background task owns the TCP connection: every `status_period_ms` it sends the
38-byte request with a wrapping uint16 heartbeat and reads exactly 788 bytes back
within `status_timeout_ms`. Any failure (refused, timeout, closed, bad telegram, a reply
whose heartbeat is not the request's) drops the connection, is recorded as `last_error`
before the connection is closed, and the task reconnects after the backoff of
`drivers.backoff` (`reconnect_initial_ms` doubling up to `reconnect_max_ms`, each wait
drawn from [1 − `reconnect_jitter`, 1] of the current step, [½, 1] by default); the
step resets only after a good reply, so a peer that accepts and then hangs up is not
hammered.
A status counts as fresh only if it arrived on the connection that is up now: after a
reconnect, nothing is ready until the new link has answered.

Reading it, errors as data (no callbacks)::

    async with StatusClient(config.robot) as status:
        snap = status.snapshot()              # StatusSnapshot: status, received_s, connected,
                                              # last_error, version
        reason = status.interlock_reason()    # None, or why the robot must not move
        async for snap in status.updates():   # every change (latest wins; never queues up)
            ...
        fresh = await status.wait_for_status(timeout_s=1.0)   # next decoded RobotStatus

If the task itself dies of an unexpected exception (a bug), `updates()`,
`next_snapshot()` and `wait_for_status()` re-raise it and `interlock_reason()` refuses,
so the failure cannot go unnoticed.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

from config.links import RobotConfig
from drivers.backoff import Backoff
from drivers.efort import (
    RobotClosedError,
    RobotConnectError,
    RobotError,
    RobotLinkError,
    RobotProtocolError,
    RobotTimeoutError,
)
from drivers.efort.telegram import (
    REPLY_LEN,
    Pose,
    RobotStatus,
    decode_status_reply,
    encode_status_request,
    interlock_reason,
)
from drivers.lifecycle import AsyncLifecycle


@dataclass(frozen=True)
class StatusSnapshot:
    """The client's state at one moment. `status` may be older than the link state: it is
    the last telegram decoded, received at monotonic time `received_s`."""

    status: RobotStatus | None
    received_s: float | None
    connected: bool
    last_error: RobotError | None
    version: int


class StatusClient(AsyncLifecycle):
    """Async context manager polling the status telegram in a background task."""

    def __init__(
        self,
        config: RobotConfig,
        *,
        stale_after_s: float | None = None,
        rng: random.Random | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._config = config
        self._clock = clock
        self._rng = rng if rng is not None else random.Random()
        self._period_s = config.status_period_ms / 1e3
        self._reply_timeout_s = config.status_timeout_ms / 1e3
        self._connect_timeout_s = config.connect_timeout_ms / 1e3
        self._backoff = Backoff(
            config.reconnect_initial_ms / 1e3,
            max(config.reconnect_max_ms, config.reconnect_initial_ms) / 1e3,
            config.reconnect_jitter,
            self._rng,
        )
        # Older than one missed reply plus a period means the link is not keeping up.
        self._stale_after_s = (
            stale_after_s
            if stale_after_s is not None
            else (config.status_timeout_ms + config.status_period_ms) / 1e3
        )
        self._heartbeat = 0
        self._snapshot = StatusSnapshot(None, None, False, None, 0)
        # The snapshot's status came on the connection that is up now. A status from before
        # a reconnect says nothing about the robot since the link broke.
        self._status_current = False
        self._changed = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._crash: BaseException | None = None
        self.recent_backoffs_s: deque[float] = self._backoff.recent_s
        """The last waits before reconnecting, in seconds (for diagnostics and tests)."""

    async def _on_enter(self) -> None:
        if self._task is not None:
            raise RuntimeError("StatusClient is already running")
        self._task = asyncio.create_task(self._run(), name="efort-status")

    async def _on_exit(self) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._snapshot.connected:
            self._publish(connected=False)

    # -- reading the state -------------------------------------------------------------

    def snapshot(self) -> StatusSnapshot:
        return self._snapshot

    @property
    def connected(self) -> bool:
        return self._snapshot.connected

    @property
    def latest(self) -> RobotStatus | None:
        return self._snapshot.status

    @property
    def received_s(self) -> float | None:
        return self._snapshot.received_s

    @property
    def last_error(self) -> RobotError | None:
        return self._snapshot.last_error

    def _fresh_status(self) -> RobotStatus | None:
        snap = self._snapshot
        if self._crash is not None or not snap.connected or snap.status is None:
            return None
        if not self._status_current:
            return None
        if snap.received_s is None or self._clock() - snap.received_s > self._stale_after_s:
            return None
        return snap.status

    def interlock_reason(self) -> str | None:
        """Why the robot must not move: an interlock in a fresh telegram, or no fresh one."""
        if self._crash is not None:
            return f"status client stopped: {self._crash!r}"
        snap = self._snapshot
        if not snap.connected or snap.status is None:
            why = f" ({snap.last_error})" if snap.last_error is not None else ""
            return f"no status telegram from the robot{why}"
        if not self._status_current:
            why = f" (last error: {snap.last_error})" if snap.last_error is not None else ""
            return f"no status telegram from the robot since reconnecting{why}"
        if snap.received_s is None or self._clock() - snap.received_s > self._stale_after_s:
            age_ms = (self._clock() - (snap.received_s or 0.0)) * 1e3
            return f"status telegram is stale ({age_ms:.0f} ms old)"
        return interlock_reason(snap.status)

    def current_pose(self) -> Pose | None:
        status = self._fresh_status()
        return status.pose if status is not None else None

    async def next_snapshot(
        self, after_version: int, timeout_s: float | None = None
    ) -> StatusSnapshot:
        """The first snapshot with a version above `after_version`; `TimeoutError` if
        none comes within `timeout_s`."""
        async with asyncio.timeout(timeout_s):
            while True:
                self._raise_if_crashed()
                if self._snapshot.version > after_version:
                    return self._snapshot
                await self._changed.wait()

    async def updates(self) -> AsyncIterator[StatusSnapshot]:
        """Every change of state, latest first; a slow consumer skips intermediate ones."""
        version = self._snapshot.version
        yield self._snapshot
        while True:
            snap = await self.next_snapshot(version)
            version = snap.version
            yield snap

    async def wait_for_status(self, timeout_s: float | None = None) -> RobotStatus:
        """The next telegram decoded after this call. `RobotTimeoutError` (naming the last
        link error) if none arrives within `timeout_s`."""
        version = self._snapshot.version
        previous = self._snapshot.received_s
        try:
            async with asyncio.timeout(timeout_s):
                while True:
                    snap = await self.next_snapshot(version)
                    version = snap.version
                    if snap.status is not None and snap.received_s != previous:
                        return snap.status
        except TimeoutError:
            raise RobotTimeoutError(
                f"no status telegram within {timeout_s} s (last error: {self.last_error})"
            ) from None

    def _raise_if_crashed(self) -> None:
        if self._crash is not None:
            raise RobotError(f"status client stopped: {self._crash!r}") from self._crash

    # -- the background task -----------------------------------------------------------

    def _publish(
        self,
        *,
        connected: bool,
        status: RobotStatus | None = None,
        error: RobotError | None = None,
        new_link: bool = False,
    ) -> None:
        if status is not None:
            self._status_current = True
        elif new_link or not connected:
            self._status_current = False
        old = self._snapshot
        self._snapshot = StatusSnapshot(
            status=status if status is not None else old.status,
            received_s=self._clock() if status is not None else old.received_s,
            connected=connected,
            last_error=error if error is not None else old.last_error,
            version=old.version + 1,
        )
        # Wake every waiter, then give later ones a fresh event.
        self._changed.set()
        self._changed = asyncio.Event()

    def _next_heartbeat(self) -> int:
        heartbeat = self._heartbeat
        self._heartbeat = (heartbeat + 1) & 0xFFFF
        return heartbeat

    async def _run(self) -> None:
        try:
            while True:
                try:
                    reader, writer = await self._connect()
                except RobotError as exc:
                    self._publish(connected=False, error=exc)
                else:
                    try:
                        self._publish(connected=True, new_link=True)
                        while True:
                            started_s = self._clock()
                            status = await self._exchange(reader, writer)
                            self._backoff.reset()
                            self._publish(connected=True, status=status)
                            elapsed_s = self._clock() - started_s
                            await asyncio.sleep(max(0.0, self._period_s - elapsed_s))
                    except RobotError as exc:
                        # Said before closing: closing can wait up to the reply timeout,
                        # and meanwhile the last good status would still look fresh.
                        self._publish(connected=False, error=exc)
                    finally:
                        await self._close(writer)
                await asyncio.sleep(self._backoff.next_s())
        except asyncio.CancelledError:
            raise
        except BaseException as exc:
            self._crash = exc
            self._publish(connected=False)
            raise

    async def _close(self, writer: asyncio.StreamWriter) -> None:
        writer.close()
        # A peer that stopped reading must not hold up the reconnect. asyncio.timeout, not
        # wait_for: on 3.11 wait_for can swallow a cancellation that races its timeout, and
        # the task never ends.
        with contextlib.suppress(OSError, TimeoutError):
            async with asyncio.timeout(self._reply_timeout_s):
                await writer.wait_closed()

    async def _connect(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        host, port = self._config.host, self._config.status_port
        try:
            async with asyncio.timeout(self._connect_timeout_s):
                return await asyncio.open_connection(host, port)
        except TimeoutError as exc:
            raise RobotConnectError(
                f"status {host}:{port}: no connection within {self._connect_timeout_s} s"
            ) from exc
        except OSError as exc:
            raise RobotConnectError(f"status {host}:{port}: {exc.strerror or exc}") from exc

    async def _exchange(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter
    ) -> RobotStatus:
        heartbeat = self._next_heartbeat()
        try:
            writer.write(encode_status_request(heartbeat))
            async with asyncio.timeout(self._reply_timeout_s):
                await writer.drain()
            async with asyncio.timeout(self._reply_timeout_s):
                data = await reader.readexactly(REPLY_LEN)
        except TimeoutError as exc:
            raise RobotTimeoutError(
                f"no status reply to heartbeat {heartbeat} within {self._reply_timeout_s} s"
            ) from exc
        except asyncio.IncompleteReadError as exc:
            raise RobotClosedError(
                f"status link closed after {len(exc.partial)} of {REPLY_LEN} bytes"
            ) from exc
        except OSError as exc:
            raise RobotLinkError(f"status link failed: {exc}") from exc
        status = decode_status_reply(data)
        if status.heartbeat != heartbeat:
            # A stale reply, another client's, or a confused controller: whichever, it does
            # not describe the robot now, and the stream is out of step; reconnect.
            raise RobotProtocolError(
                f"status reply carries heartbeat {status.heartbeat}, the request {heartbeat}"
            )
        return status
