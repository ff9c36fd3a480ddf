"""Accuracy on the simulated rig: the paper's method with the full grid against the
fitted methods with planned teaching sets of 12, 24 and 48 poses and the full grid.

    .venv/bin/python benchmarks/accuracy.py [--markdown FILE] [--seed S] [--held-out N]

For each ground-truth structure ("geometric", "compliant"; drivers/sim/truth.py) and
fixed seeds: teach (truth + teaching noise) the full grid (every node of the sector
grid at L = -110, 0, 220, 440 mm, as the paper does) and plans from
`compensation.planning`; fit; predict N random held-out poses over the working range
(noise-free truth) and poses on the grid lines themselves (node H and θ, random L).
Prints a Markdown table (and writes it with --markdown) and whether the issue's aims
are met. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Two cores shared by BLAS threads and the rest: one thread is faster for these sizes.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import paper, paper_scalar
from compensation.evaluation import pose_errors
from compensation.grid import SectorGrid
from compensation.methods import RigScales
from compensation.planning import plan_poses
from compensation.registry import fit_method
from compensation.teaching import TeachingSet
from drivers.sim.truth import GroundTruth
from tests.support.rig import shipped_rig, taught_sensors, within_working_range

BUDGETS = (12, 24, 48)
STRUCTURES = ("geometric", "compliant")


def uniform_sensors(n: int, rng: np.random.Generator, working) -> np.ndarray:  # type: ignore[no-untyped-def]
    low = np.array([working.height_mm.min, working.translation_mm.min, working.angle_deg.min])
    high = np.array([working.height_mm.max, working.translation_mm.max, working.angle_deg.max])
    return low + rng.uniform(size=(n, 3)) * (high - low)


def line_sensors(grid: SectorGrid, per_line: int, rng: np.random.Generator) -> np.ndarray:
    rows = [
        (h, rng.uniform(-440.0, 440.0), t)
        for h in grid.height_nodes_mm
        for t in grid.angle_nodes_deg
        for _ in range(per_line)
    ]
    return np.array(rows)


def row(errors: dict, lines: dict) -> list[str]:  # type: ignore[type-arg]
    p, o = errors["position_mm"], errors["orientation_deg"]
    lp, lo = lines["position_mm"], lines["orientation_deg"]
    return [
        f"{p['rms']:.3f}",
        f"{p['p95']:.3f}",
        f"{p['max']:.3f}",
        f"{o['rms']:.3f}",
        f"{o['max']:.3f}",
        f"{lp['max']:.3f}",
        f"{lo['max']:.3f}",
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--markdown", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=1, help="ground-truth seed")
    parser.add_argument("--held-out", type=int, default=2000)
    parser.add_argument("--restarts", type=int, default=3)
    args = parser.parse_args()

    config, chain, grid = shipped_rig()
    rig, working = config.rig, config.working_range
    header = (
        "| structure | method | taught poses | picked | pos RMS mm | pos 95 % mm | pos max mm "
        "| ori RMS ° | ori max ° | grid-line pos max mm | grid-line ori max ° |"
    )
    lines_out = [header, "|" + "---|" * 11]
    aims: list[str] = []
    floor = None
    for structure in STRUCTURES:
        truth = GroundTruth.from_seed(rig, args.seed, structure=structure)  # type: ignore[arg-type]
        floor = (truth.teaching_noise_mm, truth.teaching_noise_deg)
        rng = np.random.default_rng(1000 + args.seed)
        held = uniform_sensors(args.held_out, rng, working)
        held_truth = truth.pose(held)
        on_lines = line_sensors(grid, 20, rng)
        on_lines_truth = truth.pose(on_lines)
        grid_s = within_working_range(taught_sensors(grid, rng))
        grid_set = TeachingSet(grid_s, truth.teach(grid_s, rng))

        model = paper_scalar.PaperPredictor.build(paper.fit(grid_set, chain, grid), chain, working)
        weights = config.compensation.paper
        ref = pose_errors(model.predict(held, weights).corrected, held_truth)
        ref_lines = pose_errors(model.predict(on_lines, weights).corrected, on_lines_truth)
        lines_out.append(
            f"| {structure} | paper | {len(grid_set)} (grid) | paper | "
            + " | ".join(row(ref, ref_lines))
            + " |"
        )
        results: dict[tuple[str, str], tuple[dict, dict]] = {}  # type: ignore[type-arg]
        sets = [(str(b), b) for b in BUDGETS] + [("grid", None)]
        for label, budget in sets:
            if budget is None:
                teaching = grid_set
            else:
                plan = plan_poses(budget, chain, working, seed=args.seed)
                teaching = TeachingSet(plan, truth.teach(plan, rng))
            for method in ("kinematic", "kinematic+gp", "auto"):
                start = time.perf_counter()
                fitted = fit_method(
                    method,
                    teaching,
                    chain,
                    rig,
                    config.sensors,
                    working,
                    restarts=args.restarts,
                    seed=args.seed,
                    scales=RigScales.from_config(config.compensation),
                )
                elapsed = time.perf_counter() - start
                err = pose_errors(fitted.predict(held).corrected, held_truth)
                err_lines = pose_errors(fitted.predict(on_lines).corrected, on_lines_truth)
                results[(label, method)] = (err, err_lines)
                shown = f"{len(teaching)} ({'grid' if budget is None else 'plan'})"
                lines_out.append(
                    f"| {structure} | {method} | {shown} | {fitted.method} | "
                    + " | ".join(row(err, err_lines))
                    + " |"
                )
                print(f"# {structure} {label} {method}: fitted in {elapsed:.1f} s", file=sys.stderr)
        rp, ro = ref["position_mm"]["rms"], ref["orientation_deg"]["rms"]  # type: ignore[index]
        lp = ref_lines["position_mm"]["max"]  # type: ignore[index]
        lo = ref_lines["orientation_deg"]["max"]  # type: ignore[index]
        a48 = results[("48", "auto")][0]
        ag = results[("grid", "auto")][0]
        aims.append(
            f"- {structure}: 48 planned poses, auto position RMS "
            f"{a48['position_mm']['rms']:.3f} mm vs paper (grid) {rp:.3f} mm: "
            + ("met" if a48["position_mm"]["rms"] < rp else "MISSED")
        )
        aims.append(
            f"- {structure}: full grid, auto position RMS {ag['position_mm']['rms']:.3f} mm vs "
            f"half of paper {rp / 2:.3f} mm: "
            + ("met" if ag["position_mm"]["rms"] <= 0.5 * rp else "MISSED")
            + f" (ratio {ag['position_mm']['rms'] / rp:.2f})"
        )
        for k in ("48", "grid"):
            ori = results[(k, "auto")][0]["orientation_deg"]["rms"]
            aims.append(
                f"- {structure}: orientation RMS of auto ({k}) {ori:.3f}° vs half of paper "
                f"{ro / 2:.3f}°: " + ("met" if ori <= 0.5 * ro else "MISSED")
            )
        small = ", ".join(
            f"{k}: {results[(k, 'auto')][0]['orientation_deg']['rms']:.3f}°" for k in ("12", "24")
        )
        aims.append(f"  (orientation RMS with smaller plans, for the record: {small})")
        line_pos = {k: results[(k, "auto")][1]["position_mm"]["max"] for k, _ in sets}
        line_ori = {k: results[(k, "auto")][1]["orientation_deg"]["max"] for k, _ in sets}
        for k, _ in sets:
            ok = line_pos[k] <= lp and line_ori[k] <= lo
            aims.append(
                f"- {structure}: grid-line max error, auto ({k}) {line_pos[k]:.3f} mm / "
                f"{line_ori[k]:.3f}° vs paper {lp:.3f} mm / {lo:.3f}°: "
                + ("met" if ok else "MISSED")
            )
    assert floor is not None
    noise = (
        f"Teaching noise of the simulation (the floor): {floor[0]} mm per axis "
        f"(norm RMS {np.sqrt(3) * floor[0]:.2f} mm) and {floor[1]}° per axis "
        f"(rotation angle RMS about {np.sqrt(3) * floor[1]:.2f}°) on every taught pose; "
        "held-out poses are the noise-free truth, so errors below the floor are possible "
        "only by averaging over many taught poses."
    )
    text = "\n".join(
        [
            f"Held-out: {args.held_out} random poses over the working range, ground-truth seed "
            f"{args.seed}; grid lines: 95 nodes x 20 random L.",
            "",
            *lines_out,
            "",
            noise,
            "",
            "Aims of the fitted methods:",
            *aims,
        ]
    )
    print(text)
    if args.markdown is not None:
        args.markdown.write_text("# Accuracy on the simulated rig\n\n" + text + "\n")


if __name__ == "__main__":
    main()
