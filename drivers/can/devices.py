"""CANopen device management of the encoders (interfaces §9), the pure part: no bus, no
clock, no threads.

What the master reads and writes (`IDENTITY_READS`, `config_writes`), what it found
(`DeviceIdentity`, `DeviceReport`), what that means for the node (`assess`: used,
used as it is, or not used) and the node's place in that cycle (`DeviceBook`, which the
CAN reducer keeps). The transfers themselves are `drivers.can.master`'s.

The cycle of one node, as the reducer drives it::

    boot-up / start-up / first seen ──► PENDING ──report──► READY (start it)
                                            │              NOT_USED (wrong or unverified
                                            │                        serial: never started)
                                            └──no answer──► ABSENT (identified again when
                                                                    it is next heard of)

A report belongs to one request (`generation`): a node that boots again while its
transfers run is identified again, and the older report is dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorConfig

# The EDS of the draw-wire encoder, shipped in the wheel beside this module.
EDS_PACKAGE = "drivers.can"
EDS_NAME = "eds/draw_wire_encoder.eds"

DEVICE_TYPE = (0x1000, 0)
HEARTBEAT_TIME = (0x1017, 0)
IDENTITY_INDEX = 0x1018
VENDOR_ID = (IDENTITY_INDEX, 1)
PRODUCT_CODE = (IDENTITY_INDEX, 2)
REVISION = (IDENTITY_INDEX, 3)
SERIAL_NUMBER = (IDENTITY_INDEX, 4)
TPDO1_EVENT_TIMER = (0x1800, 5)
UNSIGNED16_MAX = 0xFFFF

# What identification reads, in order; the mandatory ones (CiA 301: device type and
# vendor id) first. An abort on any of them is noted and the next one is read: a device
# that lacks an optional object (0x06020000) is still a device.
IDENTITY_READS: tuple[tuple[str, tuple[int, int]], ...] = (
    ("device_type", DEVICE_TYPE),
    ("vendor_id", VENDOR_ID),
    ("product_code", PRODUCT_CODE),
    ("revision", REVISION),
    ("serial_number", SERIAL_NUMBER),
)

# CiA 301 abort codes, for messages an operator can act on.
ABORT_TIMED_OUT = 0x0504_0000
ABORT_CODES: dict[int, str] = {
    0x0503_0000: "toggle bit not alternated",
    ABORT_TIMED_OUT: "SDO protocol timed out",
    0x0504_0001: "command specifier not valid or unknown",
    0x0601_0000: "unsupported access to an object",
    0x0601_0001: "attempt to read a write-only object",
    0x0601_0002: "attempt to write a read-only object",
    0x0602_0000: "object does not exist in the object dictionary",
    0x0607_0010: "data type does not match, length of service parameter does not match",
    0x0609_0011: "sub-index does not exist",
    0x0609_0030: "invalid value for parameter",
    0x0609_0031: "value of parameter written too high",
    0x0609_0032: "value of parameter written too low",
    0x0800_0000: "general error",
    0x0800_0020: "data cannot be transferred or stored to the application",
    0x0800_0021: "data cannot be transferred or stored because of local control",
    0x0800_0022: "data cannot be transferred or stored because of the present device state",
    0x060A_0023: "resource not available",
}


def eds_path() -> Path:
    """The encoder's EDS, as a file path (canopen reads it by name)."""
    return Path(str(resources.files(EDS_PACKAGE).joinpath(EDS_NAME)))


def object_name(index: int, subindex: int) -> str:
    return f"{index:#06x}" if subindex == 0 else f"{index:#06x}sub{subindex}"


def describe_abort(code: int) -> str:
    text = ABORT_CODES.get(code, "unknown abort code")
    return f"{code:#010x} ({text})"


@dataclass(frozen=True, slots=True)
class ConfigWrite:
    """One object the master writes before it starts the node, and reads back."""

    key: str  # the configuration key the value comes from
    index: int
    subindex: int
    value: int

    @property
    def object(self) -> str:
        return object_name(self.index, self.subindex)


@dataclass(frozen=True, slots=True)
class DevicePlan:
    """What the master does with one node: the serial it expects, what it writes."""

    node_id: int
    sensor: SensorName
    expected_serial: int | None
    writes: tuple[ConfigWrite, ...]
    # Writes that cannot be made (a value beyond the object's type): reported, not sent.
    unwritable: tuple[str, ...] = ()


def config_writes(
    sensor: SensorConfig, can: CanConfig
) -> tuple[tuple[ConfigWrite, ...], tuple[str, ...]]:
    """The writes of interfaces §9 for one node (none with `configure = false`), and the
    ones its configuration asks for that the objects cannot hold."""
    if not sensor.configure:
        return (), ()
    writes: list[ConfigWrite] = []
    unwritable: list[str] = []
    if sensor.heartbeat_ms is not None:
        writes.append(ConfigWrite("heartbeat_ms", *HEARTBEAT_TIME, sensor.heartbeat_ms))
    # 0x1800 sub 5 counts whole milliseconds (UNSIGNED16).
    timer_ms = math.floor(can.pdo_cycle_ms + 0.5)
    if 1 <= timer_ms <= UNSIGNED16_MAX:
        writes.append(ConfigWrite("pdo_cycle_ms", *TPDO1_EVENT_TIMER, timer_ms))
    else:
        unwritable.append(
            f"can.pdo_cycle_ms = {can.pdo_cycle_ms:g} does not fit the TPDO1 event timer "
            f"{object_name(*TPDO1_EVENT_TIMER)} (1..{UNSIGNED16_MAX} ms)"
        )
    return tuple(writes), tuple(unwritable)


def device_plan(name: SensorName, sensor: SensorConfig, can: CanConfig) -> DevicePlan:
    writes, unwritable = config_writes(sensor, can)
    return DevicePlan(sensor.node_id, name, sensor.serial_number, writes, unwritable)


@dataclass(frozen=True, slots=True)
class DeviceIdentity:
    """What 0x1000 and 0x1018 said; None for an object the node aborted."""

    device_type: int | None = None
    vendor_id: int | None = None
    product_code: int | None = None
    revision: int | None = None
    serial_number: int | None = None

    def as_json(self) -> dict[str, int | None]:
        return {
            "device_type": self.device_type,
            "vendor_id": self.vendor_id,
            "product_code": self.product_code,
            "revision": self.revision,
            "serial_number": self.serial_number,
        }


@dataclass(frozen=True, slots=True)
class ObjectAbort:
    """A read the node aborted (the object is missing or not readable)."""

    index: int
    subindex: int
    abort_code: int

    @property
    def object(self) -> str:
        return object_name(self.index, self.subindex)


@dataclass(frozen=True, slots=True)
class ConfigResult:
    """One write of the configuration: read back as written, or why not.

    `abort_code` is the node's abort (or ABORT_TIMED_OUT when it did not answer);
    `read_back` the value read after the write (None when the write or read failed).
    """

    write: ConfigWrite
    read_back: int | None = None
    abort_code: int | None = None
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.abort_code is None and self.read_back == self.write.value


@dataclass(frozen=True, slots=True)
class DeviceReport:
    """What identifying and configuring one node found (the master's answer).

    `identity` is None when the node answered no SDO at all (`unanswered` says why).
    `configured` is empty when nothing was written (configure = false, a wrong device,
    or no answer). `duration_s`: identity + configuration + read-back, on the wall.
    """

    node_id: int
    generation: int
    identity: DeviceIdentity | None
    unanswered: str | None = None
    read_aborts: tuple[ObjectAbort, ...] = ()
    configured: tuple[ConfigResult, ...] = ()
    duration_s: float = 0.0
    # Writes the configuration asks for that the objects cannot hold (not sent).
    unwritable: tuple[str, ...] = ()

    @property
    def config_failures(self) -> tuple[ConfigResult, ...]:
        return tuple(result for result in self.configured if not result.ok)


class VerdictKind(Enum):
    USED = "used"  # identified (and its serial is the expected one, if one is set)
    USED_AS_IS = "used_as_is"  # not identified, but no serial is expected of it
    WRONG_DEVICE = "wrong_device"  # its serial is not the expected one
    NOT_IDENTIFIED = "not_identified"  # a serial is expected and could not be read


@dataclass(frozen=True, slots=True)
class Verdict:
    kind: VerdictKind
    message: str = ""

    @property
    def usable(self) -> bool:
        return self.kind in (VerdictKind.USED, VerdictKind.USED_AS_IS)


def assess(identity: DeviceIdentity | None, expected_serial: int | None, why: str = "") -> Verdict:
    """Is the node found the one configured? (The master asks before it configures a
    node, the reducer when the report comes: the same answer both times.)"""
    if identity is None:
        if expected_serial is None:
            return Verdict(VerdictKind.USED_AS_IS, f"identity not read ({why}); used as it is")
        return Verdict(
            VerdictKind.NOT_IDENTIFIED,
            f"not identified: serial {expected_serial} expected, identity not read ({why})",
        )
    if expected_serial is None:
        return Verdict(VerdictKind.USED)
    found = identity.serial_number
    if found is None:
        return Verdict(
            VerdictKind.NOT_IDENTIFIED,
            f"not identified: serial {expected_serial} expected, the node reports no serial "
            f"number ({object_name(*SERIAL_NUMBER)} aborted)",
        )
    if found != expected_serial:
        return Verdict(
            VerdictKind.WRONG_DEVICE,
            f"wrong device: expected serial {expected_serial}, found serial {found}",
        )
    return Verdict(VerdictKind.USED)


# --------------------------------------------------------------------- the node's cycle


class DeviceStatus(Enum):
    UNKNOWN = "unknown"  # nothing asked yet
    PENDING = "pending"  # identification running
    READY = "ready"  # judged usable: may be started
    NOT_USED = "not_used"  # wrong or unverified device: never started until it reboots
    ABSENT = "absent"  # answered no SDO; identified again when next heard of


@dataclass(frozen=True, slots=True)
class Identify:
    """Output of the reducer: identify (and configure) this node, then report back."""

    node_id: int
    generation: int
    reason: str


@dataclass(slots=True)
class _Entry:
    status: DeviceStatus = DeviceStatus.UNKNOWN
    generation: int = 0
    asked_s: float | None = None
    verdict: Verdict | None = None
    identity: DeviceIdentity | None = None


@dataclass
class DeviceBook:
    """Per encoder node: where it is in the identify-then-start cycle. Pure; time is the
    caller's. `retry_s`: least time between two identifications of a node that is only
    heard of (a node that answers no SDO but sends PDOs is not asked on every PDO)."""

    expected: dict[int, int | None]
    retry_s: float = 5.0
    _entries: dict[int, _Entry] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._entries = {node: _Entry() for node in self.expected}

    def status(self, node_id: int) -> DeviceStatus:
        return self._entries[node_id].status

    def identity(self, node_id: int) -> DeviceIdentity | None:
        return self._entries[node_id].identity

    def verdict(self, node_id: int) -> Verdict | None:
        return self._entries[node_id].verdict

    def ask(self, node_id: int, reason: str, now_s: float) -> Identify:
        """Identify `node_id` now (boot-up, start-up): a new generation, whatever ran."""
        entry = self._entries[node_id]
        entry.generation += 1
        entry.status = DeviceStatus.PENDING
        entry.asked_s = now_s
        if reason == "boot-up":
            # A node that booted may be another device: what was known is not.
            entry.identity, entry.verdict = None, None
        return Identify(node_id, entry.generation, reason)

    def wants(self, node_id: int, now_s: float) -> bool:
        """A frame from the node: should it be identified (first seen)? Yes if it was
        absent or never asked, at most once per `retry_s`."""
        entry = self._entries.get(node_id)
        if entry is None or entry.status not in (DeviceStatus.ABSENT, DeviceStatus.UNKNOWN):
            return False
        return entry.asked_s is None or now_s - entry.asked_s >= self.retry_s

    def may_start(self, node_id: int) -> bool:
        """May an NMT start go to this node? Not while it is identified, never to a node
        that is not used; a node that answered nothing is started as it is unless a serial
        is expected of it."""
        entry = self._entries[node_id]
        if entry.status is DeviceStatus.READY:
            return True
        if entry.status is DeviceStatus.ABSENT:
            return self.expected[node_id] is None
        return False

    def settle(self, report: DeviceReport) -> Verdict | None:
        """Take a report; its verdict, or None when it is stale (an older generation)."""
        entry = self._entries.get(report.node_id)
        if entry is None or report.generation != entry.generation:
            return None
        verdict = assess(report.identity, self.expected[report.node_id], report.unanswered or "")
        entry.verdict = verdict
        entry.identity = report.identity
        if report.identity is None:
            entry.status = DeviceStatus.ABSENT
        elif verdict.usable:
            entry.status = DeviceStatus.READY
        else:
            entry.status = DeviceStatus.NOT_USED
        return verdict


def report_json(report: DeviceReport) -> dict[str, Any]:
    """The fields of the `device-identified` event."""
    return {
        "node": report.node_id,
        "identity": None if report.identity is None else report.identity.as_json(),
        "missing": [
            {"object": a.object, "abort_code": a.abort_code, "abort": describe_abort(a.abort_code)}
            for a in report.read_aborts
        ],
        "configured": [
            {
                "object": r.write.object,
                "key": r.write.key,
                "wrote": r.write.value,
                "read_back": r.read_back,
                "ok": r.ok,
            }
            for r in report.configured
        ],
        "startup_ms": round(report.duration_s * 1000.0, 1),
    }
