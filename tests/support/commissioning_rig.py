"""A commissioning run on the simulated rig, for the tests that drive the real guide
(`rodfeed commission --auto` as a process of its own): the gateway in process with a
real Mosquitto, and a test "operator" who drives the rig to the pose the guide shows.

`commissioning_rig` yields the running `System` with the operator at work; the guide's
configuration is the gateway's own (``rodfeed.toml`` in the test's directory, with the
operator's credentials); `guide_process` starts the guide, `teaching_labels` reads what
the teaching file holds.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np

from compensation.errors import TeachingDataError
from compensation.teaching import parse_teaching_csv
from drivers.efort.telegram import Pose
from drivers.sim.motion import Hold, Motion, MoveTo, SensorValues
from drivers.sim.truth import GroundTruth
from gateway.commissioning import guide
from tests.support.broker import Broker, Observer
from tests.support.cli import RODFEED
from tests.support.gateway_harness import System, running_system, wait_for

OPERATOR = ("operator", "s3cret")
"""The broker's user for the gateway and the guide (`broker_factory(credentials=…)`)."""


class OperatorDrive(Motion):
    """The rig as the operator drives it: to each target in `move_s`, then held."""

    def __init__(self, start: SensorValues, move_s: float) -> None:
        super().__init__(start, [Hold(1e6)])
        self._leg = Motion(start, [Hold(1e6)])
        self._leg_start_s = 0.0
        self._now_s = 0.0
        self.move_s = move_s

    def go(self, target: SensorValues) -> None:
        here = self._leg.true_values_at(self._now_s - self._leg_start_s)
        self._leg = Motion(here, [MoveTo(self.move_s, *target), Hold(1e6)])
        self._leg_start_s = self._now_s

    def true_values_at(self, t_s: float) -> SensorValues:
        self._now_s = t_s
        return self._leg.true_values_at(t_s - self._leg_start_s)


async def operate(observer: Observer, drive: OperatorDrive, system: System, seed: int) -> None:
    """Drives the rig to the pose the guide shows (a little off, as an operator stops),
    and jogs the robot to where the rod really is there (the truth, with teaching noise)."""
    robot, config = system.robot, system.config
    truth = GroundTruth.from_seed(config.rig, seed)
    rng = np.random.default_rng(seed)
    w = config.working_range
    limits = (w.height_mm, w.translation_mm, w.angle_deg)
    current = None
    while True:
        progress = list(observer.on(f"rodfeed/{config.rig_id}/commissioning"))
        nxt = json.loads(progress[-1].payload)["next"] if progress else None
        if nxt is not None and nxt["label"] != current:
            current = nxt["label"]
            off = rng.uniform(-1, 1, 3) * (0.3, 0.3, 0.05)
            planned = (nxt["height_mm"], nxt["translation_mm"], nxt["angle_deg"])
            # No further than the end stops: many planned poses sit on the range's edge.
            target = SensorValues(
                *(
                    min(max(v + o, box.min), box.max)
                    for v, o, box in zip(planned, off, limits, strict=True)
                )
            )
            drive.go(target)
            robot.pose = Pose(*truth.teach(np.array([target]), rng)[0].tolist())
        await asyncio.sleep(0.05)


def guide_config(broker: Broker) -> str:
    """The gateway's `[mqtt]` and sensors for a commissioning run (its extra_config)."""
    user, password = broker.credentials or OPERATOR
    return f"""
[mqtt]
enabled = true
host = "{broker.host}"
port = {broker.port}
username = "{user}"
password = "{password}"
allow_commissioning_commands = true
# The operator drives the rig from pose to pose in 0.4 s (a test, not a rig): readings
# that fast are not sensor jumps here.
[sensors.lift]
max_rate_per_s = 100000.0
[sensors.translation]
max_rate_per_s = 100000.0
[sensors.angle]
max_rate_per_s = 100000.0
"""


@contextlib.asynccontextmanager
async def commissioning_rig(
    tmp: Path, broker: Broker, plan: guide.Plan, model: Path, seed: int = 3
) -> AsyncIterator[System]:
    """The gateway (method `kinematic`, no model yet at `model`) on a simulated rig that
    starts 30 mm from the plan's first pose, the robot connected, the operator at work."""
    first = plan.teach[0]
    drive = OperatorDrive(
        SensorValues(first.height_mm + 30, first.translation_mm, first.angle_deg), 0.4
    )
    async with running_system(
        tmp,
        model=model,
        extra_config=guide_config(broker),
        compensation_extra='default_method = "kinematic"',
        motion=drive,
        wait_ready=False,
    ) as system:
        await wait_for(lambda: system.gateway.links.status.connected, 5.0, "robot")
        observer = Observer(broker).connect(f"rodfeed/{system.config.rig_id}/commissioning")
        operator = asyncio.create_task(operate(observer, drive, system, seed))
        try:
            yield system
        finally:
            operator.cancel()
            await asyncio.wait([operator])
            observer.close()


def guide_process(config_path: Path, plan_path: Path) -> subprocess.Popen[str]:
    """``rodfeed commission PLAN --auto`` with the gateway's configuration."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    return subprocess.Popen(
        [RODFEED, "commission", str(plan_path), "--config", str(config_path), "--auto"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        env=env,
    )


def teaching_labels(path: Path) -> list[str]:
    text = path.read_text() if path.exists() else ""
    try:
        return [v[0] for v in parse_teaching_csv(text).extra_values]
    except TeachingDataError:  # no row yet, or a row being appended as we read
        return []
