"""Cost of `predict` in process: one query, a batch of 100 000, and the bare chain.

    .venv/bin/python benchmarks/bench_predict.py [--batch N] [--repeat R]

Prints figures; asserts nothing. The aim: a single query well under 1 % of a 20 ms
sensor cycle (200 µs), a batch under 10× the bare chain; and, since the models carry
their own uncertainty, a single compensated query at most 200 µs median for every
method. A single query takes the scalar path (compensation.scalar); "vectorised" is the
same query with that path switched off here (the figure before the models' own
uncertainty).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import fitted_scalar, paper, paper_scalar
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.methods import RigScales
from compensation.planning import plan_poses
from compensation.registry import fit_method
from compensation.teaching import TeachingSet
from drivers.sim.truth import GroundTruth
from tests.support.rig import (
    make_teaching,
    random_sensors,
    rigid_error,
    shipped_rig,
    taught_sensors,
    within_working_range,
)


def timed(fn, repeat: int) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=100_000)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()

    config, chain, grid = shipped_rig()
    model = paper.fit(make_teaching(chain, grid, rigid_error()), chain, grid)
    weights, working = config.compensation.paper, config.working_range
    q = random_sensors(args.batch, np.random.default_rng(0))
    one = q[:1]
    paper_scalar.predict(model, chain, working, weights, one)  # warm caches

    predictor = paper_scalar.PaperPredictor.build(model, chain, working)
    single = timed(lambda: predictor.predict(one, weights), 2000)
    cold = timed(lambda: paper_scalar.predict(model, chain, working, weights, one), 200)
    batch = timed(lambda: predictor.predict(q, weights), args.repeat)
    bare = timed(lambda: chain.poses(q[:, 0], q[:, 1], q[:, 2]), args.repeat)

    single_us = statistics.median(single) * 1e6
    p99_us = sorted(single)[int(0.99 * len(single))] * 1e6
    batch_s, bare_s = statistics.median(batch), statistics.median(bare)
    print(
        f"predict, one query:        median {single_us:8.1f} µs, p99 {p99_us:8.1f} µs "
        f"({single_us / 20_000 * 100:.2f} % of a 20 ms cycle)"
    )
    print(
        f"predict, one query, model compiled per call (as the CLI does): "
        f"median {statistics.median(cold) * 1e6:8.1f} µs"
    )
    print(
        f"predict, batch of {args.batch}: median {batch_s * 1e3:8.1f} ms "
        f"({batch_s / args.batch * 1e6:.2f} µs per query)"
    )
    print(f"bare chain, same batch:    median {bare_s * 1e3:8.1f} ms")
    print(f"batch / bare chain:        {batch_s / bare_s:8.2f} x")

    scalar_paper = paper_scalar.predict_one
    paper_scalar.predict_one = lambda *args: None  # type: ignore[assignment]
    vectorised = timed(lambda: predictor.predict(one, weights), 2000)
    paper_scalar.predict_one = scalar_paper
    print(
        f"paper, one query, vectorised path:   median {statistics.median(vectorised) * 1e6:8.1f} µs"
    )
    fitted_figures(config, chain, grid, one)


def fitted_figures(config, chain, grid, one) -> None:  # type: ignore[no-untyped-def]
    """One query of the fitted methods, on 48 planned poses and on the full grid."""
    truth = GroundTruth.from_seed(config.rig, 1, structure="compliant")
    rng = np.random.default_rng(1)
    sets = {
        "48 planned": plan_poses(48, chain, config.working_range, seed=1),
        "full grid": within_working_range(taught_sensors(grid, rng)),
    }
    scales, c = RigScales.from_config(config.compensation), config.compensation
    scalar_fitted = fitted_scalar.predict_one
    for label, sensors in sets.items():
        teaching = TeachingSet(sensors, truth.teach(sensors, rng))
        for method in ("kinematic", "kinematic+gp"):
            fitted = fit_method(method, teaching, chain, config.rig, scales=scales, restarts=1)
            predictor = KinematicGPPredictor(
                fitted, chain, config.working_range, 1e3, c.max_std_mm, c.max_std_deg
            )
            predictor.predict(one)  # compiles the scalar tables
            fast = timed(lambda: predictor.predict(one), 2000)  # noqa: B023 - used at once
            fitted_scalar.predict_one = lambda *args: None  # type: ignore[assignment]
            slow = timed(lambda: predictor.predict(one), 500)  # noqa: B023
            fitted_scalar.predict_one = scalar_fitted
            print(
                f"{method:>12}, {label} ({len(sensors)}), one query: median "
                f"{statistics.median(fast) * 1e6:8.1f} µs (vectorised path "
                f"{statistics.median(slow) * 1e6:8.1f} µs)"
            )


if __name__ == "__main__":
    main()
