"""Feed latency while the running gateway refits its model: a refit must not hold up
the feeds.

    .venv/bin/python benchmarks/bench_refit.py [--cycles N] [--poses P] [--method M]

The gateway of `tests/support/gateway_harness.py` (simulated rig on a virtual CAN bus, fake
EFORT robot on loopback, all in this one process) answers feed requests one after the
other. First N cycles alone; then the same while `refit` (the MQTT command's code
path: `Commands.refit`, which runs the fit on the persistence task, in a thread via
asyncio.to_thread) fits `--method` (default auto) to P taught poses (default 48, a
plan of `rodfeed plan`; 380: the paper's full grid) from the simulated rig. Latency
is the cycle's own figure: the PLC's request frame as the gateway receives it to the
mailbox write of the target. Also the event loop's lag: how late a 10 ms sleep wakes.
Prints figures; asserts nothing. Aim: the refit does not delay CAN handling.

The rig and the robot share the process (and its GIL) here, as in the tests: a
harder case than the daemon's own process.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from compensation.planning import plan_poses
from compensation.teaching import TeachingSet, format_teaching_csv
from drivers.can.plc_frames import PlcCommand
from drivers.sim.truth import GroundTruth
from gateway.service.store import StateStore
from gateway.shared import fitting
from tests.support.gateway_harness import finished, running_system
from tests.support.rig import shipped_rig, taught_sensors, within_working_range


def teaching_text(poses: int) -> str:
    config, chain, grid = shipped_rig()
    truth = GroundTruth.from_seed(config.rig, 1, structure="geometric")
    rng = np.random.default_rng(1)
    if poses >= 380:
        sensors = within_working_range(taught_sensors(grid, rng))
    else:
        sensors = plan_poses(poses, chain, config.working_range, seed=1)
    return format_teaching_csv(TeachingSet(sensors, truth.teach(sensors, rng)))


def summary(label: str, values_s: list[float]) -> str:
    if not values_s:
        return f"{label}: none"
    ms = sorted(v * 1e3 for v in values_s)
    p99 = ms[int(0.99 * (len(ms) - 1))]
    return (
        f"{label}: {len(ms)} cycles, median {statistics.median(ms):.2f} ms, "
        f"p99 {p99:.2f} ms, max {ms[-1]:.2f} ms"
    )


async def loop_lag(stop: asyncio.Event, out: list[float]) -> None:
    while not stop.is_set():
        start = time.perf_counter()
        await asyncio.sleep(0.01)
        out.append(time.perf_counter() - start - 0.01)


async def measure(tmp: Path, text: str, method: str, cycles: int) -> None:
    teach, model = tmp / "seed.csv", tmp / "model.json"
    teach.write_text(text)
    config, _, _ = shipped_rig()
    fitting.fit(config, teach, model, "kinematic")  # a model to start with, quickly
    extra = f'default_method = "{method}"'
    async with running_system(tmp, model=model, compensation_extra=extra) as system:
        StateStore(system.config.paths.state_dir).teaching_path.write_text(text)
        sequence = 0

        async def feed_cycles(until: asyncio.Task[object] | None, count: int) -> list[float]:
            nonlocal sequence
            seen = len(system.gateway.latencies_s)
            done = 0
            while (until is not None and not until.done()) or (until is None and done < count):
                sequence += 1
                seq = sequence % 256
                system.forget(seq)
                await system.request(PlcCommand.FEED, rod=sequence, sequence=seq)
                await system.wait_answer(seq, finished, timeout_s=30.0)
                done += 1
            return list(system.gateway.latencies_s)[seen:]

        alone = await feed_cycles(None, cycles)
        lag_alone: list[float] = []
        stop = asyncio.Event()
        lagger = asyncio.create_task(loop_lag(stop, lag_alone))
        await asyncio.sleep(2.0)
        stop.set()
        await lagger

        lag_refit: list[float] = []
        stop = asyncio.Event()
        lagger = asyncio.create_task(loop_lag(stop, lag_refit))
        start = time.perf_counter()
        refit = asyncio.create_task(system.gateway.commands.refit())
        during = await feed_cycles(refit, 0)
        refit_s = time.perf_counter() - start
        stop.set()
        await lagger
        result = refit.result()
        print(
            f"refit: {result.get('method')} (asked {method}) on {result.get('rows')} poses "
            f"in {refit_s:.1f} s; the model was reloaded: {bool(result.get('loaded'))}"
        )
        print(summary("feed latency, alone        ", alone))
        print(summary("feed latency, during refit ", during))
        print(summary("event-loop lag, alone      ", lag_alone))
        print(summary("event-loop lag, during refit", lag_refit))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=200)
    parser.add_argument("--poses", type=int, default=48)
    parser.add_argument("--method", default="auto")
    args = parser.parse_args()
    text = teaching_text(args.poses)
    with tempfile.TemporaryDirectory() as tmp:
        asyncio.run(measure(Path(tmp), text, args.method, args.cycles))


if __name__ == "__main__":
    main()
