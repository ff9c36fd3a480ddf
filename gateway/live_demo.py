"""`rodfeed demo`: the whole system on its embedded default, in one process.

A simulated ZDY4500LK (ground truth with machining errors, gripper sag, column
play; encoders with small coefficient and zero errors) is first taught on every
boundary line, the paper's model is fitted from that, and then the rig moves at
random over a python-can `virtual` bus, its PLC asking for a feed or an unload
at every stop. The gateway serves the requests against the fake EFORT robot on
loopback, which judges every placement against the truth. A live view shows
sensors, targets and outcomes; the summary compares where the theoretical and
the compensated targets would have put the rod. MQTT is used when the
configuration enables it, never needed.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from compensation.teaching import TeachingSet, format_teaching_csv
from config.schema import RodfeedConfig
from drivers.can.frames import PlcCommand
from drivers.efort.fake_robot import FakeRobot
from drivers.efort.telegram import Pose
from drivers.sim.faults import PlcRequestScript
from drivers.sim.motion import Motion, SensorValues, random_motion
from drivers.sim.sensors import SensorTruth
from drivers.sim.traffic import SimulatedRig
from drivers.sim.truth import (
    GroundTruth,
    PlacementVerdict,
    judge_placement,
    operator_stops,
    teach_positions,
)
from gateway import offline
from gateway.commissioning import plan
from gateway.service import FeedRecord, Gateway, Links

POSITION_TOLERANCE_MM = 2.0
ANGLE_TOLERANCE_DEG = 1.0
_channels = itertools.count()


@dataclass
class DemoResult:
    records: list[FeedRecord] = field(default_factory=list)
    compensated: list[PlacementVerdict] = field(default_factory=list)
    theoretical: list[PlacementVerdict] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        outcomes: dict[str, int] = {}
        for record in self.records:
            name = "none" if record.outcome is None else record.outcome.name.lower()
            outcomes[name] = outcomes.get(name, 0) + 1

        def stats(verdicts: list[PlacementVerdict]) -> dict[str, float | None]:
            if not verdicts:
                return {"rms_mm": None, "max_mm": None, "max_deg": None, "success_rate": None}
            pos = np.array([v.position_error_mm for v in verdicts])
            ang = np.array([v.angle_error_deg for v in verdicts])
            return {
                "rms_mm": round(float(np.sqrt(np.mean(pos**2))), 3),
                "max_mm": round(float(pos.max()), 3),
                "max_deg": round(float(ang.max()), 3),
                "success_rate": round(sum(v.success for v in verdicts) / len(verdicts), 3),
            }

        return {
            "requests": len(self.records),
            "placed": outcomes.get("placed", 0),
            "outcomes": outcomes,
            "tolerance": {"position_mm": POSITION_TOLERANCE_MM, "angle_deg": ANGLE_TOLERANCE_DEG},
            "theoretical_targets": stats(self.theoretical),
            "compensated_targets": stats(self.compensated),
        }


def _teach_full_grid(
    config: RodfeedConfig, truth: GroundTruth, sensors: SensorTruth, seed: int
) -> TeachingSet:
    """What an operator would record on every boundary line: the corrected sensor values
    the gateway reads, and the pose the robot reports for the rod placed right."""
    rng = np.random.default_rng(seed)
    true_values = operator_stops(plan(config, None, seed, grid=True), rng)
    return teach_positions(true_values, truth, sensors, config.sensors, rng)


def _view(gateway: Gateway, result: DemoResult, elapsed_s: float, duration_s: float) -> Group:
    snapshot = gateway.tracker.snapshot(time.monotonic())
    sensors = Table(
        title=f"rodfeed demo  {elapsed_s:5.1f} / {duration_s:.0f} s   state: {gateway.state.value}"
    )
    for column in ("sensor", "count", "value", "age ms", "health"):
        sensors.add_column(column, justify="right")
    for r in snapshot.readings:
        sensors.add_row(
            r.name,
            str(r.count),
            "-" if r.value is None else f"{r.value:.2f}",
            "-" if r.age_ms is None else f"{r.age_ms:.0f}",
            r.health.value,
        )
    feeds = Table(title="feeds")
    for column in ("#", "command", "outcome", "target x y z", "error mm (theor. → comp.)"):
        feeds.add_column(column, justify="right")
    for i, record in enumerate(result.records[-8:], start=max(1, len(result.records) - 7)):
        target = record.target
        error = ""
        if i - 1 < len(result.compensated):
            error = (
                f"{result.theoretical[i - 1].position_error_mm:.2f} → "
                f"{result.compensated[i - 1].position_error_mm:.2f}"
            )
        feeds.add_row(
            str(i),
            record.request.command.name.lower(),
            "-" if record.outcome is None else record.outcome.name.lower(),
            "-" if target is None else f"{target.x_mm:.1f} {target.y_mm:.1f} {target.z_mm:.1f}",
            error,
        )
    return Group(sensors, feeds)


async def _run(
    config: RodfeedConfig,
    duration_s: float,
    seed: int,
    *,
    console: Console,
    interactive: bool,
    state_dir: Path,
) -> DemoResult:
    truth = GroundTruth.from_seed(config.rig, seed)
    sensor_truth = SensorTruth.from_config(config.sensors, seed)
    model_path = state_dir / "model.json"
    teaching = _teach_full_grid(config, truth, sensor_truth, seed)
    # Fitted in memory, no teaching file in between; the model is written because the
    # gateway loads its configured model itself, with every check of interfaces §14.
    fitted = offline.save_fit(
        config,
        teaching,
        model_path,
        "paper",
        source=f"simulated teaching (seed {seed})",
        text=format_teaching_csv(teaching),
    )
    console.print(
        f"taught {fitted['rows']} poses on {fitted['lines']} boundary lines of a "
        f"simulated rig (seed {seed}); model {model_path.name} fitted"
    )

    motion = random_motion(
        config.working_range,
        duration_s,
        seed,
        max_speed_mm_s=200.0,
        max_speed_deg_s=40.0,
        hold_range_s=(1.2, 2.0),
        margin_mm=10.0,
        margin_deg=2.0,
    )
    script = [
        PlcRequestScript(
            hold.start_s + 0.3,
            PlcCommand.FEED if i % 2 == 0 else PlcCommand.UNLOAD,
            (i + 1) % 256,
            i + 1,
        )
        for i, hold in enumerate(motion.holds)
        if hold.end_s - hold.start_s > 0.6 and hold.start_s + 0.3 < duration_s
    ]
    rig_started = [0.0]
    result = DemoResult()

    def judge(pose: Pose, command: int) -> PlacementVerdict:
        now = time.monotonic() - rig_started[0]
        return judge_placement(
            [pose.x_mm, pose.y_mm, pose.z_mm, pose.a_deg, pose.b_deg, pose.c_deg],
            motion.true_values_at(now),
            truth,
            position_tolerance_mm=POSITION_TOLERANCE_MM,
            angle_tolerance_deg=ANGLE_TOLERANCE_DEG,
        )

    async with FakeRobot(judge=judge, speed_mm_s=3000.0, speed_deg_s=600.0) as robot:
        live = config.model_copy(
            update={
                "can": config.can.model_copy(
                    update={"interface": "virtual", "channel": f"rodfeed-demo-{next(_channels)}"}
                ),
                "robot": config.robot.model_copy(
                    update={
                        "host": "127.0.0.1",
                        "status_port": robot.status_port,
                        "modbus_port": robot.modbus_port,
                    }
                ),
                "compensation": config.compensation.model_copy(update={"model": str(model_path)}),
                "paths": config.paths.model_copy(update={"state_dir": str(state_dir)}),
            }
        )
        gateway = Gateway(live, Links.from_config(live))
        rig = SimulatedRig.from_config(
            live, motion, sensors=sensor_truth, plc_requests=script, seed=seed
        )
        from drivers.can.bus import PythonCanPort  # noqa: PLC0415

        stop = asyncio.Event()
        rig_port = PythonCanPort(live.can)
        async with rig_port:
            gateway_task = asyncio.create_task(gateway.run(stop), name="gateway")
            await asyncio.sleep(0.2)
            rig_started[0] = time.monotonic()
            rig_task = asyncio.create_task(rig.run(rig_port, duration_s=duration_s), name="rig")
            collector = _Collector(
                gateway, truth, motion, rig_started[0], result, console, interactive
            )
            with (
                Live(
                    _view(gateway, result, 0.0, duration_s),
                    console=console,
                    refresh_per_second=4,
                    transient=False,
                )
                if interactive
                else contextlib.nullcontext() as view
            ):
                while not rig_task.done():
                    await asyncio.sleep(0.25)
                    collector.collect()
                    if view is not None:
                        view.update(
                            _view(gateway, result, time.monotonic() - rig_started[0], duration_s)
                        )
                # Let the last cycle finish.
                deadline = time.monotonic() + 5.0
                while gateway.state.value == "feeding" and time.monotonic() < deadline:
                    await asyncio.sleep(0.1)
                collector.collect()
            stop.set()
            async with asyncio.timeout(10.0):
                await gateway_task
            with contextlib.suppress(BaseException):
                await rig_task
    return result


@dataclass
class _Collector:
    """Takes the gateway's finished cycles into the result, judged against the truth."""

    gateway: Gateway
    truth: GroundTruth
    motion: Motion
    rig_start_s: float
    result: DemoResult
    console: Console
    interactive: bool
    seen: int = 0

    def _judge(self, pose: Sequence[float] | np.ndarray, at: SensorValues) -> PlacementVerdict:
        return judge_placement(
            pose,
            at,
            self.truth,
            position_tolerance_mm=POSITION_TOLERANCE_MM,
            angle_tolerance_deg=ANGLE_TOLERANCE_DEG,
        )

    def collect(self) -> None:
        records = list(self.gateway.history)
        for record in records[self.seen :]:
            self.result.records.append(record)
            decision, target = record.decision, record.target
            theoretical = None if decision is None else decision.theoretical
            judged = target is not None and theoretical is not None
            if target is not None and theoretical is not None:
                at = self.motion.true_values_at(record.request.received_s - self.rig_start_s)
                self.result.compensated.append(
                    self._judge(
                        [
                            target.x_mm,
                            target.y_mm,
                            target.z_mm,
                            target.a_deg,
                            target.b_deg,
                            target.c_deg,
                        ],
                        at,
                    )
                )
                self.result.theoretical.append(self._judge(theoretical, at))
            if not self.interactive:
                outcome = "-" if record.outcome is None else record.outcome.name.lower()
                line = (
                    f"{record.request.command.name.lower():6s} rod "
                    f"{record.request.rod:3d}: {outcome}"
                )
                if judged:
                    line += (
                        f"  theoretical {self.result.theoretical[-1].position_error_mm:6.2f}"
                        f" mm, compensated "
                        f"{self.result.compensated[-1].position_error_mm:5.2f} mm"
                    )
                elif record.message:
                    line += f"  ({record.message})"
                self.console.print(line)
        self.seen = len(records)


def run_live_demo(
    config: RodfeedConfig, duration_s: float, seed: int, interactive: bool
) -> dict[str, Any]:
    console = Console(
        force_terminal=interactive, no_color=not interactive, width=None if interactive else 110
    )
    with tempfile.TemporaryDirectory(prefix="rodfeed-demo-") as tmp:
        result = asyncio.run(
            _run(
                config,
                duration_s,
                seed,
                console=console,
                interactive=interactive,
                state_dir=Path(tmp),
            )
        )
    summary = result.summary()
    table = Table(title=f"{summary['requests']} requests, {summary['placed']} rods placed")
    for column in (
        "targets",
        "RMS mm",
        "max mm",
        "max °",
        f"within {POSITION_TOLERANCE_MM} mm and {ANGLE_TOLERANCE_DEG}°",
    ):
        table.add_column(column, justify="right")
    for label in ("theoretical", "compensated"):
        s = summary[f"{label}_targets"]
        table.add_row(
            label,
            *(("-" if s[k] is None else f"{s[k]:.2f}") for k in ("rms_mm", "max_mm", "max_deg")),
            "-" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f} %",
        )
    console.print(table)
    return summary
