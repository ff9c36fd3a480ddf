"""The whole system in one process for end-to-end tests: the gateway on a CAN bus
(python-can `virtual`, or SocketCAN vcan0), the simulated rig on the same bus, the
fake EFORT robot on loopback, and optionally a real Mosquitto broker."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from compensation.kinematics import Chain
from config import RodfeedConfig, load_config
from config.links import CanConfig
from drivers.can.bus import PythonCanPort
from drivers.can.frames import CanLayout
from drivers.can.plc_frames import PlcAnswer, PlcCommand, encode_plc_request
from drivers.efort.fake_robot import FakeRobot, Faults
from drivers.efort.telegram import Pose
from drivers.sim.faults import Fault, RigCommand
from drivers.sim.live import run_live
from drivers.sim.motion import Hold, Motion
from drivers.sim.sensors import SensorTruth
from drivers.sim.traffic import RigOptions, SimulatedRig
from gateway.service.root import Gateway, GatewayState, Links
from tests.support import deadline

_channels = itertools.count()
FEED_AT = (150.0, 120.0, 25.0)


def write_config(
    tmp: Path,
    robot: FakeRobot,
    *,
    interface: str,
    channel: str,
    model: Path | None,
    extra: str = "",
    status_period_ms: float = 20.0,
    can_extra: str = "",
    compensation_extra: str = "",
    state_period_ms: float = 200.0,
) -> Path:
    path = tmp / "rodfeed.toml"
    model_line = f'model = "{model}"' if model else f'model = "{tmp / "no-model.json"}"'
    path.write_text(f"""
[can]
interface = "{interface}"
channel = "{channel}"
# The rig runs in the gateway's own event loop here: on a loaded CI machine a PDO can
# come a little late, and 200 ms instead of 100 keeps that from looking like a fault.
stale_after_cycles = 10
{can_extra}
[robot]
host = "127.0.0.1"
status_port = {robot.status_port}
modbus_port = {robot.modbus_port}
status_period_ms = {status_period_ms}
status_timeout_ms = 200
connect_timeout_ms = 500
acknowledge_timeout_ms = 600
arrival_timeout_ms = 5000
poll_period_ms = 10
reconnect_initial_ms = 50
reconnect_max_ms = 200
[compensation]
{model_line}
{compensation_extra}
[paths]
state_dir = "{tmp / "state"}"
[service]
state_period_ms = {state_period_ms}
{extra}
""")
    return path


@dataclass
class System:
    config: RodfeedConfig
    gateway: Gateway
    robot: FakeRobot
    rig_port: PythonCanPort
    answers: list[PlcAnswer] = field(default_factory=list)
    sequence: itertools.count[int] = field(default_factory=lambda: itertools.count(1))
    marks: dict[int, int] = field(default_factory=dict)
    # Every event the gateway published, in order (kind, fields).
    events: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    # Device faults for the simulated rig while it runs (drivers.sim.faults.RigCommand).
    rig_commands: asyncio.Queue[RigCommand] = field(default_factory=asyncio.Queue)
    # `gateway.run()` itself: a test of what must never stop the service watches it.
    gateway_task: asyncio.Task[None] | None = None

    def events_of(self, kind: str) -> list[dict[str, Any]]:
        return [fields for k, fields in self.events if k == kind]

    async def request(
        self, command: PlcCommand = PlcCommand.FEED, rod: int = 1, sequence: int | None = None
    ) -> int:
        seq = next(self.sequence) % 256 if sequence is None else sequence
        layout = CanLayout.from_config(self.config.can, self.config.sensors)
        # Answers from before this request (a wrapped sequence) are not its answers.
        self.marks.setdefault(seq, len(self.answers))
        await self.rig_port.send(encode_plc_request(command, seq, rod, layout))
        return seq

    def answers_for(self, sequence: int, since: int = 0) -> list[int]:
        return [int(a.outcome) for a in self.answers[since:] if a.sequence == sequence]

    async def wait_answer(
        self,
        sequence: int,
        final: Callable[[list[int]], bool],
        timeout_s: float = 8.0,
        since: int | None = None,
    ) -> list[int]:
        start = self.marks.get(sequence, 0) if since is None else since
        deadline = time.monotonic() + timeout_s
        while not final(self.answers_for(sequence, start)):
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"answers for {sequence}: {self.answers_for(sequence, start)} (state "
                    f"{self.gateway.state}, last {list(self.gateway.history)[-1:]})"
                )
            await asyncio.sleep(0.01)
        return self.answers_for(sequence, start)

    def forget(self, sequence: int) -> None:
        """The next request with this sequence starts its own answers."""
        self.marks.pop(sequence, None)

    async def feed(self, command: PlcCommand = PlcCommand.FEED, rod: int = 1) -> list[int]:
        seq = await self.request(command, rod)
        return await self.wait_answer(seq, lambda a: bool(a) and (a[-1] >= 0x80 or a[-1] == 2))

    async def abort_once_written(self) -> tuple[int, int]:
        """A feed request, then an abort once the robot has its target: both sequences."""
        seq = await self.request()
        await wait_for(lambda: len(self.robot.received) == 1, 3.0, "target written")
        return seq, await self.request(PlcCommand.ABORT)


def finished(answers: list[int]) -> bool:
    return bool(answers) and (answers[-1] >= 0x80 or answers[-1] == 0x02)


async def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "") -> None:
    await deadline.eventually(predicate, timeout_s, what, poll_s=0.01)


@contextlib.asynccontextmanager
async def running_system(
    tmp: Path,
    *,
    model: Path | None,
    interface: str = "virtual",
    channel: str | None = None,
    faults: Faults | None = None,
    rig_faults: Sequence[Fault] = (),
    at: Sequence[float] = FEED_AT,
    extra_config: str = "",
    mqtt: Any = None,
    wait_ready: bool = True,
    judge: Any = None,
    status_period_ms: float = 20.0,
    rig_options: RigOptions | None = None,
    can_extra: str = "",
    compensation_extra: str = "",
    motion: Motion | None = None,
    rig_commands: Sequence[RigCommand] = (),
    rig_lead_s: float = 0.0,
    rig_config: Callable[[RodfeedConfig], RodfeedConfig] | None = None,
    state_period_ms: float = 200.0,
) -> AsyncIterator[System]:
    """The system running; `rig_commands` are told to the rig before anything else
    happens (before the gateway's first frame), `rig_lead_s` is how long the rig runs
    before the gateway starts (its boot-up and boot EMCYs then go unheard), and
    `rig_config` gives the rig a configuration of its own (other node ids: the
    gateway's configured nodes that are not on the bus); `state_period_ms` is the
    gateway's `[service]` period of its retained state (200 ms: quick tests)."""
    channel = channel or f"rodfeed-test-{next(_channels)}"
    async with FakeRobot(
        faults=faults, speed_mm_s=20_000.0, speed_deg_s=3_000.0, judge=judge
    ) as robot:
        config = load_config(
            write_config(
                tmp,
                robot,
                interface=interface,
                channel=channel,
                model=model,
                extra=extra_config,
                status_period_ms=status_period_ms,
                can_extra=can_extra,
                compensation_extra=compensation_extra,
                state_period_ms=state_period_ms,
            ),
            environ={},
        )
        # The robot rests at the theoretical feed pose of where the rig stands: a pose a
        # `teach` takes (`[teaching] max_deviation_mm`), unlike the fake's home far away.
        robot.pose = Pose(*Chain.from_config(config.rig).poses(*at).tolist())
        links = Links.from_config(config)
        if mqtt is not None:
            links.mqtt = mqtt
        gateway = Gateway(config, links)
        options: RigOptions = {"heartbeat_period_s": 0.2, "faults": rig_faults}
        options.update(rig_options or {})
        rig_at = config if rig_config is None else rig_config(config)
        rig = SimulatedRig.from_config(
            rig_at,
            motion or Motion(at, [Hold(3600.0)]),
            sensors=SensorTruth.exact(rig_at.sensors),
            **options,
        )
        rig_port = PythonCanPort(CanConfig(interface=interface, channel=channel))
        system = System(config, gateway, robot, rig_port)
        for command in rig_commands:
            system.rig_commands.put_nowait(command)
        publish = gateway.publisher.event

        def record(kind: str, **fields: Any) -> None:
            system.events.append((kind, fields))
            publish(kind, **fields)

        gateway.publisher.event = record  # type: ignore[method-assign]

        def on_event(event: object) -> None:
            if isinstance(event, PlcAnswer):
                system.answers.append(event)

        stop = asyncio.Event()
        async with rig_port:
            rig_task = asyncio.create_task(
                run_live(rig, rig_port, on_event=on_event, commands=system.rig_commands), name="rig"
            )
            if rig_lead_s > 0:
                await asyncio.sleep(rig_lead_s)
            gateway_task = asyncio.create_task(gateway.run(stop), name="gateway")
            system.gateway_task = gateway_task
            try:
                if wait_ready:
                    await wait_for(
                        lambda: (
                            gateway.tracker.snapshot(time.monotonic()).all_ok
                            and gateway.links.status.connected
                        ),
                        5.0,
                        "sensors and robot",
                    )
                yield system
            finally:
                stop.set()
                with contextlib.suppress(Exception):
                    async with asyncio.timeout(10.0):
                        await gateway_task
                rig_task.cancel()
                with contextlib.suppress(BaseException):
                    await rig_task


__all__ = ["FEED_AT", "GatewayState", "System", "finished", "running_system", "wait_for"]
