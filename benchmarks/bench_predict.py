"""Cost of `predict` in process: one query, a batch of 100 000, and the bare chain.

    .venv/bin/python benchmarks/bench_predict.py [--batch N] [--repeat R]

Prints figures; asserts nothing. The aim (issue 2): a single query well under
1 % of a 20 ms sensor cycle (200 µs), a batch under 10× the bare chain.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import paper
from tests.conftest import make_teaching, random_sensors, rigid_error, shipped_rig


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
    paper.predict(model, chain, working, weights, one)  # warm caches

    predictor = paper.Predictor.build(model, chain, working)
    single = timed(lambda: predictor.predict(one, weights), 2000)
    cold = timed(lambda: paper.predict(model, chain, working, weights, one), 200)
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


if __name__ == "__main__":
    main()
