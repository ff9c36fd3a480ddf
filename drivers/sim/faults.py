"""What the simulated rig is scripted to do besides moving: the PLC's requests, the
gateway's NMT starts (offline), and the faults of its encoders and its bus.

Plain descriptions, pure data; `SimulatedRig` (drivers/sim/traffic.py) acts them out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from drivers.can.frames import NMT_ALL_NODES, PlcCommand

if TYPE_CHECKING:
    from config.schema import SensorName


@dataclass(frozen=True, slots=True)
class PlcRequestScript:
    """The PLC sends this request at `t_s` (a repeat of a sequence is a retransmission)."""

    t_s: float
    command: PlcCommand
    sequence: int
    rod_index: int


@dataclass(frozen=True, slots=True)
class NmtStartScript:
    """Offline only: the gateway sends `[0x01, node_id]` at `t_s` (node 0 = all)."""

    t_s: float
    node_id: int = NMT_ALL_NODES


@dataclass(frozen=True, slots=True)
class StalePdo:
    """The sensor sends no PDO in [start_s, end_s) (cable, or the node hung)."""

    sensor: SensorName
    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class PreOperationalDrop:
    """The node falls back to pre-operational at `at_s`: a 0x7F heartbeat, then no PDOs
    until an NMT start.

    `restart_s`: offline, the gateway's NMT start to this node at that time (None: none);
    live, NMT starts that arrive before it are ignored (the device is not ready yet).
    """

    sensor: SensorName
    at_s: float
    restart_s: float | None = None


@dataclass(frozen=True, slots=True)
class ImplausibleValue:
    """In [start_s, end_s) the sensor reports the count of `reads` (its unit, mapped with
    its true coefficient): a value that cannot be true, e.g. far beyond its min/max."""

    sensor: SensorName
    start_s: float
    end_s: float
    reads: float


@dataclass(frozen=True, slots=True)
class WaterDrift:
    """Water in the sensor: from `start_s` its count drifts by `rate_counts_per_s`;
    after `end_s` the drift stops growing but stays (water does not dry out by itself)."""

    sensor: SensorName
    start_s: float
    rate_counts_per_s: float
    end_s: float | None = None

    def offset_counts(self, t_s: float) -> int:
        if t_s < self.start_s:
            return 0
        until_s = t_s if self.end_s is None else min(t_s, self.end_s)
        return round(self.rate_counts_per_s * (until_s - self.start_s))


MalformedKind = Literal["short_tpdo", "unknown_heartbeat_state", "short_plc_request", "remote_tpdo"]


@dataclass(frozen=True, slots=True)
class MalformedFrame:
    """One frame at `at_s` that breaks interfaces §4.

    short_tpdo: TPDO1 with 2 data bytes; unknown_heartbeat_state: heartbeat byte 0x42;
    short_plc_request: 0x210 with 2 bytes (command, `sequence`); remote_tpdo: a remote
    frame on the TPDO1 id. `sensor` picks the node for the TPDO and heartbeat kinds.
    """

    at_s: float
    kind: MalformedKind
    sensor: SensorName = "lift"
    sequence: int = 0


Fault = StalePdo | PreOperationalDrop | ImplausibleValue | WaterDrift | MalformedFrame
