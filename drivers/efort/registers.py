"""The target mailbox's registers (interfaces §5): a pure codec, no sockets.

Register map, relative to `RobotConfig.mailbox_base_register`::

    0-11  X, Y, Z, A, B, C   float32, two registers each (word order configurable)
    12    configuration flags (passed through)
    13    command: 0 none, 1 feed (place a rod), 2 unload (pick a rod)
    14    sequence number; the robot program acts when it changes
    20    acknowledged sequence      (written by the robot program)
    21    program state: 0 idle, 1 moving, 2 arrived, 3 error
    22    program error code

Used by the gateway's `MailboxClient` (drivers.efort.mailbox) and by the fake robot's
program (drivers.efort.fake_program), so both sides read the same layout.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np

from compensation.evaluation import point_errors
from drivers.efort import RobotProtocolError
from drivers.efort.telegram import Pose

WordOrder = Literal["high_first", "low_first"]

REG_POSE = 0
REG_FLAGS = 12
REG_COMMAND = 13
REG_SEQUENCE = 14
REG_ACK = 20
REG_STATE = 21
REG_ERROR = 22
TARGET_REGISTER_COUNT = 14
REPLY_REGISTER_COUNT = 3
MAILBOX_SPAN = 23

_FLOAT32_MAX = 3.4028234663852886e38


class Command(IntEnum):
    """Register 13."""

    NONE = 0
    FEED = 1
    UNLOAD = 2


class ProgramState(IntEnum):
    """Register 21, written by the robot program."""

    IDLE = 0
    MOVING = 1
    ARRIVED = 2
    ERROR = 3


@dataclass(frozen=True)
class MailboxTarget:
    """Registers 0-13 decoded. `command` stays a raw int: the robot side decides what an
    unknown command means."""

    pose: Pose
    flags: int
    command: int


@dataclass(frozen=True)
class MailboxReply:
    """Registers 20-22 decoded."""

    acknowledged_sequence: int
    state: ProgramState
    error_code: int


def check_u16(value: int, what: str) -> None:
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{what} {value} is not a uint16")


def float32_to_registers(value: float, word_order: WordOrder = "high_first") -> tuple[int, int]:
    """The two registers of an IEEE-754 float32, in the mailbox's word order."""
    if not math.isfinite(value) or abs(value) > _FLOAT32_MAX:
        raise ValueError(f"{value} cannot be sent as a finite float32")
    high, low = struct.unpack(">HH", struct.pack(">f", value))
    return (high, low) if word_order == "high_first" else (low, high)


def registers_to_float32(first: int, second: int, word_order: WordOrder = "high_first") -> float:
    high, low = (first, second) if word_order == "high_first" else (second, first)
    value: float = struct.unpack(">f", struct.pack(">HH", high, low))[0]
    return value


def encode_target_registers(
    pose: Pose, flags: int, command: Command, word_order: WordOrder = "high_first"
) -> list[int]:
    """Registers 0-13: six float32 (X..C), the flags, the command."""
    check_u16(flags, "configuration flags")
    registers: list[int] = []
    for value in pose.as_tuple():
        registers.extend(float32_to_registers(value, word_order))
    registers.append(flags)
    registers.append(int(Command(command)))
    return registers


def decode_target_registers(
    registers: Sequence[int], word_order: WordOrder = "high_first"
) -> MailboxTarget:
    """Registers 0-13 back into a target (the fake robot's side)."""
    if len(registers) != TARGET_REGISTER_COUNT:
        raise RobotProtocolError(
            f"target block has {len(registers)} registers, expected {TARGET_REGISTER_COUNT}"
        )
    values = [
        registers_to_float32(registers[i], registers[i + 1], word_order) for i in range(0, 12, 2)
    ]
    return MailboxTarget(
        pose=Pose(*values), flags=registers[REG_FLAGS], command=registers[REG_COMMAND]
    )


def decode_reply_registers(registers: Sequence[int]) -> MailboxReply:
    """Registers 20-22."""
    if len(registers) != REPLY_REGISTER_COUNT:
        raise RobotProtocolError(
            f"reply block has {len(registers)} registers, expected {REPLY_REGISTER_COUNT}"
        )
    ack, state_raw, code = registers
    try:
        state = ProgramState(state_raw)
    except ValueError:
        raise RobotProtocolError(
            f"program state {state_raw} in register {REG_STATE} is not 0..3"
        ) from None
    return MailboxReply(acknowledged_sequence=ack, state=state, error_code=code)


def encode_reply_registers(reply: MailboxReply) -> list[int]:
    """Registers 20-22 (the fake robot's side)."""
    check_u16(reply.acknowledged_sequence, "acknowledged sequence")
    check_u16(reply.error_code, "error code")
    return [reply.acknowledged_sequence, int(reply.state), reply.error_code]


def next_sequence(sequence: int) -> int:
    """The sequence after `sequence`, wrapping at 16 bits."""
    return (sequence + 1) & 0xFFFF


def pose_error(target: Pose, actual: Pose) -> tuple[float, float]:
    """(position error in mm, orientation error in degrees as one rotation angle).

    Orientations are compared as rotations: the Z-Y-Z triplets are singular at B = 0,
    where equal orientations can differ by tens of degrees in A and C.
    """
    position_mm, angle_deg = point_errors(
        np.array([actual.as_tuple()]), np.array([target.as_tuple()])
    )
    return float(position_mm[0]), float(angle_deg[0])
