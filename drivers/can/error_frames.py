"""SocketCAN's error frames (linux/can/error.h): what the controller and the driver say
about the bus, and the bus state it follows from. Pure: no bus, no clock, no I/O.

An error frame is no frame of the rig's contract: its CAN id holds the error class bits,
its data the details. `decode_error_frame` never raises; `BusErrorInfo.state` is the
fault confinement state it announces, which the port (`bus.PortHealth.state`) and the
reducer (`reducer.CanReducer.bus_state`) keep.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from drivers.can.frames import Frame


class BusState(IntEnum):
    """The controller's fault confinement state, as far as error frames tell it."""

    ACTIVE = 0
    WARNING = 1
    PASSIVE = 2
    BUS_OFF = 3


# SocketCAN error classes (linux/can/error.h), in the error frame's CAN id.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# Controller status, data[1] when CAN_ERR_CRTL is set.
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40
CAN_ERR_DLC = 8


@dataclass(frozen=True, slots=True)
class BusErrorInfo:
    """A SocketCAN error frame, decoded. `class_bits` is the error frame's id."""

    class_bits: int
    data: bytes
    timestamp_s: float = 0.0

    @property
    def controller_bits(self) -> int:
        if self.class_bits & CAN_ERR_CRTL and len(self.data) > 1:
            return self.data[1]
        return 0

    @property
    def bus_off(self) -> bool:
        return bool(self.class_bits & CAN_ERR_BUSOFF)

    @property
    def restarted(self) -> bool:
        return bool(self.class_bits & CAN_ERR_RESTARTED)

    @property
    def error_passive(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE))

    @property
    def error_warning(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING))

    @property
    def back_to_active(self) -> bool:
        return bool(self.controller_bits & CAN_ERR_CRTL_ACTIVE)

    @property
    def controller_overflow(self) -> bool:
        return bool(self.controller_bits & (CAN_ERR_CRTL_RX_OVERFLOW | CAN_ERR_CRTL_TX_OVERFLOW))

    @property
    def no_ack(self) -> bool:
        return bool(self.class_bits & CAN_ERR_ACK)

    @property
    def error_counts(self) -> tuple[int, int] | None:
        """(tx, rx) error counters when the driver reports them (CAN_ERR_CNT)."""
        if self.class_bits & CAN_ERR_CNT and len(self.data) >= 8:
            return self.data[6], self.data[7]
        return None

    @property
    def state(self) -> BusState | None:
        """The bus state this frame announces, or None when it announces no change.

        Most severe first: a frame can carry both a bus-off and a passive bit.
        """
        if self.bus_off:
            return BusState.BUS_OFF
        if self.error_passive:
            return BusState.PASSIVE
        if self.error_warning:
            return BusState.WARNING
        if self.restarted or self.back_to_active:
            return BusState.ACTIVE
        return None

    def describe(self) -> str:
        names = [
            name
            for bit, name in (
                (CAN_ERR_TX_TIMEOUT, "tx-timeout"),
                (CAN_ERR_LOSTARB, "lost-arbitration"),
                (CAN_ERR_CRTL, "controller"),
                (CAN_ERR_PROT, "protocol-violation"),
                (CAN_ERR_TRX, "transceiver"),
                (CAN_ERR_ACK, "no-ack"),
                (CAN_ERR_BUSOFF, "bus-off"),
                (CAN_ERR_BUSERROR, "bus-error"),
                (CAN_ERR_RESTARTED, "restarted"),
                (CAN_ERR_CNT, "counters"),
            )
            if self.class_bits & bit
        ]
        return ",".join(names) or "unspecified"


def decode_error_frame(frame: Frame) -> BusErrorInfo:
    """An error frame (`frame.is_error_frame`) as SocketCAN delivers it; any is valid."""
    return BusErrorInfo(frame.arbitration_id, frame.data, frame.timestamp_s)


def encode_error_frame(
    class_bits: int, data: bytes = bytes(CAN_ERR_DLC), timestamp_s: float = 0.0
) -> Frame:
    """An error frame as SocketCAN delivers it (for tests and the simulated rig)."""
    if not 0 <= class_bits < 0x2000_0000:
        raise ValueError(f"error class bits must fit in 29 bits, got {class_bits:#x}")
    return Frame(class_bits, data, timestamp_s, is_error_frame=True)
