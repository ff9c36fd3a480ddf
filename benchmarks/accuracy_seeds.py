"""Robust, not lucky: `auto` on planned poses against the paper's full grid,
over many ground-truth seeds of each structure.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/accuracy_seeds.py [--seeds 10]
        [--held-out 1000] [--markdown FILE]

For each structure ("geometric", "compliant") and seed 1…N: the paper's method on the
full grid (every node at L = −110, 0, 220, 440 mm, as the paper teaches) and `auto` on
plans of 12, 24 and 48 poses (`compensation.planning.plan_poses`, seed = truth seed),
fitted through the registry and compiled with the shipped configuration, so that the
validity in force (support distance and whatever else `compensation.methods` checks)
decides what is answered. Errors over the answered held-out poses (uniform over the
working range, noise-free truth); coverage is the share answered. Prints the median
and worst over the seeds of each. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# Two cores shared by BLAS threads and the rest: one thread is faster for these sizes.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import registry
from compensation.evaluation import point_errors
from compensation.planning import plan_poses
from compensation.teaching import TeachingSet
from drivers.sim.truth import GroundTruth
from tests.support.rig import random_sensors, shipped_rig, taught_sensors, within_working_range

BUDGETS = (12, 24, 48)
STRUCTURES = ("geometric", "compliant")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--held-out", type=int, default=1000)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument(
        "--coverage-weight", type=float, default=None, help="the plan's (default: the shipped)"
    )
    args = parser.parse_args()
    config, chain, grid = shipped_rig()
    setup = registry.MethodSetup.from_config(config)
    weights = config.compensation.paper
    # (structure, label) -> per seed (pos RMS, pos max, ori RMS, coverage, picked)
    rows: dict[tuple[str, str], list[tuple[float, float, float, float, str]]] = {}
    for structure in STRUCTURES:
        for seed in range(1, args.seeds + 1):
            truth = GroundTruth.from_seed(config.rig, seed, structure=structure)  # type: ignore[arg-type]
            rng = np.random.default_rng(1000 + seed)
            held = random_sensors(args.held_out, rng)
            held_truth = truth.pose(held)
            sets = []
            grid_s = within_working_range(taught_sensors(grid, rng))
            sets.append(("paper", "380 (grid)", TeachingSet(grid_s, truth.teach(grid_s, rng))))
            for budget in BUDGETS:
                plan = plan_poses(
                    budget,
                    chain,
                    config.working_range,
                    seed=seed,
                    support_scale=np.array(config.compensation.support_scale.as_tuple()),
                    max_support_distance=config.compensation.max_support_distance,
                    **(
                        {}
                        if args.coverage_weight is None
                        else {"coverage_weight": args.coverage_weight}
                    ),
                )
                sets.append(("auto", f"{budget} (plan)", TeachingSet(plan, truth.teach(plan, rng))))
            for name, label, teaching in sets:
                model = registry.fit(name, teaching, setup)
                answer = model.compile(setup).predict(held, weights)
                ok = answer.answered
                pos, ang = point_errors(answer.corrected[ok], held_truth[ok])
                if not ok.any():  # all refused: no error to state
                    pos = ang = np.array([np.nan])
                rows.setdefault((structure, f"{name} {label}"), []).append(
                    (
                        float(np.sqrt(np.mean(pos**2))),
                        float(pos.max()),
                        float(np.sqrt(np.mean(ang**2))),
                        float(ok.mean()),
                        model.method,
                    )
                )
            print(f"# {structure} seed {seed} done", file=sys.stderr)
    out = [
        f"Seeds 1…{args.seeds} of each truth structure; {args.held_out} held-out poses "
        "uniform over the working range per seed; errors over the answered ones.",
        "",
        "| structure | method, taught poses | picked | pos RMS mm (median, worst) "
        "| pos max mm (median, worst) | ori RMS ° (median, worst) "
        "| answered (median, worst) | seeds at or below paper's pos RMS |",
        "|" + "---|" * 7,
    ]
    for structure in STRUCTURES:
        ref = np.array([r[0] for r in rows[(structure, "paper 380 (grid)")]])
        for (s, label), values in rows.items():
            if s != structure:
                continue
            v = np.array([r[:4] for r in values])
            picked = ", ".join(sorted({r[4] for r in values}))
            # Over the seeds that answered anything (a seed whose model refused every
            # held-out pose has no error; its coverage, 0 %, says so).
            cells = [f"{np.nanmedian(v[:, k]):.3f}, {np.nanmax(v[:, k]):.3f}" for k in range(3)]
            cells.append(f"{np.median(v[:, 3]):.1%}, {v[:, 3].min():.1%}")
            cells.append(f"{int(np.sum(v[:, 0] <= ref))} of {len(ref)}")
            out.append(f"| {structure} | {label} | {picked} | " + " | ".join(cells) + " |")
    out.append("")
    for structure in STRUCTURES:
        ref = np.array([r[0] for r in rows[(structure, "paper 380 (grid)")]])
        a48 = np.array([r[0] for r in rows[(structure, "auto 48 (plan)")]])
        out.append(
            f"- {structure}: median over seeds, auto (48) {np.median(a48):.3f} mm vs paper "
            f"(grid) {np.median(ref):.3f} mm: "
            + ("met" if np.median(a48) <= np.median(ref) else "MISSED")
            + f"; per seed auto (48) / paper: median {np.median(a48 / ref):.2f}, worst "
            f"{np.max(a48 / ref):.2f}"
        )
    text = "\n".join(out)
    print(text)
    if args.markdown is not None:
        args.markdown.write_text(text + "\n")


if __name__ == "__main__":
    main()
