"""`RobotProgram`: the robot program of the fake EFORT controller, behind the mailbox.

No sockets: the program is its register image (`registers`, 41 holding registers from
the mailbox base), its pose, and what it does when a write changes register 14. It then
reads the target from 0-13, acknowledges (register 20 = sequence, 21 = MOVING), moves
the Cartesian pose linearly to the target as `step(dt_s)` is called (position at
`speed_mm_s`, each angle on the circle at `speed_deg_s`, all finishing together), and
sets 21 = ARRIVED. `status()` is what the status telegram reports of it. `FakeRobot`
(drivers.efort.fake_robot) serves it on the two channels of interfaces §5; a test can
also drive it directly with `write` and `step` (the acknowledgement is an asyncio task,
so that needs a running loop).

Error codes (register 22): `ERROR_NOT_READY` (a target came while an interlock was
active; nothing moved), `ERROR_BAD_COMMAND` (command not 0, 1, 2), `ERROR_STOPPED` (an
interlock appeared during the motion; the robot stopped). Command 0 is acknowledged and
leaves the program IDLE.

The faults it obeys (`ProgramFaults`, read afresh at every use so that a change at
runtime takes effect at once):

* `never_acknowledge`: record the target, never acknowledge.
* `drop_mid_handshake`: record the target, then call `_drop_link()` instead of
  acknowledging (the Modbus side closes its connections). The sequence is then ignored
  for good (a robot program that saw its link die).
* `acknowledge_delay_ms`: acknowledge slowly.
* `alarm` (error text; alarm byte 1), `estop` (byte 23 = 0), `manual_mode` (mode 1),
  `servo_off` (byte 25 = 0): reported by `status()`; any of them is an interlock.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from drivers.efort.registers import (
    REG_ACK,
    REG_ERROR,
    REG_SEQUENCE,
    REG_STATE,
    TARGET_REGISTER_COUNT,
    Command,
    ProgramState,
    WordOrder,
    decode_target_registers,
)
from drivers.efort.telegram import (
    ERROR_TEXT_LEN,
    Pose,
    RobotMode,
    RobotStatus,
    interlock_reason,
)

REGISTER_COUNT = 41

ERROR_NOT_READY = 1
ERROR_BAD_COMMAND = 2
ERROR_STOPPED = 3

DEFAULT_HOME = Pose(800.0, 0.0, 1200.0, 0.0, 90.0, 0.0)
_HOME_JOINTS_DEG = (0.0, -90.0, 180.0, 0.0, 90.0, 0.0, 0.0)


class ProgramFaults(Protocol):
    """The faults the program obeys (`drivers.efort.fake_robot.Faults` has them)."""

    never_acknowledge: bool
    drop_mid_handshake: bool
    acknowledge_delay_ms: float
    alarm: str | None
    estop: bool
    manual_mode: bool
    servo_off: bool


FaultsT = TypeVar("FaultsT", bound=ProgramFaults)


@dataclass(frozen=True)
class ReceivedTarget:
    """A target the robot program saw (register 14 changed), at monotonic `time_s`."""

    pose: Pose
    command: int
    flags: int
    sequence: int
    time_s: float
    # What the placement judge (the simulated rig's truth) said of this target, if any.
    verdict: object = None


def _wrap_deg(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


class RobotProgram(Generic[FaultsT]):
    """The program behind the mailbox; see the module docstring.

    The keywords are `FakeRobot`'s, which gives their defaults and checks that the
    speeds are positive. `faults` is kept by reference: whoever holds the same object
    changes the program's behaviour with it.
    """

    def __init__(
        self,
        faults: FaultsT,
        *,
        word_order: WordOrder,
        home_pose: Pose,
        speed_mm_s: float,
        speed_deg_s: float,
        clock: Callable[[], float],
        judge: Callable[[Pose, int], object] | None,
    ) -> None:
        self.faults = faults
        self.speed_mm_s = speed_mm_s
        self.speed_deg_s = speed_deg_s
        self._word_order: WordOrder = word_order
        self._clock = clock
        self._judge = judge
        self.pose = home_pose
        self.received: list[ReceivedTarget] = []
        self.registers: list[int] = [0] * REGISTER_COUNT
        self._motion_target: Pose | None = None
        self._started_s = clock()
        self._acknowledging: set[asyncio.Task[None]] = set()

    # -- the robot's state -----------------------------------------------------------

    @property
    def program_state(self) -> ProgramState:
        return ProgramState(self.registers[REG_STATE])

    @property
    def acknowledged_sequence(self) -> int:
        return self.registers[REG_ACK]

    @property
    def error_code(self) -> int:
        return self.registers[REG_ERROR]

    @property
    def moving(self) -> bool:
        return self._motion_target is not None

    def status(self) -> RobotStatus:
        """What the status telegram reports now."""
        f = self.faults
        return RobotStatus(
            alarm_active=f.alarm is not None,
            estop_clear=not f.estop,
            authority_held=True,
            servo_enabled=not f.servo_off,
            axes_moving=self.moving,
            program_running=True,
            program_loaded=True,
            program_paused=False,
            mode=RobotMode.MANUAL if f.manual_mode else RobotMode.REMOTE,
            speed_override_pct=100,
            project_name="RODFEED",
            program_name="MAILBOX",
            error_text=(f.alarm or "").encode("ascii", "replace")[:ERROR_TEXT_LEN].decode(),
            joint_positions=_HOME_JOINTS_DEG,
            x_mm=self.pose.x_mm,
            y_mm=self.pose.y_mm,
            z_mm=self.pose.z_mm,
            a_deg=self.pose.a_deg,
            b_deg=self.pose.b_deg,
            c_deg=self.pose.c_deg,
            device_run_time=int(self._clock() - self._started_s),
        )

    # -- the mailbox -----------------------------------------------------------------

    def write(self, offset: int, values: Sequence[int]) -> None:
        """A write of `values` from register `offset` (relative to the base)."""
        new = list(self.registers)
        new[offset : offset + len(values)] = [int(v) for v in values]
        old_sequence = self.registers[REG_SEQUENCE]
        self.registers = new
        if offset <= REG_SEQUENCE < offset + len(values) and new[REG_SEQUENCE] != old_sequence:
            self._on_new_sequence(new[REG_SEQUENCE])

    def _drop_link(self) -> None:
        """The link to the gateway dies before the acknowledgement (`drop_mid_handshake`);
        a program without a link has nothing to drop."""

    def _on_new_sequence(self, sequence: int) -> None:
        target = decode_target_registers(self.registers[:TARGET_REGISTER_COUNT], self._word_order)
        self.received.append(
            ReceivedTarget(
                pose=target.pose,
                command=target.command,
                flags=target.flags,
                sequence=sequence,
                time_s=self._clock(),
                verdict=None if self._judge is None else self._judge(target.pose, target.command),
            )
        )
        if self.faults.drop_mid_handshake:
            self._drop_link()
            return
        if self.faults.never_acknowledge:
            return
        task = asyncio.create_task(self._acknowledge(sequence, target.pose, target.command))
        self._acknowledging.add(task)
        task.add_done_callback(self._acknowledging.discard)

    async def _acknowledge(self, sequence: int, pose: Pose, command: int) -> None:
        if self.faults.acknowledge_delay_ms > 0:
            await asyncio.sleep(self.faults.acknowledge_delay_ms / 1e3)
        if self.registers[REG_SEQUENCE] != sequence:
            return  # superseded while we waited; the newer sequence is handled on its own
        self.registers[REG_ACK] = sequence
        if interlock_reason(self.status()) is not None:
            self._set_program(ProgramState.ERROR, ERROR_NOT_READY)
        elif command == Command.NONE:
            self._set_program(ProgramState.IDLE, 0)
        elif command not in (Command.FEED, Command.UNLOAD):
            self._set_program(ProgramState.ERROR, ERROR_BAD_COMMAND)
        else:
            self._motion_target = pose
            self._set_program(ProgramState.MOVING, 0)

    def _set_program(self, state: ProgramState, error_code: int) -> None:
        self.registers[REG_STATE] = int(state)
        self.registers[REG_ERROR] = error_code
        if state is not ProgramState.MOVING:
            self._motion_target = None

    # -- motion ----------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Move `dt_s` seconds further towards the target, if there is one."""
        target = self._motion_target
        if target is None:
            return
        if interlock_reason(self.status()) is not None:
            self._set_program(ProgramState.ERROR, ERROR_STOPPED)
            return
        now, goal = self.pose.as_tuple(), target.as_tuple()
        deltas = [g - n for g, n in zip(goal[:3], now[:3], strict=True)]
        deltas += [_wrap_deg(g - n) for g, n in zip(goal[3:], now[3:], strict=True)]
        distance_mm = math.hypot(*deltas[:3])
        angle_deg = max(abs(d) for d in deltas[3:])
        # Linear in all six coordinates together: every one arrives at the same time.
        remaining_s = max(distance_mm / self.speed_mm_s, angle_deg / self.speed_deg_s)
        if remaining_s <= dt_s:
            self.pose = target
            self._set_program(ProgramState.ARRIVED, 0)
            return
        fraction = dt_s / remaining_s
        moved = [n + fraction * d for n, d in zip(now, deltas, strict=True)]
        moved[3:] = [_wrap_deg(a) for a in moved[3:]]
        self.pose = Pose(*moved)
