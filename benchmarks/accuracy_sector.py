"""Accuracy in the paper's own layout: one sector, 16 noisy taught poses.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/accuracy_sector.py [--draws N]
        [--seed S] [--queries Q] [--markdown FILE] [--paper-csv FILE]

For each ground-truth structure ("geometric", "compliant"; drivers/sim/truth.py, seed S)
and N teaching-noise draws: the operator teaches the four lines of the sector H 100–200
mm, θ 10–20° at L = −110, 0, 220, 440 mm (within ±0.3 mm and ±0.2° of the nodes), with
the paper's teaching noise (0.7 mm per axis, 0.1° per axis); every method is fitted to
the 16 poses and predicts Q noise-free queries uniform in the sector (H, θ) and the
taught L range. Prints each method's position RMS / max and orientation RMS, and their
ratios to the paper method's of the same draw (median and worst over the draws).

With --paper-csv (the paper's Table 4 taught poses): leave-one-line-out errors of every
method on them (each line predicted by a model fitted to the other three). The paper's
method cannot predict a line it was not taught (it needs all four): it is left out.
Asserts nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

# Two cores shared by BLAS threads and the rest: one thread is faster for these sizes.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compensation import paper, paper_scalar
from compensation.evaluation import point_errors
from compensation.methods import RigScales
from compensation.registry import fit_method
from compensation.teaching import TeachingSet, parse_teaching_csv
from drivers.sim.truth import GroundTruth
from tests.support.rig import paper_sector_sensors, shipped_rig

METHODS = ("kinematic", "kinematic+gp", "kinematic+local", "auto")
STRUCTURES = ("geometric", "compliant")
NOISE_MM, NOISE_DEG = 0.7, 0.1


def queries(n: int, rng: np.random.Generator) -> np.ndarray:
    low, high = np.array([100.0, -110.0, 10.0]), np.array([200.0, 440.0, 20.0])
    return low + rng.uniform(size=(n, 3)) * (high - low)


def errors(predicted: np.ndarray, truth: np.ndarray) -> tuple[float, float, float, float]:
    """(position RMS, position max, orientation RMS, share answered); refused rows
    (NaN) are left out of the errors."""
    ok = np.all(np.isfinite(predicted), axis=1)
    pos, ang = point_errors(predicted[ok], truth[ok])
    return (
        float(np.sqrt(np.mean(pos**2))),
        float(pos.max()),
        float(np.sqrt(np.mean(ang**2))),
        float(ok.mean()),
    )


def fit(name: str, teaching: TeachingSet, setup: tuple, seed: int):  # type: ignore[no-untyped-def,type-arg]
    config, chain = setup
    return fit_method(
        name,
        teaching,
        chain,
        config.rig,
        config.sensors,
        config.working_range,
        scales=RigScales.from_config(config.compensation),
        seed=seed,
    )


def one_sector(args: argparse.Namespace) -> list[str]:
    config, chain, grid = shipped_rig()
    weights = config.compensation.paper
    out = [
        f"One sector (H 100–200 mm, θ 10–20°, L −110…440 mm), 16 taught poses, teaching "
        f"noise {NOISE_MM} mm and {NOISE_DEG}° per axis, {args.draws} noise draws per truth "
        f"(truth seed {args.seed}), {args.queries} noise-free queries in the sector per draw.",
        "",
        "| structure | method | picked | pos RMS mm | pos max mm | ori RMS ° "
        "| pos RMS / paper (median, worst) | pos max / paper (median, worst) "
        "| ori RMS / paper (median, worst) |",
        "|" + "---|" * 9,
    ]
    for structure in STRUCTURES:
        base = GroundTruth.from_seed(config.rig, args.seed, structure=structure)  # type: ignore[arg-type]
        truth = dataclasses.replace(base, teaching_noise_mm=NOISE_MM, teaching_noise_deg=NOISE_DEG)
        rows: dict[str, list[tuple[float, float, float, float]]] = {}
        picked: dict[str, set[str]] = {}
        for draw in range(args.draws):
            rng = np.random.default_rng(10_000 * args.seed + draw)
            s = paper_sector_sensors(rng)
            teaching = TeachingSet(s, truth.teach(s, rng))
            q = queries(args.queries, rng)
            q_truth = truth.pose(q)
            fit_paper = paper.fit(teaching, chain, grid)
            model = paper_scalar.PaperPredictor.build(fit_paper, chain, config.working_range)
            answer = model.predict(q, weights).corrected
            rows.setdefault("paper", []).append(errors(answer, q_truth))
            picked.setdefault("paper", set()).add("paper")
            for name in METHODS:
                fitted = fit(name, teaching, (config, chain), seed=draw)
                rows.setdefault(name, []).append(errors(fitted.predict(q).corrected, q_truth))
                picked.setdefault(name, set()).add(fitted.method)
            print(f"# {structure} draw {draw} done", file=sys.stderr)
        ref = np.array(rows["paper"])
        for name, values in rows.items():
            v = np.array(values)
            ratio = v[:, :3] / ref[:, :3]
            cells = [f"{np.mean(v[:, k]):.3f}" for k in range(3)]
            cells += [f"{np.median(ratio[:, k]):.2f}, {np.max(ratio[:, k]):.2f}" for k in range(3)]
            out.append(
                f"| {structure} | {name} | {', '.join(sorted(picked[name]))} | "
                + " | ".join(cells)
                + " |"
            )
    return out


def leave_one_line_out(path: Path, seed: int) -> list[str]:
    config, chain, _ = shipped_rig()
    teaching = parse_teaching_csv(path.read_text())
    lines = np.array([v[teaching.extra_columns.index("line")] for v in teaching.extra_values])
    out = [
        f"Leave-one-line-out on the paper's 16 taught poses ({path.name}): each line "
        "predicted by a model fitted to the other three lines' 12 poses; errors against the "
        "taught poses (which carry the teaching noise).",
        "",
        "| method | picked | pos RMS mm | pos max mm | ori RMS ° | ori max ° |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("nominal chain", *METHODS):
        pos_all, ang_all, picked = [], [], set()
        for line in sorted(set(lines)):
            test = lines == line
            train = TeachingSet(teaching.sensors[~test], teaching.poses[~test])
            if name == "nominal chain":
                predicted = chain.poses(*teaching.sensors[test].T)
                picked.add("—")
            else:
                fitted = fit(name, train, (config, chain), seed=seed)
                # The held-out line lies outside the region of the other three: the
                # prediction is taken as the model would extrapolate, validity aside.
                predicted = fitted.predict(teaching.sensors[test]).corrected
                picked.add(fitted.method)
            p, a = point_errors(predicted, teaching.poses[test])
            pos_all.append(p)
            ang_all.append(a)
        p, a = np.concatenate(pos_all), np.concatenate(ang_all)
        out.append(
            f"| {name} | {', '.join(sorted(picked))} | {np.sqrt(np.mean(p**2)):.3f} | "
            f"{p.max():.3f} | {np.sqrt(np.mean(a**2)):.3f} | {a.max():.3f} |"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--draws", type=int, default=5)
    parser.add_argument("--seed", type=int, default=1, help="ground-truth seed")
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--paper-csv", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None)
    args = parser.parse_args()
    text = one_sector(args)
    if args.paper_csv is not None:
        text += ["", *leave_one_line_out(args.paper_csv, args.seed)]
    print("\n".join(text))
    if args.markdown is not None:
        args.markdown.write_text("\n".join(text) + "\n")


if __name__ == "__main__":
    main()
