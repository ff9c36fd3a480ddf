"""The `canopen` library's `Network` over a `CanPort`: no bus, no Notifier of its own.

The port (`drivers.can.bus.PythonCanPort`) owns the python-can bus and its reader;
`canopen.Network.connect()` would start a second Notifier on that bus, which python-can
4.6 refuses. So the network here is never connected:

* **to canopen**: the owner's CAN task calls `deliver(frame)`, on the event loop, for the
  frames canopen must see (SDO responses for a master, SDO requests for a slave);
* **from canopen**: `send_message`, which canopen calls from whatever thread it is on.
  From a worker thread (the master's blocking SDO client) the frame is handed to the port
  on the event loop and the call waits until it went out, so the client's timeout counts
  from the real send. From the event loop itself (a `LocalNode`'s SDO server answers
  inside `deliver`) it cannot wait for the loop: the frame is queued, in order, for the
  link's sender task.

Use as ``async with CanopenLink(port) as link``, inside the event loop that runs the port.

What canopen raises becomes this package's errors in one place, `canopen_errors`, which
wraps every call the master makes into the library for a transfer (as python-can's own
`error_check` does for its backends). canopen logs at ERROR each abort its SDO client
sends (a node that does not answer, which is also how a node not powered yet looks):
`quiet_canopen_logs` lowers those to DEBUG, since rodfeed says it itself (the node's
report and event).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
from collections.abc import Iterator

import canopen
from canopen.objectdictionary import ObjectDictionaryError

from drivers.can import (
    CanClosedError,
    CanError,
    CanSendError,
    SdoAbortError,
    SdoProtocolError,
    SdoTimeoutError,
)
from drivers.can.bus import CanPort
from drivers.can.devices import describe_abort
from drivers.can.frames import Frame
from drivers.lifecycle import AsyncLifecycle

log = logging.getLogger(__name__)

# What canopen's client says when the node did not answer at all (else: a protocol error).
_NO_RESPONSE = "No SDO response"


@contextlib.contextmanager
def canopen_errors(what: str, *, timeout_s: float | None = None) -> Iterator[None]:
    """Run a call into canopen for `what` (an SDO transfer, a value's decoding): what the
    library raises leaves as this package's error, chained.

    canopen documents SdoAbortedError (the node aborted), SdoCommunicationError (no
    answer in `timeout_s`, or one it did not expect) and ObjectDictionaryError (a value
    of the wrong size); its internals also raise built-in errors on answers they do not
    expect (struct.error on a short frame, IndexError, ValueError, ...), undocumented
    and version by version. So everything else it raises is a `SdoProtocolError` naming
    the type: the node answered something canopen could not take. This package's own
    errors raised through canopen (the link could not send) pass as they are.
    """
    try:
        yield
    except CanError:
        raise
    except canopen.SdoAbortedError as exc:
        code = int(exc.code)
        raise SdoAbortError(f"{what} aborted: {describe_abort(code)}", code) from exc
    except canopen.SdoCommunicationError as exc:
        if _NO_RESPONSE in str(exc):
            within = "" if timeout_s is None else f" within {timeout_s * 1000:.0f} ms"
            raise SdoTimeoutError(f"{what}: no answer{within}") from exc
        raise SdoProtocolError(f"{what}: {exc}") from exc
    except ObjectDictionaryError as exc:
        raise SdoProtocolError(f"{what}: {exc}") from exc
    except Exception as exc:  # foreign code: see the docstring
        raise SdoProtocolError(f"{what}: canopen failed: {type(exc).__name__}: {exc}") from exc


class _ExpectedSdoConditions(logging.Filter):
    """canopen's SDO client logs the aborts it sends at ERROR and its retries at WARNING;
    rodfeed reports both conditions itself. Lowered to DEBUG, and kept only when the
    logger is enabled for DEBUG (a handler's level would let a lowered record through)."""

    EXPECTED = ("Transfer aborted by client", _NO_RESPONSE)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno > logging.DEBUG and record.getMessage().startswith(self.EXPECTED):
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
            return logging.getLogger(record.name).isEnabledFor(logging.DEBUG)
        return True


CANOPEN_SDO_CLIENT_LOGGER = "canopen.sdo.client"


def quiet_canopen_logs() -> None:
    """Install the filter of canopen's expected SDO conditions (once)."""
    logger = logging.getLogger(CANOPEN_SDO_CLIENT_LOGGER)
    if not any(isinstance(f, _ExpectedSdoConditions) for f in logger.filters):
        logger.addFilter(_ExpectedSdoConditions())


class _PortNetwork(canopen.Network):
    """A Network whose sends go to the link; canopen's documented hook for a custom
    backend is `send_message` (and `notify` for what comes in)."""

    def __init__(self, link: CanopenLink) -> None:
        super().__init__(bus=None)
        self._link = link

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._link.send_from_any_thread(Frame(can_id, bytes(data), is_remote=remote))


class CanopenLink(AsyncLifecycle):
    """`network` is the canopen Network to add nodes to; see the module docstring.

    `send_timeout_s`: how long a worker thread waits for its frame to go out.
    """

    def __init__(self, port: CanPort, *, send_timeout_s: float = 1.0) -> None:
        self._port = port
        self._send_timeout_s = send_timeout_s
        self.network: canopen.Network = _PortNetwork(self)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._outbox: asyncio.Queue[Frame] | None = None
        self._sender: asyncio.Task[None] | None = None

    async def _on_enter(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._outbox = asyncio.Queue()
        self._sender = asyncio.create_task(self._send_loop(), name="canopen-send")

    async def _on_exit(self) -> None:
        sender, self._sender = self._sender, None
        self._loop = None
        if sender is not None:
            sender.cancel()
            try:
                await sender
            except asyncio.CancelledError:
                # Our own cancel ends it; a cancel of the caller must still reach it.
                current = asyncio.current_task()
                if current is not None and current.cancelling():
                    raise
        for node_id in list(self.network):
            del self.network[node_id]

    def deliver(self, frame: Frame) -> None:
        """A received frame for canopen (on the event loop). canopen's own listener logs
        and drops what a callback raises, so that one bad frame cannot stop the reading;
        its callbacks are foreign code with no error of their own to name, hence the
        broad catch."""
        try:
            self.network.notify(frame.arbitration_id, bytearray(frame.data), frame.timestamp_s)
        except Exception:
            log.exception("canopen could not take frame %#05x", frame.arbitration_id)

    def send_from_any_thread(self, frame: Frame) -> None:
        """What `send_message` does; raises CanError when the frame did not go out (only
        from a worker thread: on the loop the frame is queued)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            raise CanClosedError("the CANopen link is closed")
        if threading.get_ident() == self._loop_thread:
            assert self._outbox is not None
            self._outbox.put_nowait(frame)
            return
        try:
            future = asyncio.run_coroutine_threadsafe(self._port.send(frame), loop)
        except RuntimeError as exc:  # the loop stopped between the check and the call
            raise CanClosedError("the CANopen link's event loop is gone") from exc
        try:
            future.result(timeout=self._send_timeout_s)
        except concurrent.futures.TimeoutError as exc:
            future.cancel()
            raise CanSendError(
                f"frame {frame.arbitration_id:#05x} not sent within {self._send_timeout_s:g} s"
            ) from exc
        except concurrent.futures.CancelledError as exc:
            raise CanClosedError("the CANopen link closed while sending") from exc

    async def _send_loop(self) -> None:
        assert self._outbox is not None
        while True:
            frame = await self._outbox.get()
            try:
                await self._port.send(frame)
            except CanError as exc:
                # A lost answer: the other side's client times out and says so.
                log.warning("CANopen frame %#05x not sent: %s", frame.arbitration_id, exc)
