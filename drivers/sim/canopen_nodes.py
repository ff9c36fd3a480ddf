"""The simulated rig's encoders as CANopen slaves: `canopen.LocalNode` on the encoder's
EDS (the one the gateway's master reads), answering SDO from its object dictionary.

`EncoderSlave` is one node's object dictionary and its SDO server; the rig
played live (`drivers.sim.live.run_live`) attaches it to its CAN port through
`drivers.can.canopen_link.CanopenLink` (no second Notifier), hands it the SDO requests
and keeps sending heartbeats and TPDO1s itself, at the periods the node's 0x1017 and
0x1800 sub 5 say now, so that a master's write changes what the rig sends. The faults a
device can do to its master: another serial (`reset` as another device), an EMCY,
aborted writes.

Errors as CANopenNode (the Linux `canopend` of the CiA 301 stack) has them: an error
(`raise_error`, or `boot_error` at power-up, sent as an EMCY after the boot-up message)
sets the error register 0x1001 and is pushed into the pre-defined error field 0x1003
(newest in sub 1); while the register is set the node refuses NMT start
(`refuses_start`, which the rig asks), until `clear_emergency` clears it (an EMCY
"error reset"). The field keeps its history, as on a real device.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import canopen

from drivers.can.devices import (
    ERROR_COUNT,
    ERROR_FIELD,
    ERROR_REGISTER,
    HEARTBEAT_TIME,
    IDENTITY_INDEX,
    SERIAL_NUMBER,
    TPDO1_EVENT_TIMER,
)
from drivers.can.master import load_object_dictionary

POSITION_VALUE = (0x6004, 0)
_UINT8 = struct.Struct("<B")
_UINT16 = struct.Struct("<H")
_UINT32 = struct.Struct("<I")
_INT32 = struct.Struct("<i")


class _EncoderNode(canopen.LocalNode):
    """A LocalNode whose position is the rig's and whose writes can be refused."""

    def __init__(self, node_id: int, od: canopen.ObjectDictionary, slave: EncoderSlave) -> None:
        super().__init__(node_id, od)
        self._slave = slave
        # canopen's NmtSlave answers a write of 0x1017 by sending heartbeats itself with
        # bus.send_periodic, and there is no bus here: the rig sends them, at 0x1017.
        self._write_callbacks.remove(self.nmt.on_write)

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        if (index, subindex) == POSITION_VALUE:
            return _INT32.pack(self._slave.position())
        return super().get_data(index, subindex, check_readable)

    def set_data(
        self, index: int, subindex: int, data: bytes, check_writable: bool = False
    ) -> None:
        slave = self._slave
        if check_writable and slave.abort_code and slave.abort_index in (None, index):
            # canopen's SDO server answers this with an abort frame carrying the code.
            raise canopen.SdoAbortedError(slave.abort_code)
        super().set_data(index, subindex, data, check_writable)
        if check_writable:  # a master's write, not the rig's own
            slave.writes.append((index, subindex, bytes(data)))
            if (index, subindex) in (HEARTBEAT_TIME, TPDO1_EVENT_TIMER):
                slave.on_timing()


class EncoderSlave:
    """One encoder node: its `LocalNode`, its identity and its faults.

    `position` gives the count the node reads now (0x6004 by SDO); `on_timing` is
    called after a master's write changed the heartbeat time or the TPDO1 event timer.
    """

    def __init__(
        self,
        node_id: int,
        serial_number: int,
        *,
        heartbeat_ms: int,
        pdo_cycle_ms: int,
        position: Callable[[], int],
        on_timing: Callable[[], None] = lambda: None,
        eds: Path | None = None,
    ) -> None:
        self.node_id = node_id
        self.position = position
        self.on_timing = on_timing
        self._defaults = {HEARTBEAT_TIME: heartbeat_ms, TPDO1_EVENT_TIMER: pdo_cycle_ms}
        self.abort_code = 0
        self.abort_index: int | None = None
        self.sdo_delay_s = 0.0
        # (error code, error register) the device has from power-up (None: none).
        self.boot_error: tuple[int, int] | None = None
        self.writes: list[tuple[int, int, bytes]] = []  # what masters wrote, in order
        od = load_object_dictionary(node_id, eds)
        # The entries of 0x1003 the EDS describes (sub 1 the newest).
        self._error_slots = sum(
            1 for sub in range(1, 255) if od.get_variable(ERROR_FIELD, sub) is not None
        )
        self.node: canopen.LocalNode = _EncoderNode(node_id, od, self)
        self.reset(serial_number)

    def reset(self, serial_number: int) -> None:
        """Power up as a device with this serial: the object dictionary at its defaults
        (the EDS's, the rig's heartbeat and PDO timing), no fault of the old device."""
        self.serial_number = serial_number
        store = self.node.data_store
        store.clear()
        store.setdefault(IDENTITY_INDEX, {})[SERIAL_NUMBER[1]] = _UINT32.pack(serial_number)
        for (index, subindex), value in self._defaults.items():
            store.setdefault(index, {})[subindex] = _UINT16.pack(value)
        self.abort_code, self.abort_index, self.sdo_delay_s = 0, None, 0.0
        self.boot_error = None

    # ------------------------------------------------------------------- errors

    @property
    def error_register(self) -> int:
        (value,) = _UINT8.unpack(self.node.get_data(*ERROR_REGISTER))
        return int(value)

    @property
    def error_field(self) -> list[int]:
        """0x1003's entries, newest first."""
        (count,) = _UINT8.unpack(self.node.get_data(*ERROR_COUNT))
        return [
            int(_UINT32.unpack(self.node.get_data(ERROR_FIELD, sub))[0])
            for sub in range(1, count + 1)
        ]

    def refuses_start(self) -> bool:
        """CANopenNode's rule: no NMT start while the error register is set."""
        return self.error_register != 0

    def _record_error(self, error_code: int, error_register: int) -> None:
        store = self.node.data_store
        store.setdefault(ERROR_REGISTER[0], {})[0] = _UINT8.pack(error_register)
        entries = [error_code, *self.error_field][: self._error_slots]
        field = store.setdefault(ERROR_FIELD, {})
        field[0] = _UINT8.pack(len(entries))
        for sub, entry in enumerate(entries, start=1):
            field[sub] = _UINT32.pack(entry)

    def raise_error(self, error_code: int, error_register: int, *, send: bool = True) -> None:
        """An error: in 0x1001 and 0x1003, and an EMCY unless `send` is false (before
        the node has booted: `boot_emergency` sends it after the boot-up)."""
        self._record_error(error_code, error_register)
        if send:
            self.node.emcy.send(error_code, error_register)

    def power_up_with_error(self, error_code: int, error_register: int) -> None:
        """The device has this error from power-up: its boot EMCY says it."""
        self.boot_error = (error_code, error_register)
        self.raise_error(error_code, error_register, send=False)

    def boot_emergency(self) -> None:
        """At boot-up: the EMCY of an error the device still has (CANopenNode sends it)."""
        if self.boot_error is not None and self.refuses_start():
            self.node.emcy.send(*self.boot_error)

    def _u16(self, index: int, subindex: int) -> int:
        (value,) = _UINT16.unpack(self.node.get_data(index, subindex))
        return int(value)

    @property
    def heartbeat_ms(self) -> int:
        return self._u16(*HEARTBEAT_TIME)

    @property
    def pdo_cycle_ms(self) -> int:
        return self._u16(*TPDO1_EVENT_TIMER)

    def emergency(self, error_code: int, error_register: int) -> None:
        self.raise_error(error_code, error_register)

    def clear_emergency(self) -> None:
        """The error is gone: the register cleared, an EMCY "error reset"."""
        self.node.data_store.setdefault(ERROR_REGISTER[0], {})[0] = _UINT8.pack(0)
        self.boot_error = None
        self.node.emcy.reset()
