"""What the simulated rig is scripted to do besides moving: the PLC's requests, the
gateway's NMT starts (offline), and the faults of its encoders and its bus.

Plain descriptions, pure data; `SimulatedRig` (drivers/sim/traffic.py) acts them out,
and the live rig (drivers/sim/live.py) the live commands.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from config.base import SENSOR_NAMES
from drivers.can.canopen_frames import NMT_ALL_NODES
from drivers.can.plc_frames import PlcCommand

if TYPE_CHECKING:
    from config.base import SensorName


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


# ---------------------------------------------------------------- live commands
#
# Told to the live rig while it runs (`drivers.sim.live.run_live(commands=...)`;
# `rodfeed sim-rig` reads them as JSON lines): what a device can do to a CANopen master
# (interfaces §9). The offline traffic (`generate`) has no SDO and takes none of these.


@dataclass(frozen=True, slots=True)
class SwapNode:
    """The sensor's encoder is replaced by one with `serial_number`: the new device boots
    (boot-up, pre-operational) with its object dictionary at the EDS defaults."""

    sensor: SensorName
    serial_number: int


@dataclass(frozen=True, slots=True)
class RaiseEmergency:
    """The node sends an EMCY with `error_code` (non-zero) and `error_register`."""

    sensor: SensorName
    error_code: int = 0x5000  # device hardware
    error_register: int = 0x01  # generic error


@dataclass(frozen=True, slots=True)
class ClearEmergency:
    """The node sends the EMCY "error reset" (code 0x0000)."""

    sensor: SensorName


@dataclass(frozen=True, slots=True)
class AbortWrites:
    """The node aborts SDO writes (to `index`, or to any object when None) with
    `abort_code`; `abort_code` 0 ends it."""

    sensor: SensorName
    abort_code: int = 0x0800_0020  # data cannot be transferred or stored
    index: int | None = None


@dataclass(frozen=True, slots=True)
class DelaySdo:
    """The node answers each SDO request `delay_s` late (a slow or busy device)."""

    sensor: SensorName
    delay_s: float


RigCommand = SwapNode | RaiseEmergency | ClearEmergency | AbortWrites | DelaySdo

# The JSON form of each command (`rodfeed sim-rig` reads them, one object a line):
#   {"command": "swap", "sensor": "lift", "serial_number": 4242}
#   {"command": "emcy", "sensor": "lift", "error_code": 20480, "error_register": 1}
#   {"command": "clear-emcy", "sensor": "lift"}
#   {"command": "abort-writes", "sensor": "lift", "abort_code": 134217760, "index": null}
#   {"command": "delay-sdo", "sensor": "lift", "delay_s": 0.3}
RIG_COMMANDS: Mapping[str, type[RigCommand]] = {
    "swap": SwapNode,
    "emcy": RaiseEmergency,
    "clear-emcy": ClearEmergency,
    "abort-writes": AbortWrites,
    "delay-sdo": DelaySdo,
}
_FIELD_RANGES: Mapping[str, tuple[float, float]] = {
    "serial_number": (0, 0xFFFF_FFFF),
    "error_code": (1, 0xFFFF),
    "error_register": (0, 0xFF),
    "abort_code": (0, 0xFFFF_FFFF),
    "index": (0, 0xFFFF),
    "delay_s": (0.0, 60.0),
}


def rig_command_from_json(obj: object) -> RigCommand:
    """A command told to the live rig, from its JSON object; ValueError says what is wrong."""
    if not isinstance(obj, dict):
        raise ValueError("a rig command is a JSON object")
    fields: dict[str, Any] = dict(obj)
    name = fields.pop("command", None)
    kind = RIG_COMMANDS.get(name) if isinstance(name, str) else None
    if kind is None:
        raise ValueError(f"unknown command {name!r}; one of {', '.join(RIG_COMMANDS)}")
    if fields.get("sensor") not in SENSOR_NAMES:
        raise ValueError(f"{name}: sensor must be one of {', '.join(SENSOR_NAMES)}")
    allowed = set(kind.__dataclass_fields__)
    unknown = sorted(set(fields) - allowed)
    if unknown:
        raise ValueError(f"{name}: unknown fields {', '.join(unknown)}")
    for key, value in fields.items():
        if key == "sensor" or (key == "index" and value is None):
            continue
        low, high = _FIELD_RANGES[key]
        number = isinstance(value, int | float) and not isinstance(value, bool)
        whole = key != "delay_s"
        if not number or (whole and not isinstance(value, int)) or not low <= value <= high:
            raise ValueError(
                f"{name}: {key} must be a {'whole ' if whole else ''}number "
                f"in {low:g}..{high:g}, got {value!r}"
            )
    try:
        return kind(**fields)
    except TypeError as exc:  # a required field missing
        raise ValueError(f"{name}: {exc}") from exc
