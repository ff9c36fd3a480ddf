"""CANopen device management of the encoders (interfaces §9), the pure part: no bus, no
clock, no threads.

What the master reads and writes (`IDENTITY_READS`, `ERROR_READS`, `config_writes`),
what it found (`DeviceIdentity`, `DeviceErrors`, `DeviceReport`), what that means for
the node (`assess`: used, used as it is, or not used) and the node's place in that cycle
(`DeviceBook`, which the CAN reducer keeps). The transfers themselves are
`drivers.can.master`'s.

The cycle of one node, as the reducer drives it::

    boot-up / start-up / first seen ──► PENDING ──report──► READY (start it)
                                            │              NOT_USED (wrong device type or
                                            │                        serial, unverified
                                            │                        serial: never started)
                                            └─no identity─► ABSENT (identified again when
                                                                    it is next heard of)

An NMT start goes only to a node that is READY, or ABSENT but heard on the bus (a frame
of its own: boot-up, heartbeat, PDO, EMCY, an SDO answer) and usable as it is: a node
configured but never heard of is not on the bus yet, and gets nothing until it boots.
A READY node that stays pre-operational after its start has its errors read again
(`CheckErrors`, at most once per `retry_s`): CANopen devices refuse a start while their
error register is set.

The device type is compared by its profile, the low 16 bits (CiA 301 0x1000: 406 for an
encoder, CiA 406): another profile is another kind of device, `wrong_device`. The high
16 bits (for CiA 406 the encoder type: rotary single- or multi-turn, linear) are shown
but not compared, since draw-wire encoders are sold as either. A node that aborts 0x1000
is judged by its serial alone.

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

from drivers.can.sdo import ABORT_TIMED_OUT

if TYPE_CHECKING:
    from config.base import SensorName
    from config.links import CanConfig
    from config.schema import SensorConfig

# The EDS of the draw-wire encoder, shipped in the wheel beside this module.
EDS_PACKAGE = "drivers.can"
EDS_NAME = "eds/draw_wire_encoder.eds"

DEVICE_TYPE = (0x1000, 0)
# The profile number, in the low 16 bits of the device type (CiA 301).
PROFILE_MASK = 0xFFFF
ERROR_REGISTER = (0x1001, 0)
ERROR_FIELD = 0x1003  # pre-defined error field: sub 0 the count, sub 1 the newest
ERROR_COUNT = (ERROR_FIELD, 0)
NEWEST_ERROR = (ERROR_FIELD, 1)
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

# What identification reads of the node's errors after its identity: the error
# register (CiA 301 requires it) and the newest entry of the pre-defined error field,
# where the node has one (an abort of either is no fault). The device's own truth about
# why it may refuse to start.
ERROR_READS = (ERROR_REGISTER, ERROR_COUNT, NEWEST_ERROR)
# The most transfers one identification makes: the reads, then each write and its
# read-back (interfaces §9).
MAX_TRANSFERS = len(IDENTITY_READS) + len(ERROR_READS) + 2 * 2

# CiA 301 abort codes, for messages an operator can act on.
ABORT_CODES: dict[int, str] = {
    0x0503_0000: "toggle bit not alternated",
    ABORT_TIMED_OUT: "SDO protocol timed out",
    0x0504_0001: "command specifier not valid or unknown",
    0x0601_0000: "unsupported access to an object",
    0x0601_0001: "attempt to read a write-only object",
    0x0601_0002: "attempt to write a read-only object",
    0x0602_0000: "object does not exist in the object dictionary",
    0x0607_0010: "data type does not match, length of service parameter does not match",
    0x0607_0012: "data type does not match, length of service parameter too high",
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


def describe_device_type(device_type: int) -> str:
    return f"{device_type:#010x} (CiA {device_type & PROFILE_MASK} profile)"


# The bits of the error register (CiA 301 0x1001).
ERROR_REGISTER_BITS = (
    "generic error",
    "current",
    "voltage",
    "temperature",
    "communication error",
    "device profile specific",
    "reserved",
    "manufacturer specific",
)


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
class DeviceErrors:
    """What the node says of its own errors: the error register (0x1001) and the newest
    entry of its pre-defined error field (0x1003: the error code in the low 16 bits);
    None, () where it has none or aborted the read."""

    error_register: int | None = None
    error_field: tuple[int, ...] = ()

    @property
    def active(self) -> bool:
        return bool(self.error_register)

    def describe(self, node_id: int) -> str:
        """What an operator reads: the register, its bits, the newest error."""
        register = self.error_register or 0
        bits = ", ".join(
            name for bit, name in enumerate(ERROR_REGISTER_BITS) if register & (1 << bit)
        )
        text = f"node {node_id:#04x} reports error register {register:#04x}"
        if bits:
            text += f" ({bits})"
        if self.error_field:
            text += f", newest error code {self.error_field[0] & 0xFFFF:#06x}"
        if not self.active:
            return text + ": no error"
        return text + ": it will not start until that clears"

    def as_json(self) -> dict[str, Any]:
        return {"error_register": self.error_register, "error_field": list(self.error_field)}


@dataclass(frozen=True, slots=True)
class ObjectFailure:
    """The node answered, but not as CiA 301 allows (or the transfer outgrew its bound),
    on this object (None: not in a transfer); `abort_code`: the abort the master sent."""

    index: int | None
    subindex: int
    message: str
    abort_code: int | None = None

    @property
    def object(self) -> str | None:
        return None if self.index is None else object_name(self.index, self.subindex)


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

    `identity` is None when the node answered no SDO at all (`unanswered` says why) or
    answered one not as CiA 301 allows (`failure`: identification stops there).
    `configured` is empty when nothing was written (configure = false, a wrong device,
    or no identity). `duration_s`: identity + configuration + read-back, on the wall.
    `expected_device_type`: the EDS's, which the device type is compared with.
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
    errors: DeviceErrors | None = None
    failure: ObjectFailure | None = None
    expected_device_type: int | None = None

    @property
    def config_failures(self) -> tuple[ConfigResult, ...]:
        return tuple(result for result in self.configured if not result.ok)


class VerdictKind(Enum):
    USED = "used"  # identified (its profile and serial the expected ones, if set)
    USED_AS_IS = "used_as_is"  # heard, not identified, but no serial is expected of it
    WRONG_DEVICE = "wrong_device"  # its device profile or serial is not the expected one
    NOT_IDENTIFIED = "not_identified"  # a serial is expected and could not be read
    ABSENT = "absent"  # never heard on the bus: identified when it boots


@dataclass(frozen=True, slots=True)
class Verdict:
    kind: VerdictKind
    message: str = ""

    @property
    def usable(self) -> bool:
        return self.kind in (VerdictKind.USED, VerdictKind.USED_AS_IS)


def assess(
    identity: DeviceIdentity | None,
    expected_serial: int | None,
    why: str = "",
    *,
    expected_device_type: int | None = None,
) -> Verdict:
    """Is the node found the one configured? (The master asks before it configures a
    node, the reducer when the report comes: the same answer both times.) Its profile
    first (another kind of device, whatever its serial), then its serial."""
    if identity is None:
        if expected_serial is None:
            return Verdict(VerdictKind.USED_AS_IS, f"identity not read ({why}); used as it is")
        return Verdict(
            VerdictKind.NOT_IDENTIFIED,
            f"not identified: serial {expected_serial} expected, identity not read ({why})",
        )
    found_type = identity.device_type
    if (
        expected_device_type is not None
        and found_type is not None
        and found_type & PROFILE_MASK != expected_device_type & PROFILE_MASK
    ):
        return Verdict(
            VerdictKind.WRONG_DEVICE,
            f"wrong device: expected device type {describe_device_type(expected_device_type)},"
            f" found {describe_device_type(found_type)}",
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
    ABSENT = "absent"  # no identity read; identified again when next heard of


@dataclass(frozen=True, slots=True)
class Identify:
    """Output of the reducer: identify (and configure) this node, then report back."""

    node_id: int
    generation: int
    reason: str


@dataclass(frozen=True, slots=True)
class CheckErrors:
    """Output of the reducer: read this node's errors again (it stays pre-operational
    after its start), then report back (`ErrorsReport`)."""

    node_id: int
    generation: int
    reason: str


@dataclass(frozen=True, slots=True)
class ErrorsReport:
    """What `CheckErrors` found: the errors, or why they could not be read."""

    node_id: int
    generation: int
    errors: DeviceErrors | None
    problem: str = ""


# Identifications of a node heard of that gives no identity wait at least retry_s, then
# twice as long each time, up to this many doublings: a node without an SDO server is
# not asked (nor reported) every few seconds for ever.
RETRY_DOUBLINGS = 5


@dataclass(slots=True)
class _Entry:
    status: DeviceStatus = DeviceStatus.UNKNOWN
    generation: int = 0
    asked_s: float | None = None
    verdict: Verdict | None = None
    identity: DeviceIdentity | None = None
    # Heard on the bus (a frame of its own) since the gateway started.
    heard: bool = False
    # Identifications in a row that gave no identity.
    failures: int = 0
    # When the first NMT start after its identification went out (None: none yet).
    started_s: float | None = None
    checked_s: float | None = None
    errors: DeviceErrors | None = None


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

    def errors(self, node_id: int) -> DeviceErrors | None:
        return self._entries[node_id].errors

    def hear(self, node_id: int) -> None:
        """A frame of the node's own was received: it is on the bus."""
        entry = self._entries.get(node_id)
        if entry is not None:
            entry.heard = True

    def heard(self, node_id: int) -> bool:
        return self._entries[node_id].heard

    def ask(self, node_id: int, reason: str, now_s: float) -> Identify:
        """Identify `node_id` now (boot-up, start-up): a new generation, whatever ran."""
        entry = self._entries[node_id]
        entry.generation += 1
        entry.status = DeviceStatus.PENDING
        entry.asked_s = now_s
        entry.started_s = entry.checked_s = None
        if reason == "boot-up":
            # A node that booted may be another device: what was known is not.
            entry.identity, entry.verdict, entry.errors = None, None, None
            entry.heard = True
        return Identify(node_id, entry.generation, reason)

    def wants(self, node_id: int, now_s: float) -> bool:
        """A frame from the node: should it be identified (first seen)? Yes if it was
        absent or never asked: at once if it was not on the bus when last asked, else at
        most once per `retry_s`, twice as long after each identification in a row that
        gave no identity."""
        entry = self._entries.get(node_id)
        if entry is None or entry.status not in (DeviceStatus.ABSENT, DeviceStatus.UNKNOWN):
            return False
        if entry.verdict is not None and entry.verdict.kind is VerdictKind.ABSENT:
            return True  # not on the bus when asked, heard of now: it has booted
        wait_s = self.retry_s * 2 ** min(max(entry.failures - 1, 0), RETRY_DOUBLINGS)
        return entry.asked_s is None or now_s - entry.asked_s >= wait_s

    def may_start(self, node_id: int) -> bool:
        """May an NMT start go to this node? Not while it is identified, never to a node
        that is not used, nor to one never heard on the bus; a node heard of that gave no
        identity is started as it is unless a serial is expected of it."""
        entry = self._entries[node_id]
        if entry.status is DeviceStatus.READY:
            return True
        if entry.status is DeviceStatus.ABSENT:
            verdict = entry.verdict
            return entry.heard and verdict is not None and verdict.usable
        return False

    def started(self, node_id: int, now_s: float) -> None:
        """An NMT start went to the node."""
        entry = self._entries[node_id]
        if entry.started_s is None:
            entry.started_s = now_s

    def check_due(self, node_id: int, now_s: float) -> CheckErrors | None:
        """The node is still pre-operational when it is to be started again: read its
        errors (a node whose identity was read, once started, at most once per retry_s)."""
        entry = self._entries[node_id]
        if entry.status is not DeviceStatus.READY or entry.started_s is None:
            return None
        if entry.checked_s is not None and now_s - entry.checked_s < self.retry_s:
            return None
        entry.checked_s = now_s
        return CheckErrors(node_id, entry.generation, "stays pre-operational")

    def note_errors(self, report: ErrorsReport) -> tuple[DeviceErrors | None, DeviceErrors] | None:
        """Take what `CheckErrors` read: (before, now), or None when stale or unread."""
        entry = self._entries.get(report.node_id)
        if entry is None or report.generation != entry.generation or report.errors is None:
            return None
        before, entry.errors = entry.errors, report.errors
        return before, report.errors

    def note_register(self, node_id: int, error_register: int) -> DeviceErrors | None:
        """An EMCY says the register as it is now (CiA 301); the errors known, updated."""
        entry = self._entries.get(node_id)
        if entry is None:
            return None
        field = () if entry.errors is None else entry.errors.error_field
        entry.errors = DeviceErrors(error_register, field)
        return entry.errors

    def settle(self, report: DeviceReport) -> Verdict | None:
        """Take a report; its verdict, or None when it is stale (an older generation)."""
        entry = self._entries.get(report.node_id)
        if entry is None or report.generation != entry.generation:
            return None
        expected = self.expected[report.node_id]
        if report.identity is None and report.failure is None and not entry.heard:
            verdict = Verdict(
                VerdictKind.ABSENT,
                "not on the bus yet (no SDO answer, no boot-up, heartbeat or PDO): "
                "it will be identified when it boots",
            )
        else:
            if report.identity is not None or report.failure is not None:
                entry.heard = True  # it answered
            why = report.failure.message if report.failure else report.unanswered or ""
            verdict = assess(
                report.identity, expected, why, expected_device_type=report.expected_device_type
            )
        entry.verdict = verdict
        entry.identity = report.identity
        if report.identity is None:
            entry.status = DeviceStatus.ABSENT
            entry.failures += 1
        else:
            entry.failures = 0
            entry.errors = report.errors
            entry.status = DeviceStatus.READY if verdict.usable else DeviceStatus.NOT_USED
        return verdict


def report_json(report: DeviceReport) -> dict[str, Any]:
    """The fields of the `device-identified` event."""
    return {
        "node": report.node_id,
        "identity": None if report.identity is None else report.identity.as_json(),
        "errors": None if report.errors is None else report.errors.as_json(),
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
