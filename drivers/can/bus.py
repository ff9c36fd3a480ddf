"""The CAN port (a Protocol) and its python-can adapter.

`PythonCanPort` does not use `can.Notifier` (python-can's
https://github.com/hardbyte/python-can/issues/1865 and /1912): with a loop it swallows
reader exceptions and leaves the awaiting side hanging, and its `AsyncBufferedReader` is
unbounded and never ends. Instead the port reads the bus itself:

* a bus with a file descriptor (SocketCAN) is read inside the event loop with
  `loop.add_reader`, a bounded batch per wake-up so a flood cannot starve the loop;
* a bus without one (`virtual`, most vendor drivers) is read by one daemon thread.

Both put frames into one bounded buffer (`receive_queue_frames`): on overflow the oldest
frame is dropped and counted, because for cyclic PDOs the newest value is the one that
matters. Whatever the reader raises is kept and raised to the consumer of `recv()` /
`frames()` as `CanReaderError` once the frames before it are consumed: never a hang.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import threading
from collections import deque
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, replace
from types import TracebackType
from typing import TYPE_CHECKING, Any, Protocol, Self

import can

from drivers.can import (
    CanBusOffError,
    CanClosedError,
    CanError,
    CanOpenError,
    CanReaderError,
    CanSendError,
    CanTxFullError,
    udp_multicast,
)
from drivers.can.error_frames import BusErrorInfo, BusState
from drivers.can.frames import Frame
from drivers.lifecycle import AsyncLifecycle

if TYPE_CHECKING:
    from config.links import CanConfig

log = logging.getLogger(__name__)

# What can.Bus(...) raises for a bad interface, channel or option: can.CanError and its
# subclasses (the interface's own errors, CanInterfaceNotImplementedError for a missing
# optional driver module), plain NotImplementedError for an interface name python-can
# does not know, ImportError from a driver that imports its vendor module only when
# opened (ics_neovi), OSError from the socket or device (SocketCAN's bind, a missing
# vendor library), ValueError and TypeError for options the interface does not take.
_BUS_OPEN_ERRORS = (can.CanError, NotImplementedError, ImportError, OSError, ValueError, TypeError)
# What bus.shutdown() raises: the interface's own errors, or the OS closing its socket or
# device (a serial or USB adapter already unplugged).
_BUS_SHUTDOWN_ERRORS = (can.CanError, OSError)


@dataclass(frozen=True, slots=True)
class PortHealth:
    """Counters and the bus state as last announced by error frames."""

    is_open: bool = False
    state: BusState = BusState.ACTIVE
    rx_frames: int = 0
    rx_dropped_frames: int = 0
    error_frames: int = 0
    tx_frames: int = 0
    tx_retries: int = 0
    tx_failures: int = 0
    last_error: BusErrorInfo | None = None
    reader_failure: str | None = None


class CanPort(Protocol):
    """What the gateway needs of a CAN bus. Open with ``async with``.

    `frames()` ends when the port closes and raises `CanReaderError` if the reader died;
    `recv()` raises `CanClosedError` once closed and drained.
    """

    async def __aenter__(self) -> Self: ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...

    async def recv(self) -> Frame: ...

    def frames(self) -> AsyncIterator[Frame]: ...

    async def send(self, frame: Frame) -> None: ...

    async def close(self) -> None: ...

    @property
    def health(self) -> PortHealth: ...


class BusLike(Protocol):
    """The part of `can.BusABC` the port uses (fakes wrap a real bus with it)."""

    def recv(self, timeout: float | None = None) -> can.Message | None: ...

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def shutdown(self) -> None: ...

    def fileno(self) -> int: ...


BusFactory = Callable[[], BusLike]


def _is_tx_full(exc: can.CanOperationError) -> bool:
    # python-can's SocketCAN raises "Transmit buffer full" when the socket is not
    # writable; the kernel answers ENOBUFS when the interface's tx queue is full.
    return "Transmit buffer full" in str(exc) or getattr(exc, "error_code", None) == errno.ENOBUFS


def frame_from_message(msg: can.Message) -> Frame:
    """A `can.Message` (from a bus or `can.LogReader`) as the driver-neutral `Frame`."""
    # Positional and without re-coercion: this runs for every frame read.
    error = msg.is_error_frame
    return Frame(
        msg.arbitration_id,
        bytes(msg.data),
        msg.timestamp,
        error,
        msg.is_remote_frame,
        msg.is_extended_id and not error,
    )


def message_from_frame(
    frame: Frame, timestamp_s: float | None = None, channel: str | None = None
) -> can.Message:
    """A `Frame` as a `can.Message` (what a bus sends and python-can's log writers take);
    `timestamp_s` replaces the frame's own timestamp when given."""
    return can.Message(
        timestamp=frame.timestamp_s if timestamp_s is None else timestamp_s,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote,
        is_error_frame=frame.is_error_frame,
        dlc=len(frame.data),
        data=b"" if frame.is_remote else frame.data,
        channel=channel,
    )


class _RxBuffer:
    """Bounded frame buffer shared by the reader (thread or loop) and the consumer."""

    def __init__(self, loop: asyncio.AbstractEventLoop, capacity_frames: int) -> None:
        self._loop = loop
        self._lock = threading.Lock()
        self._frames: deque[Frame] = deque(maxlen=capacity_frames)
        self._ready = asyncio.Event()
        self._wake_pending = False
        self.failure: BaseException | None = None
        self.closed = False
        self.rx_frames = 0
        self.dropped_frames = 0
        self.error_frames = 0
        self.state = BusState.ACTIVE
        self.last_error: BusErrorInfo | None = None

    def put(self, frame: Frame, *, from_thread: bool) -> None:
        with self._lock:
            self.rx_frames += 1
            if len(self._frames) == self._frames.maxlen:
                self.dropped_frames += 1
            self._frames.append(frame)
            if frame.is_error_frame:
                self._note_error(frame)
            self._wake(from_thread)

    def _note_error(self, frame: Frame) -> None:
        info = BusErrorInfo(frame.arbitration_id, frame.data, frame.timestamp_s)
        self.error_frames += 1
        self.last_error = info
        new_state = info.state
        if new_state is not None:
            self.state = new_state

    def fail(self, exc: BaseException, *, from_thread: bool) -> None:
        with self._lock:
            if self.failure is None and not self.closed:
                self.failure = exc
            self._wake(from_thread)

    def close(self) -> None:
        with self._lock:
            self.closed = True
            self._wake(from_thread=False)

    def _wake(self, from_thread: bool) -> None:
        # Called with the lock held. One scheduled wake-up at a time, so a flood from
        # the thread does not pile up callbacks in the loop.
        if not from_thread:
            self._ready.set()
        elif not self._wake_pending:
            self._wake_pending = True
            # A closed loop raises RuntimeError: nobody is left to wake.
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._wake_in_loop)

    def _wake_in_loop(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._ready.set()

    async def get(self) -> Frame:
        while True:
            with self._lock:
                if self._frames:
                    return self._frames.popleft()
                if self.failure is not None:
                    raise CanReaderError(f"CAN reader failed: {self.failure!r}") from self.failure
                if self.closed:
                    raise CanClosedError("the CAN port is closed")
                self._ready.clear()
            await self._ready.wait()


class PythonCanPort(AsyncLifecycle):
    """A `CanPort` over any python-can interface, built from `CanConfig`.

    Keywords beyond the config (defaults suit the rig):

    * `receive_own_messages`: also receive what this port sends (tests, loopback).
    * `preserve_timestamps`: `virtual` only — frames keep the sender's `timestamp_s`
      (simulated rig and replays); otherwise the receive time is stamped.
    * `send_timeout_s`: total time `send` retries while the transmit queue is full.
    * `poll_interval_s`: how often the reader thread looks at its stop flag.
    * `read_batch_frames`: most frames read per wake-up of an fd reader.
    * `bus_options`: extra keywords for `can.Bus` (interface specific).
    * `bus_factory`: builds the bus instead of `can.Bus(...)`; tests wrap a real bus.

    `udp_multicast` (a bus between processes without CAN) is kept on this machine and
    made to behave as SocketCAN does: see `drivers.can.udp_multicast`.
    """

    def __init__(
        self,
        config: CanConfig,
        *,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        send_timeout_s: float = 0.1,
        poll_interval_s: float = 0.05,
        read_batch_frames: int = 256,
        bus_options: Mapping[str, Any] | None = None,
        bus_factory: BusFactory | None = None,
    ) -> None:
        self._config = config
        self._receive_own = receive_own_messages
        self._preserve_timestamps = preserve_timestamps
        self._send_timeout_s = send_timeout_s
        self._poll_interval_s = poll_interval_s
        self._read_batch_frames = read_batch_frames
        self._bus_options = dict(bus_options or {})
        self._bus_factory = bus_factory
        self._bus: BusLike | None = None
        self._buffer: _RxBuffer | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._health = PortHealth()
        # udp_multicast only: what this port puts in the `channel` of the frames it sends,
        # so that it knows its own echo (None: the bus does not echo).
        self._echo_tag: str | None = None

    def _open_bus(self) -> BusLike:
        if self._bus_factory is not None:
            return self._bus_factory()
        options: dict[str, Any] = dict(self._bus_options)
        interface, channel = self._config.interface, self._config.channel
        receive_own = self._receive_own
        if interface == "virtual":
            options.setdefault("preserve_timestamps", self._preserve_timestamps)
        elif interface == udp_multicast.INTERFACE:
            channel = udp_multicast.group_for(channel)
            receive_own = False  # python-can refuses it; it hears itself anyway
        bus: BusLike = can.Bus(
            interface=interface,
            channel=channel,
            bitrate=self._config.bitrate,
            receive_own_messages=receive_own,
            ignore_config=True,
            **options,
        )
        if interface == udp_multicast.INTERFACE and isinstance(bus, can.BusABC):
            udp_multicast.hear_own_group_only(bus, channel)
            self._echo_tag = udp_multicast.own_tag()
        return bus

    async def _on_enter(self) -> None:
        await self.open()

    async def _on_exit(self) -> None:
        await self.close()

    async def open(self) -> None:
        if self._bus is not None:
            raise CanError("the CAN port is already open")
        loop = asyncio.get_running_loop()
        try:
            bus = self._open_bus()
        except _BUS_OPEN_ERRORS as exc:
            raise CanOpenError(
                f"cannot open CAN interface {self._config.interface!r} "
                f"channel {self._config.channel!r}: {exc}"
            ) from exc
        self._loop = loop
        self._bus = bus
        self._buffer = _RxBuffer(loop, self._config.receive_queue_frames)
        self._stop.clear()
        fd = self._fileno(bus)
        if fd is not None:
            try:
                loop.add_reader(fd, self._read_ready)
                self._fd = fd
            except NotImplementedError:
                # Loops without add_reader (e.g. Proactor) get the thread instead.
                fd = None
        if fd is None:
            self._thread = threading.Thread(
                target=self._thread_main,
                name=f"can-reader-{self._config.channel}",
                daemon=True,
            )
            self._thread.start()
        self._health = replace(self._health, is_open=True)

    @staticmethod
    def _fileno(bus: BusLike) -> int | None:
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def _read_ready(self) -> None:
        bus, buffer = self._bus, self._buffer
        if bus is None or buffer is None:
            return
        try:
            for _ in range(self._read_batch_frames):
                msg = bus.recv(timeout=0.0)
                if msg is None:
                    return
                if self._is_echo(msg):
                    continue
                buffer.put(frame_from_message(msg), from_thread=False)
        except BaseException as exc:
            self._remove_reader()
            buffer.fail(exc, from_thread=False)
            if not isinstance(exc, Exception):
                raise

    def _thread_main(self) -> None:
        bus, buffer = self._bus, self._buffer
        assert bus is not None
        assert buffer is not None
        try:
            while not self._stop.is_set():
                msg = bus.recv(timeout=self._poll_interval_s)
                if msg is not None and not self._is_echo(msg):
                    buffer.put(frame_from_message(msg), from_thread=True)
        except BaseException as exc:
            if not self._stop.is_set():
                buffer.fail(exc, from_thread=True)

    def _is_echo(self, msg: can.Message) -> bool:
        tag = self._echo_tag
        return tag is not None and not self._receive_own and msg.channel == tag

    def _remove_reader(self) -> None:
        if self._fd is not None and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
            self._fd = None

    async def close(self) -> None:
        """Stop reading, shut the bus; `frames()` ends. Idempotent."""
        bus, buffer = self._bus, self._buffer
        if bus is None or buffer is None:
            return
        self._health = self.health
        self._stop.set()
        self._remove_reader()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, self._poll_interval_s * 4 + 1.0)
            self._thread = None
        buffer.close()
        try:
            bus.shutdown()
        except _BUS_SHUTDOWN_ERRORS:
            # Closing must not fail the caller's shutdown; the bus is gone either way.
            log.exception("CAN bus shutdown failed")
        finally:
            # Also when shutdown() raised something else (a bug): the port is closed.
            self._bus = None
            self._health = replace(self.health, is_open=False)

    def _require_buffer(self) -> _RxBuffer:
        if self._buffer is None:
            raise CanClosedError("the CAN port was never opened")
        return self._buffer

    async def recv(self) -> Frame:
        """The next frame; raises CanReaderError if the reader died, CanClosedError when
        the port is closed and every frame received before was consumed."""
        return await self._require_buffer().get()

    async def frames(self) -> AsyncIterator[Frame]:
        buffer = self._require_buffer()
        while True:
            try:
                frame = await buffer.get()
            except CanClosedError:
                return
            yield frame

    async def send(self, frame: Frame) -> None:
        """Send one frame; retries while the tx queue is full, at most `send_timeout_s`."""
        bus = self._bus
        if bus is None:
            raise CanClosedError("the CAN port is not open")
        loop = asyncio.get_running_loop()
        timestamp_s = frame.timestamp_s if self._preserve_timestamps else 0.0
        try:
            msg = message_from_frame(frame, timestamp_s, self._echo_tag)
        except (ValueError, TypeError) as exc:
            raise CanSendError(f"cannot build a CAN frame from {frame}: {exc}") from exc
        deadline = loop.time() + self._send_timeout_s
        delay_s = 0.001
        while True:
            try:
                # timeout=0: never block the loop (virtual's send would block on a full
                # receiver queue without it).
                bus.send(msg, timeout=0.0)
            except can.CanOperationError as exc:
                if not _is_tx_full(exc):
                    self._count(tx_failures=1)
                    raise self._send_error(f"CAN send failed: {exc}") from exc
                remaining_s = deadline - loop.time()
                if remaining_s <= 0:
                    self._count(tx_failures=1)
                    raise CanTxFullError(
                        f"CAN transmit queue still full after {self._send_timeout_s:.3f} s"
                    ) from exc
                self._count(tx_retries=1)
                await asyncio.sleep(min(delay_s, remaining_s))
                delay_s = min(delay_s * 2, 0.02)
            except can.CanError as exc:
                self._count(tx_failures=1)
                raise self._send_error(f"CAN send failed: {exc}") from exc
            else:
                self._count(tx_frames=1)
                return

    def _send_error(self, message: str) -> CanSendError:
        if self.health.state is BusState.BUS_OFF:
            return CanBusOffError(message + " (controller is bus-off)")
        return CanSendError(message)

    def _count(self, *, tx_frames: int = 0, tx_retries: int = 0, tx_failures: int = 0) -> None:
        h = self._health
        self._health = replace(
            h,
            tx_frames=h.tx_frames + tx_frames,
            tx_retries=h.tx_retries + tx_retries,
            tx_failures=h.tx_failures + tx_failures,
        )

    @property
    def health(self) -> PortHealth:
        buffer = self._buffer
        if buffer is None:
            return self._health
        return replace(
            self._health,
            state=buffer.state,
            rx_frames=buffer.rx_frames,
            rx_dropped_frames=buffer.dropped_frames,
            error_frames=buffer.error_frames,
            last_error=buffer.last_error,
            reader_failure=repr(buffer.failure) if buffer.failure is not None else None,
        )
