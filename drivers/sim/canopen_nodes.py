"""The simulated rig's encoders as CANopen slaves: `canopen.LocalNode` on the encoder's
EDS (the one the gateway's master reads), answering SDO from its object dictionary.

`EncoderSlave` is one node's object dictionary and its SDO server; the rig
(`drivers.sim.traffic.SimulatedRig.run`) attaches it to its CAN port through
`drivers.can.canopen_link.CanopenLink` (no second Notifier), hands it the SDO requests
and keeps sending heartbeats and TPDO1s itself, at the periods the node's 0x1017 and
0x1800 sub 5 say now, so that a master's write changes what the rig sends. The faults a
device can do to its master: another serial (`reset` as another device), an EMCY,
aborted writes.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import canopen

from drivers.can.devices import (
    HEARTBEAT_TIME,
    IDENTITY_INDEX,
    SERIAL_NUMBER,
    TPDO1_EVENT_TIMER,
)
from drivers.can.master import load_object_dictionary

POSITION_VALUE = (0x6004, 0)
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
        self.writes: list[tuple[int, int, bytes]] = []  # what masters wrote, in order
        self.node: canopen.LocalNode = _EncoderNode(
            node_id, load_object_dictionary(node_id, eds), self
        )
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
        self.node.emcy.send(error_code, error_register)

    def clear_emergency(self) -> None:
        self.node.emcy.reset()
