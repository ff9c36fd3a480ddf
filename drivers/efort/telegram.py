"""The status telegram of interfaces §5: pure codecs, no sockets.

The request is 38 bytes, the reply 788, both little-endian with every field at the
fixed offset the spec gives (the layout a public client library reads from EFORT
ER-series controllers with KEBA control). Offsets are spelled out below rather than
derived from one packed format string, so that each one can be checked against §5.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum

from drivers.efort import RobotProtocolError

HEAD = b"MessageHead"
TAIL = b"MessageTail"
MARKER_LEN = 16
STATUS_COMMAND = 1001

REQUEST_LEN = 38
REPLY_LEN = 788

JOINTS = 7
IO_COUNT = 32
NAME_LEN = 32
ERROR_TEXT_LEN = 128

# Reply offsets (interfaces §5).
OFF_LENGTH = 16
OFF_COMMAND = 18
OFF_HEARTBEAT = 20
OFF_FLAGS = 22  # eight single bytes, 22..29
OFF_MODE = 30
OFF_SPEED_OVERRIDE = 32
OFF_DIGITAL_OUTPUTS = 34
OFF_DIGITAL_INPUTS = 66
# Bytes 98..99 are not described by §5; they are sent as zero and ignored.
OFF_INT_OUTPUTS = 100
OFF_INT_INPUTS = 228
OFF_PROJECT_NAME = 356
OFF_PROGRAM_NAME = 388
OFF_ERROR_TEXT = 420
OFF_JOINT_POSITIONS = 548
OFF_POSE = 576
OFF_JOINT_SPEEDS = 600
OFF_JOINT_ACCELERATIONS = 628
OFF_JOINT_JERKS = 656
OFF_JOINT_TORQUES = 684
OFF_DIRECTION_COUNTS = 712
OFF_AXIS_RUN_TIMES = 740
OFF_DEVICE_RUN_TIME = 768
OFF_REPLY_TAIL = 772
OFF_REQUEST_TAIL = 22

_U16 = struct.Struct("<H")
_I32 = struct.Struct("<i")
_FLAGS = struct.Struct("<8B")
_F32x7 = struct.Struct("<7f")
_F32x6 = struct.Struct("<6f")
_I32x7 = struct.Struct("<7i")
_I32x32 = struct.Struct("<32i")

_HEAD_FIELD = HEAD.ljust(MARKER_LEN, b"\0")
_TAIL_FIELD = TAIL.ljust(MARKER_LEN, b"\0")


class RobotMode(IntEnum):
    """Operating mode at byte 30. Only REMOTE and AUTOMATIC allow the gateway to move it."""

    MANUAL = 1
    AUTOMATIC = 2
    REMOTE = 3


@dataclass(frozen=True)
class Pose:
    """A Cartesian pose of the tool: position in mm, Euler angles A, B, C in degrees."""

    x_mm: float
    y_mm: float
    z_mm: float
    a_deg: float
    b_deg: float
    c_deg: float

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        return (self.x_mm, self.y_mm, self.z_mm, self.a_deg, self.b_deg, self.c_deg)


def _zeros(n: int) -> tuple[float, ...]:
    return (0.0,) * n


def _int_zeros(n: int) -> tuple[int, ...]:
    return (0,) * n


@dataclass(frozen=True)
class RobotStatus:
    """One decoded status reply.

    The flags follow the spec's "1 = ..." literally where safety depends on them: the
    e-stop, servo and authority flags are true only for the byte value 1, while any
    non-zero alarm byte counts as an alarm. Joint values (positions, speeds, ...) are in
    the controller's units (degrees for rotary axes, mm for a linear external axis); the
    units of the run times are not given by §5 and are passed through.
    """

    heartbeat: int = 0
    alarm_active: bool = False
    estop_clear: bool = False
    authority_held: bool = False
    servo_enabled: bool = False
    axes_moving: bool = False
    program_running: bool = False
    program_loaded: bool = False
    program_paused: bool = False
    mode: RobotMode = RobotMode.MANUAL
    speed_override_pct: int = 0
    digital_outputs: tuple[int, ...] = field(default=_int_zeros(IO_COUNT))
    digital_inputs: tuple[int, ...] = field(default=_int_zeros(IO_COUNT))
    int_outputs: tuple[int, ...] = field(default=_int_zeros(IO_COUNT))
    int_inputs: tuple[int, ...] = field(default=_int_zeros(IO_COUNT))
    project_name: str = ""
    program_name: str = ""
    error_text: str = ""
    joint_positions: tuple[float, ...] = field(default=_zeros(JOINTS))
    x_mm: float = 0.0
    y_mm: float = 0.0
    z_mm: float = 0.0
    a_deg: float = 0.0
    b_deg: float = 0.0
    c_deg: float = 0.0
    joint_speeds: tuple[float, ...] = field(default=_zeros(JOINTS))
    joint_accelerations: tuple[float, ...] = field(default=_zeros(JOINTS))
    joint_jerks: tuple[float, ...] = field(default=_zeros(JOINTS))
    joint_torques: tuple[float, ...] = field(default=_zeros(JOINTS))
    direction_counts: tuple[int, ...] = field(default=_int_zeros(JOINTS))
    axis_run_times: tuple[int, ...] = field(default=_int_zeros(JOINTS))
    device_run_time: int = 0

    def __post_init__(self) -> None:
        # The telegram has fixed-size arrays; catching a wrong length here keeps the
        # encoder from silently truncating or padding.
        for name, length in (
            ("digital_outputs", IO_COUNT),
            ("digital_inputs", IO_COUNT),
            ("int_outputs", IO_COUNT),
            ("int_inputs", IO_COUNT),
            ("joint_positions", JOINTS),
            ("joint_speeds", JOINTS),
            ("joint_accelerations", JOINTS),
            ("joint_jerks", JOINTS),
            ("joint_torques", JOINTS),
            ("direction_counts", JOINTS),
            ("axis_run_times", JOINTS),
        ):
            value = getattr(self, name)
            if len(value) != length:
                raise ValueError(f"{name} needs {length} values, got {len(value)}")

    @property
    def pose(self) -> Pose:
        return Pose(self.x_mm, self.y_mm, self.z_mm, self.a_deg, self.b_deg, self.c_deg)

    def interlock_reason(self) -> str | None:
        return interlock_reason(self)


def interlock_reason(status: RobotStatus) -> str | None:
    """Why the robot must not be moved now, or None when it may (interfaces §5)."""
    if not status.estop_clear:
        return "emergency stop is active"
    if status.alarm_active:
        text = status.error_text.strip()
        return f"robot alarm: {text}" if text else "robot alarm is active"
    if not status.servo_enabled:
        return "servo is off"
    if status.mode not in (RobotMode.REMOTE, RobotMode.AUTOMATIC):
        return f"robot is in {status.mode.name.lower()} mode (needs remote or automatic)"
    return None


def _new_telegram(length: int, tail_offset: int, heartbeat: int) -> bytearray:
    """A telegram of `length` zero bytes but for its envelope: head, length, command,
    `heartbeat` and tail (request and reply share it)."""
    if not 0 <= heartbeat <= 0xFFFF:
        raise ValueError(f"heartbeat {heartbeat} is not a uint16")
    out = bytearray(length)
    out[0:MARKER_LEN] = _HEAD_FIELD
    _U16.pack_into(out, OFF_LENGTH, length)
    _U16.pack_into(out, OFF_COMMAND, STATUS_COMMAND)
    _U16.pack_into(out, OFF_HEARTBEAT, heartbeat)
    out[tail_offset : tail_offset + MARKER_LEN] = _TAIL_FIELD
    return out


def _check_envelope(data: bytes, length: int, tail_offset: int, what: str) -> None:
    """`RobotProtocolError` unless `data` is `length` bytes in the envelope of §5."""
    if len(data) != length:
        raise RobotProtocolError(f"{what} is {len(data)} bytes, expected {length}")
    _check_marker(data, 0, _HEAD_FIELD, "head")
    _check_marker(data, tail_offset, _TAIL_FIELD, "tail")
    _check_u16(data, OFF_LENGTH, length, "length")
    _check_u16(data, OFF_COMMAND, STATUS_COMMAND, "command")


def encode_status_request(heartbeat: int) -> bytes:
    """The 38-byte status request carrying `heartbeat` (uint16)."""
    return bytes(_new_telegram(REQUEST_LEN, OFF_REQUEST_TAIL, heartbeat))


def decode_status_request(data: bytes) -> int:
    """The heartbeat of a valid 38-byte request (used by the fake robot)."""
    _check_envelope(data, REQUEST_LEN, OFF_REQUEST_TAIL, "status request")
    heartbeat: int = _U16.unpack_from(data, OFF_HEARTBEAT)[0]
    return heartbeat


def _check_marker(data: bytes, offset: int, expected: bytes, what: str) -> None:
    got = bytes(data[offset : offset + MARKER_LEN])
    if got != expected:
        raise RobotProtocolError(f"bad {what} marker at byte {offset}: {got!r}")


def _check_u16(data: bytes, offset: int, expected: int, what: str) -> None:
    got = _U16.unpack_from(data, offset)[0]
    if got != expected:
        raise RobotProtocolError(f"{what} field at byte {offset} is {got}, expected {expected}")


def _text(data: bytes, offset: int, length: int) -> str:
    raw = bytes(data[offset : offset + length]).split(b"\0", 1)[0]
    # A controller with a non-ASCII program name must not take the link down.
    return raw.decode("ascii", errors="replace")


def _put_text(out: bytearray, offset: int, length: int, text: str, what: str) -> None:
    raw = text.encode("ascii")
    if len(raw) > length or b"\0" in raw:
        raise ValueError(f"{what} must be at most {length} ASCII characters without NUL")
    out[offset : offset + len(raw)] = raw


def decode_status_reply(data: bytes) -> RobotStatus:
    """Decode one 788-byte reply; `RobotProtocolError` when it breaks §5 or its Cartesian
    pose is not finite. Whether its heartbeat answers a request is the caller's check."""
    _check_envelope(data, REPLY_LEN, OFF_REPLY_TAIL, "status reply")
    mode_raw = _U16.unpack_from(data, OFF_MODE)[0]
    try:
        mode = RobotMode(mode_raw)
    except ValueError:
        raise RobotProtocolError(f"mode {mode_raw} at byte {OFF_MODE} is not 1, 2 or 3") from None
    alarm, estop, authority, servo, moving, running, loaded, paused = _FLAGS.unpack_from(
        data, OFF_FLAGS
    )
    pose = _F32x6.unpack_from(data, OFF_POSE)
    if not all(math.isfinite(v) for v in pose):
        # No controller reports a NaN or infinite pose: it is corruption, and must never
        # be taught, nor confirm an arrival. Absurd finite values are the teacher's call.
        raise RobotProtocolError(f"pose at byte {OFF_POSE} is not finite: {pose}")
    x_mm, y_mm, z_mm, a_deg, b_deg, c_deg = pose
    return RobotStatus(
        heartbeat=_U16.unpack_from(data, OFF_HEARTBEAT)[0],
        alarm_active=alarm != 0,
        estop_clear=estop == 1,
        authority_held=authority == 1,
        servo_enabled=servo == 1,
        axes_moving=moving != 0,
        program_running=running != 0,
        program_loaded=loaded != 0,
        program_paused=paused != 0,
        mode=mode,
        speed_override_pct=_U16.unpack_from(data, OFF_SPEED_OVERRIDE)[0],
        digital_outputs=tuple(data[OFF_DIGITAL_OUTPUTS : OFF_DIGITAL_OUTPUTS + IO_COUNT]),
        digital_inputs=tuple(data[OFF_DIGITAL_INPUTS : OFF_DIGITAL_INPUTS + IO_COUNT]),
        int_outputs=_I32x32.unpack_from(data, OFF_INT_OUTPUTS),
        int_inputs=_I32x32.unpack_from(data, OFF_INT_INPUTS),
        project_name=_text(data, OFF_PROJECT_NAME, NAME_LEN),
        program_name=_text(data, OFF_PROGRAM_NAME, NAME_LEN),
        error_text=_text(data, OFF_ERROR_TEXT, ERROR_TEXT_LEN),
        joint_positions=_F32x7.unpack_from(data, OFF_JOINT_POSITIONS),
        x_mm=x_mm,
        y_mm=y_mm,
        z_mm=z_mm,
        a_deg=a_deg,
        b_deg=b_deg,
        c_deg=c_deg,
        joint_speeds=_F32x7.unpack_from(data, OFF_JOINT_SPEEDS),
        joint_accelerations=_F32x7.unpack_from(data, OFF_JOINT_ACCELERATIONS),
        joint_jerks=_F32x7.unpack_from(data, OFF_JOINT_JERKS),
        joint_torques=_F32x7.unpack_from(data, OFF_JOINT_TORQUES),
        direction_counts=_I32x7.unpack_from(data, OFF_DIRECTION_COUNTS),
        axis_run_times=_I32x7.unpack_from(data, OFF_AXIS_RUN_TIMES),
        device_run_time=_I32.unpack_from(data, OFF_DEVICE_RUN_TIME)[0],
    )


def _check_float32(values: tuple[float, ...], what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{what} contains a non-finite value {v}")


def encode_status_reply(status: RobotStatus, heartbeat: int) -> bytes:
    """The 788-byte reply for `status`, echoing `heartbeat` (used by the fake robot).

    `status.heartbeat` is ignored: the fake answers with the request's counter.
    """
    try:
        return _encode_status_reply(status, heartbeat)
    except struct.error as exc:
        raise ValueError(f"status does not fit the telegram: {exc}") from exc


def _encode_status_reply(status: RobotStatus, heartbeat: int) -> bytes:
    out = _new_telegram(REPLY_LEN, OFF_REPLY_TAIL, heartbeat)
    _FLAGS.pack_into(
        out,
        OFF_FLAGS,
        int(status.alarm_active),
        int(status.estop_clear),
        int(status.authority_held),
        int(status.servo_enabled),
        int(status.axes_moving),
        int(status.program_running),
        int(status.program_loaded),
        int(status.program_paused),
    )
    _U16.pack_into(out, OFF_MODE, int(status.mode))
    _U16.pack_into(out, OFF_SPEED_OVERRIDE, status.speed_override_pct)
    out[OFF_DIGITAL_OUTPUTS : OFF_DIGITAL_OUTPUTS + IO_COUNT] = bytes(status.digital_outputs)
    out[OFF_DIGITAL_INPUTS : OFF_DIGITAL_INPUTS + IO_COUNT] = bytes(status.digital_inputs)
    _I32x32.pack_into(out, OFF_INT_OUTPUTS, *status.int_outputs)
    _I32x32.pack_into(out, OFF_INT_INPUTS, *status.int_inputs)
    _put_text(out, OFF_PROJECT_NAME, NAME_LEN, status.project_name, "project_name")
    _put_text(out, OFF_PROGRAM_NAME, NAME_LEN, status.program_name, "program_name")
    _put_text(out, OFF_ERROR_TEXT, ERROR_TEXT_LEN, status.error_text, "error_text")
    pose = status.pose.as_tuple()
    _check_float32(pose, "pose")
    _F32x7.pack_into(out, OFF_JOINT_POSITIONS, *status.joint_positions)
    _F32x6.pack_into(out, OFF_POSE, *pose)
    _F32x7.pack_into(out, OFF_JOINT_SPEEDS, *status.joint_speeds)
    _F32x7.pack_into(out, OFF_JOINT_ACCELERATIONS, *status.joint_accelerations)
    _F32x7.pack_into(out, OFF_JOINT_JERKS, *status.joint_jerks)
    _F32x7.pack_into(out, OFF_JOINT_TORQUES, *status.joint_torques)
    _I32x7.pack_into(out, OFF_DIRECTION_COUNTS, *status.direction_counts)
    _I32x7.pack_into(out, OFF_AXIS_RUN_TIMES, *status.axis_run_times)
    _I32.pack_into(out, OFF_DEVICE_RUN_TIME, status.device_run_time)
    return bytes(out)
