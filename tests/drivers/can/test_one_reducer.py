"""`rodfeed replay` and the live gateway drive the same CAN reducer.

One candump log, fed to both: to the live gateway through a CAN port that hands it the
log's frames one at a time, with the log's timestamps as the gateway's clock (and the
fake EFORT robot on loopback), and to `rodfeed replay`. Frame by frame, the gateway
must send exactly the NMT starts the reducer asks for; request by request, its answers
must be what replay judged: the same refusal, or a target sent, equal to replay's.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from config import RodfeedConfig, load_config
from drivers.can.bus import PortHealth
from drivers.can.events import classify
from drivers.can.frames import Frame
from drivers.can.plc_frames import PlcAnswer
from drivers.can.reducer import CanReducer, Send
from drivers.efort.fake_robot import FakeRobot
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.lifecycle import AsyncLifecycle
from gateway.offline import replay
from gateway.service.root import Gateway, Links
from gateway.shared import models
from tests.support import deadline
from tests.support.paths import CAN_LOGS

FIXTURES = CAN_LOGS
LOGS = ["feed_ok", "stale_sensor", "preop_drop", "out_of_range", "malformed", "retransmission"]


@dataclass
class LogPort(AsyncLifecycle):
    """A CanPort over a recorded log: the next frame only once the gateway is idle."""

    frames_in: list[Frame]
    set_clock: Callable[[float], None]
    idle: Callable[[], bool] = lambda: True
    sent: list[tuple[int, Frame]] = field(default_factory=list)
    index: int = -1

    async def _on_enter(self) -> None:
        return None

    async def _on_exit(self) -> None:
        await self.close()

    async def recv(self) -> Frame:
        raise NotImplementedError

    async def frames(self) -> AsyncIterator[Frame]:
        for index, frame in enumerate(self.frames_in):
            await deadline.eventually(self.idle, 10.0, "the gateway to finish a request")
            self.index = index
            self.set_clock(frame.timestamp_s)
            yield frame
        await deadline.eventually(self.idle, 10.0, "the last request")
        self.index = len(self.frames_in)

    async def send(self, frame: Frame) -> None:
        self.sent.append((self.index, frame))

    async def close(self) -> None:
        return None

    @property
    def health(self) -> PortHealth:
        return PortHealth(is_open=True)


def _config(tmp: Path, robot: FakeRobot, model: Path) -> RodfeedConfig:
    path = tmp / "rig.toml"
    path.write_text(
        f'[robot]\nhost = "127.0.0.1"\nstatus_port = {robot.status_port}\n'
        f"modbus_port = {robot.modbus_port}\nstatus_period_ms = 20\nstatus_timeout_ms = 500\n"
        f"acknowledge_timeout_ms = 2000\narrival_timeout_ms = 5000\npoll_period_ms = 5\n"
        f'[compensation]\nmodel = "{model}"\n[paths]\nstate_dir = "{tmp / "state"}"\n'
        "[service]\nstate_period_ms = 200\n"
    )
    return load_config(path, environ={})


def _live(config: RodfeedConfig, frames: list[Frame], robot: FakeRobot) -> tuple[LogPort, Gateway]:
    now = [frames[0].timestamp_s]
    port = LogPort(frames, lambda t: now.__setitem__(0, t))
    status = StatusClient(config.robot)
    gateway = Gateway(
        config, Links(port, status, MailboxClient(config.robot, status)), clock=lambda: now[0]
    )
    port.idle = lambda: gateway.cycle.idle
    return port, gateway


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", LOGS)
async def test_replay_and_the_live_gateway_answer_alike(
    tmp_path: Path, model: Path, name: str
) -> None:
    frames = list(replay.log_frames(FIXTURES / f"{name}.log"))

    async with FakeRobot(speed_mm_s=50_000.0, speed_deg_s=5_000.0) as robot:
        config = _config(tmp_path, robot, model)
        port, gateway = _live(config, frames, robot)
        stop = asyncio.Event()
        ready = asyncio.Event()
        idle = port.idle
        # The log starts once the robot's telegram is there, as on a rig in service.
        port.idle = lambda: ready.is_set() and idle()
        task = asyncio.create_task(gateway.run(stop))
        await deadline.eventually(lambda: gateway.links.status.connected, 5.0, "robot")
        ready.set()
        await deadline.eventually(lambda: port.index == len(frames), 60.0, "the log")
        stop.set()
        await task
        sent, received = port.sent, list(robot.received)
    predictor = models.load_predictor(config, model)
    lines = list(replay.replay(config, iter(frames), predictor))

    # Frame by frame: the NMT starts the reducer asks for, and nothing else but answers.
    reducer = CanReducer(
        config.can, config.sensors, nmt_poll_period_s=config.service.nmt_poll_period_ms / 1e3
    )
    expected_nmt: list[tuple[int, Frame]] = [
        (-1, out.frame) for out in reducer.start(frames[0].timestamp_s) if isinstance(out, Send)
    ]
    for index, frame in enumerate(frames):
        for out in reducer.step(frame, frame.timestamp_s):
            if isinstance(out, Send):
                expected_nmt.append((index, out.frame))
    layout = reducer.layout
    live_nmt = [(i, f) for i, f in sent if f.arbitration_id == layout.nmt_id]
    assert live_nmt[1:] == expected_nmt[1:]  # the start-up NMT goes before the first frame
    assert live_nmt[0][1] == expected_nmt[0][1]

    # Request by request: what replay judged is what the PLC heard.
    answers: dict[int, list[tuple[int, int]]] = {}
    for index, frame in sent:
        event = classify(frame, layout)
        if isinstance(event, PlcAnswer):
            answers.setdefault(index, []).append((event.sequence, int(event.outcome)))
    targets = iter(received)
    assert lines, "the log has requests"
    for line in lines:
        index = next(
            i
            for i, f in enumerate(frames)
            if f.timestamp_s == line["time"] and f.arbitration_id == layout.plc_request_id
        )
        heard = [code for sequence, code in answers.get(index, []) if sequence == line["sequence"]]
        if line["retransmission"]:
            continue  # answered again with what the first heard (test_gateway covers it)
        if line["outcome"] == "refused":
            assert heard == [line["reason"]], (name, line, heard)
        else:
            assert heard[:1] == [0x00], (name, line, heard)
            sent_pose = next(targets).pose.as_tuple()
            want = [line["target"][k] for k in "xyzabc"]
            np.testing.assert_allclose(sent_pose[:3], want[:3], atol=1e-3)
