"""CAN link of the rig (interfaces §4): encoders over CANopen and the PLC's requests.

Layers, pure first:

* `frames`   — domain frame types, `classify` and the encoders of every frame; no bus.
* `encoders` — `EncoderTracker`: the three draw-wire encoders' state; clock passed in.
* `plc`      — `PlcRequestTracker`: new request or retransmission; clock passed in.
* `bus`      — `CanPort` (the port, a Protocol) and `PythonCanPort` (python-can adapter).
* `vcan`     — helpers for tests that need a real SocketCAN `vcan0`.

Error tree (everything this package raises derives from `CanError`)::

    CanError
    ├── CanBusError            the bus failed: open, send, receive
    │   ├── CanOpenError       can.Bus(...) refused to open (bad interface/channel, no CAN)
    │   ├── CanSendError       send failed for good (interface error or still full)
    │   │   ├── CanTxFullError the transmit queue stayed full for the bounded wait
    │   │   └── CanBusOffError send failed while error frames said bus-off
    │   └── CanReaderError     the reader died; raised to whoever awaits a frame
    └── CanClosedError         the port is closed (recv after close, send before open)

Not raised, reported as data:

* a malformed frame is `frames.Malformed(reason)` from `classify`;
* bus-off, error-passive, warnings, restarts are `frames.BusErrorInfo` from
  `classify`, and the bus state derived from them is `PortHealth.state`.

python-can exceptions are translated at the edge of `bus` with ``raise ... from``;
no `can.Message` leaves this package: the port speaks `frames.Frame`.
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


__all__ = [
    "CanBusError",
    "CanBusOffError",
    "CanClosedError",
    "CanError",
    "CanOpenError",
    "CanReaderError",
    "CanSendError",
    "CanTxFullError",
]
