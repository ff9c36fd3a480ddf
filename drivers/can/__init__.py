"""CAN link of the rig (interfaces §4): encoders over CANopen and the PLC's requests.

Layers, pure first:

* `frames`   — what every protocol's framing shares: `Frame`, `CanLayout` (the ids),
               `Malformed`; no bus.
* `canopen_frames`, `plc_frames`, `error_frames` — the framing of each protocol on the
               bus (the encoder nodes' CANopen, the PLC's requests and answers,
               SocketCAN's error frames): its events, decoders and encoders; no bus.
* `events`   — `classify`: a received frame to its protocol's event (`Event`); no bus.
* `sdo`      — SDO frames and transfers (CiA 301), each transfer bounded; no bus.
* `encoders` — `EncoderTracker`: the three draw-wire encoders' state; clock passed in.
* `watch`    — `TrafficWatch`: what a node's own traffic says (two senders on its TPDO,
               EMCY repeats and floods); clock passed in.
* `plc`      — `PlcRequestTracker`: new request or retransmission; clock passed in.
* `devices`  — CANopen device management, the pure part: what the master reads and
               writes, what a report means (`assess`), each node's cycle (`DeviceBook`).
* `reducer`  — `CanReducer`: the CAN side as one state machine (frame and time in).
* `bus`      — `CanPort` (the port, a Protocol) and `PythonCanPort` (python-can adapter).
* `canopen_link` — `CanopenLink`: the `canopen` library's Network over a `CanPort`, with no
               bus and no Notifier of its own (the port owns the bus and its reader).
* `master`   — `CanopenMaster`: SDO identification and configuration (interfaces §9), in
               worker threads, off the event loop.
* `logs`     — `read_log`: a CAN log file (python-can's readers) in, `Frame`s out.
* `vcan`     — helpers for tests that need a real SocketCAN `vcan0`.

Error tree (everything this package raises derives from `CanError`)::

    CanError
    ├── CanBusError            the bus failed: open, send, receive
    │   ├── CanOpenError       can.Bus(...) refused to open (bad interface/channel, no CAN)
    │   ├── CanSendError       send failed for good (interface error or still full)
    │   │   ├── CanTxFullError the transmit queue stayed full for the bounded wait
    │   │   └── CanBusOffError send failed while error frames said bus-off
    │   └── CanReaderError     the reader died; raised to whoever awaits a frame
    ├── CanClosedError         the port is closed (recv after close, send before open)
    ├── CanLogError            a CAN log file cannot be read whole (`logs.read_log`):
    │                          not a log, damaged, or a message that is no CAN frame
    └── CanopenError           the CANopen layer (interfaces §9)
        ├── CanopenEdsError    the encoder's EDS cannot be read
        └── SdoError           one SDO transfer failed
            ├── SdoAbortError  the node aborted the transfer (`abort_code`, CiA 301)
            ├── SdoTimeoutError the node did not answer within can.sdo_timeout_ms
            └── SdoProtocolError the node answered, but not as CiA 301 allows (a value
                │               of the wrong size, another object, a broken segment),
                │               or canopen failed on its answer; `abort_code`: the abort
                │               the master sent it (None: none was due)
                └── SdoBoundError the transfer outgrew its bound (bytes, segments, time)

Not raised, reported as data:

* a malformed frame is `frames.Malformed(reason)` from `events.classify`;
* bus-off, error-passive, warnings, restarts are `error_frames.BusErrorInfo` from
  `events.classify`, and the bus state derived from them is `PortHealth.state`.

* what identifying a node found (an abort, no answer, a wrong serial) is a
  `devices.DeviceReport`, judged by the reducer; `SdoError` never leaves `master`.

python-can exceptions are translated at the edges of `bus` and `logs`, canopen's in one
place (`canopen_link.canopen_errors`, around every call into the library), with ``raise
... from``; no `can.Message` leaves this package: the port and the log reader speak
`frames.Frame`.
"""

from __future__ import annotations


class CanError(Exception):
    """Root of the CAN driver's errors."""


class CanBusError(CanError):
    """The bus itself failed."""


class CanOpenError(CanBusError):
    """The bus could not be opened."""


class CanSendError(CanBusError):
    """A frame could not be sent."""


class CanTxFullError(CanSendError):
    """The transmit queue stayed full for the whole bounded wait."""


class CanBusOffError(CanSendError):
    """A send failed while the last error frames said the controller is bus-off."""


class CanReaderError(CanBusError):
    """The reader failed; the cause is chained (``__cause__``)."""


class CanClosedError(CanError):
    """The port is not open."""


class CanLogError(CanError):
    """A CAN log file cannot be read whole; the message names the file (and the frame)."""


class CanopenError(CanError):
    """The CANopen layer failed."""


class CanopenEdsError(CanopenError):
    """The encoder's EDS cannot be read."""


class SdoError(CanopenError):
    """One SDO transfer failed."""


class SdoAbortError(SdoError):
    """The transfer was aborted, by the node or by the master."""

    def __init__(self, message: str, abort_code: int) -> None:
        super().__init__(message)
        self.abort_code = abort_code


class SdoTimeoutError(SdoError):
    """The node did not answer in time."""


class SdoProtocolError(SdoError):
    """The node answered, but not as CiA 301 allows; `abort_code` is the abort the master
    sent it (None: its side of the transfer was done)."""

    def __init__(
        self,
        message: str,
        abort_code: int | None = None,
        *,
        index: int | None = None,
        subindex: int = 0,
    ) -> None:
        super().__init__(message)
        self.abort_code = abort_code
        # The object of the transfer (None: not known).
        self.index = index
        self.subindex = subindex


class SdoBoundError(SdoProtocolError):
    """The transfer outgrew its bound (bytes, segments or time) and was aborted."""


__all__ = [
    "CanBusError",
    "CanBusOffError",
    "CanClosedError",
    "CanError",
    "CanLogError",
    "CanOpenError",
    "CanReaderError",
    "CanSendError",
    "CanTxFullError",
    "CanopenEdsError",
    "CanopenError",
    "SdoAbortError",
    "SdoBoundError",
    "SdoError",
    "SdoProtocolError",
    "SdoTimeoutError",
]
