"""`rodfeed demo`: the whole system on its embedded default, in one process.

A simulated ZDY4500LK (ground truth with machining errors, gripper sag, column
play; encoders with small coefficient and zero errors) is taught twice, as a
commissioning engineer would choose: the paper's full grid of boundary lines
(380 poses, fitted with the paper's method) and a plan of 48 poses from
`rodfeed plan` (fitted with `auto`). Then the rig moves at random over a
python-can `virtual` bus, its PLC asking for a feed or an unload at every stop.
The gateway serves the requests with the planned set's model against the fake
EFORT robot on loopback, which judges every placement against the truth; at the
same stops the paper's model is asked too. A live view shows sensors, targets and
outcomes; the summary puts where the theoretical, the paper's and the served
targets would have put the rod side by side. The models live in a temporary
directory for the run only (no path is named). MQTT is used when the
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

from compensation.registry import Predictor
from compensation.teaching import TeachingSet, format_teaching_csv
from config.schema import RodfeedConfig
from drivers.can.bus import PythonCanPort
from drivers.can.plc_frames import PlcCommand
from drivers.efort.fake_robot import FakeRobot
from drivers.efort.telegram import Pose
from drivers.sim.faults import PlcRequestScript
from drivers.sim.live import run_live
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
from gateway.commissioning.plan import plan
from gateway.demo.terminal import make_console, make_table
from gateway.service.feed import Decision
from gateway.service.root import FeedRecord, Gateway, Links
from gateway.shared import fitting, models

POSITION_TOLERANCE_MM = 2.0
ANGLE_TOLERANCE_DEG = 1.0
# What the demo's commissioning engineer teaches besides the paper's grid.
PLANNED_POSES = 48
SERVED_METHOD = "auto"
_channels = itertools.count()


@dataclass
class DemoResult:
    records: list[FeedRecord] = field(default_factory=list)
    compensated: list[PlacementVerdict] = field(default_factory=list)
    theoretical: list[PlacementVerdict] = field(default_factory=list)
    # The paper's model (full grid) at the same stops; None where it refused the region.
    paper: list[PlacementVerdict | None] = field(default_factory=list)
    served_method: str = SERVED_METHOD

    def summary(self) -> dict[str, Any]:
        outcomes: dict[str, int] = {}
        for record in self.records:
            name = record.outcome_name or "none"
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

        paper = [v for v in self.paper if v is not None]
        return {
            "requests": len(self.records),
            "placed": outcomes.get("placed", 0),
            "outcomes": outcomes,
            "tolerance": {"position_mm": POSITION_TOLERANCE_MM, "angle_deg": ANGLE_TOLERANCE_DEG},
            "theoretical_targets": stats(self.theoretical),
            # The paper's method on its full grid, asked at the same stops.
            "paper_targets": {**stats(paper), "refused": len(self.paper) - len(paper)},
            # What the gateway served: `auto` on the planned poses.
            "compensated_targets": {**stats(self.compensated), "method": self.served_method},
        }


def _teach(
    config: RodfeedConfig,
    truth: GroundTruth,
    sensors: SensorTruth,
    positions: np.ndarray,
    rng: np.random.Generator,
) -> TeachingSet:
    """What an operator would record at `positions`: the corrected sensor values the
    gateway reads where the rig stopped, and the pose the robot reports for the rod
    placed right."""
    true_values = operator_stops(positions, rng)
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
            record.outcome_name or "-",
            "-" if target is None else f"{target.x_mm:.1f} {target.y_mm:.1f} {target.z_mm:.1f}",
            error,
        )
    return Group(sensors, feeds)


def _taught_models(
    config: RodfeedConfig,
    truth: GroundTruth,
    sensor_truth: SensorTruth,
    model_path: Path,
    seed: int,
    *,
    console: Console,
) -> tuple[Predictor, str]:
    """The paper's grid taught and fitted (in memory), and the planned poses taught and
    fitted with `SERVED_METHOD` into `model_path`: the paper's predictor, the method served."""
    rng = np.random.default_rng(seed)
    grid = _teach(config, truth, sensor_truth, plan(config, None, seed, grid=True), rng)
    paper_fit = fitting.fit_model(config, grid, "paper", "the simulated grid teaching")
    paper = models.checked_predictor(config, paper_fit, "the demo's paper model")
    planned_positions = plan(config, PLANNED_POSES, seed, grid=False)
    planned = _teach(config, truth, sensor_truth, planned_positions, rng)
    # Written because the gateway loads its configured model itself, with every check
    # of interfaces §14 (the paper's model is only asked, in memory).
    fitted = fitting.save_fit(
        config,
        planned,
        model_path,
        SERVED_METHOD,
        source=f"simulated planned teaching (seed {seed})",
        text=format_teaching_csv(planned),
    )
    served = str(fitted["method"])
    console.print(
        f"simulated rig (seed {seed}): the paper's grid taught, {len(grid)} poses, "
        f"fitted with the paper's method; {len(planned)} planned poses taught, fitted "
        f"with {SERVED_METHOD} ({served}), which the gateway serves"
    )
    return paper, served


def _rehearsal(
    config: RodfeedConfig, duration_s: float, seed: int
) -> tuple[Motion, list[PlcRequestScript]]:
    """The rig's random motion, and a feed or unload request into each long enough stop."""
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
    return motion, script


def _live_config(
    config: RodfeedConfig, robot: FakeRobot, model_path: Path, state_dir: Path
) -> RodfeedConfig:
    """The configuration the demo's gateway runs with: a virtual bus of its own, the fake
    robot, the model just fitted, the demo's state directory."""
    return config.model_copy(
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
    paper, served = _taught_models(config, truth, sensor_truth, model_path, seed, console=console)
    motion, script = _rehearsal(config, duration_s, seed)
    rig_started = [0.0]
    result = DemoResult(served_method=served)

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
        live = _live_config(config, robot, model_path, state_dir)
        gateway = Gateway(live, Links.from_config(live))
        rig = SimulatedRig.from_config(
            live, motion, sensors=sensor_truth, plc_requests=script, seed=seed
        )
        stop = asyncio.Event()
        rig_port = PythonCanPort(live.can)
        async with rig_port:
            gateway_task = asyncio.create_task(gateway.run(stop), name="gateway")
            await asyncio.sleep(0.2)
            rig_started[0] = time.monotonic()
            rig_task = asyncio.create_task(
                run_live(rig, rig_port, duration_s=duration_s), name="rig"
            )
            collector = _Collector(
                gateway, truth, motion, rig_started[0], result, console, interactive, paper
            )
            await _watch(collector, rig_task, duration_s)
            stop.set()
            async with asyncio.timeout(10.0):
                await gateway_task
            with contextlib.suppress(BaseException):
                await rig_task
    return result


async def _watch(collector: _Collector, rig_task: asyncio.Task[None], duration_s: float) -> None:
    """While the rig plays: the finished cycles collected, the view redrawn (interactive);
    then the last cycle let finish and collected."""
    gateway, result = collector.gateway, collector.result
    with (
        Live(
            _view(gateway, result, 0.0, duration_s),
            console=collector.console,
            refresh_per_second=4,
            transient=False,
        )
        if collector.interactive
        else contextlib.nullcontext() as view
    ):
        while not rig_task.done():
            await asyncio.sleep(0.25)
            collector.collect()
            if view is not None:
                view.update(
                    _view(gateway, result, time.monotonic() - collector.rig_start_s, duration_s)
                )
        # Let the last cycle finish.
        deadline = time.monotonic() + 5.0
        while gateway.state.value == "feeding" and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        collector.collect()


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
    paper: Predictor
    seen: int = 0

    def _paper_target(self, decision: Decision) -> np.ndarray | None:
        """The paper model's target at the sensors the gateway used (None: refused)."""
        s = decision.sensors
        query = np.array([[s.height_mm, s.translation_mm, s.angle_deg]], dtype=float)
        answer = self.paper.predict(query, self.gateway.config.compensation.paper)
        return answer.corrected[0] if bool(answer.answered[0]) else None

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
                assert decision is not None
                paper_target = self._paper_target(decision)
                self.result.paper.append(
                    None if paper_target is None else self._judge(paper_target, at)
                )
            if not self.interactive:
                outcome = record.outcome_name or "-"
                line = (
                    f"{record.request.command.name.lower():6s} rod "
                    f"{record.request.rod:3d}: {outcome}"
                )
                if judged:
                    paper_verdict = self.result.paper[-1]
                    paper_text = (
                        "refused"
                        if paper_verdict is None
                        else f"{paper_verdict.position_error_mm:5.2f} mm"
                    )
                    line += (
                        f"  theoretical {self.result.theoretical[-1].position_error_mm:6.2f}"
                        f" mm, paper {paper_text}, served "
                        f"{self.result.compensated[-1].position_error_mm:5.2f} mm"
                    )
                elif record.message:
                    line += f"  ({record.message})"
                self.console.print(line)
        self.seen = len(records)


def run_live_demo(
    config: RodfeedConfig, duration_s: float, seed: int, interactive: bool
) -> dict[str, Any]:
    console = make_console(interactive)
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
    table = make_table(
        f"{summary['requests']} requests, {summary['placed']} rods placed",
        (
            "targets",
            "taught",
            "RMS mm",
            "max mm",
            "max °",
            f"within {POSITION_TOLERANCE_MM:g} mm and {ANGLE_TOLERANCE_DEG:g}°",
        ),
        plain=not interactive,
    )
    rows = (
        ("theoretical", "-", "theoretical_targets"),
        ("paper", "grid, 380", "paper_targets"),
        (f"{SERVED_METHOD} (served)", f"plan, {PLANNED_POSES}", "compensated_targets"),
    )
    for label, taught, key in rows:
        s = summary[key]
        table.add_row(
            label,
            taught,
            *(("-" if s[k] is None else f"{s[k]:.2f}") for k in ("rms_mm", "max_mm", "max_deg")),
            "-" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f} %",
        )
    console.print(table)
    return summary
