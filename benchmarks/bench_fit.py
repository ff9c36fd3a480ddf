"""Wall time of `rodfeed fit --method auto`, as an operator runs it.

    .venv/bin/python benchmarks/bench_fit.py [--repeat R] [--threads N ...] [--no-load]

Teaching sets from the simulated rig (drivers/sim/truth.py, geometric, seed 1): the
48-pose plan of `rodfeed plan` and the paper's full grid (every node at L = -110, 0,
220, 440). Each fit is the installed `rodfeed` in a process of its own, so the figures
include its start-up (about half a second) and the thread pinning of `gateway/__init__`
is what applies; `--threads N` sets OMP_NUM_THREADS and OPENBLAS_NUM_THREADS to N
explicitly (2: unpinned on this machine, the figures before the fits were sped up). With load (the
default, also without), another process keeps one core busy (`while True: pass`),
started and stopped here. Prints the median of R runs; asserts nothing.
Aims: 48 poses at most 5 s, the full grid at most 20 s, under load.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from compensation.planning import plan_poses
from compensation.teaching import TeachingSet, format_teaching_csv
from drivers.sim.truth import GroundTruth
from tests.support.rig import shipped_rig, taught_sensors, within_working_range

RODFEED = shutil.which("rodfeed", path=str(Path(sys.executable).parent)) or "rodfeed"


def teaching_files(root: Path) -> dict[str, Path]:
    config, chain, grid = shipped_rig()
    truth = GroundTruth.from_seed(config.rig, 1, structure="geometric")
    rng = np.random.default_rng(1)
    sets = {
        "48 planned": plan_poses(48, chain, config.working_range, seed=1),
        "full grid": within_working_range(taught_sensors(grid, rng)),
    }
    files = {}
    for label, sensors in sets.items():
        path = root / f"{label.replace(' ', '-')}.csv"
        path.write_text(format_teaching_csv(TeachingSet(sensors, truth.teach(sensors, rng))))
        files[f"{label} ({len(sensors)})"] = path
    return files


def fit_s(teaching: Path, out: Path, threads: int | None) -> float:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(variable, None)
        if threads is not None:
            env[variable] = str(threads)
    start = time.perf_counter()
    subprocess.run(
        [RODFEED, "fit", str(teaching), "--out", str(out), "--method", "auto"],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--threads",
        type=int,
        action="append",
        help="BLAS threads set explicitly (repeatable; default: as rodfeed pins them)",
    )
    parser.add_argument("--no-load", action="store_true", help="only without the busy core")
    args = parser.parse_args()
    threads: list[int | None] = list(args.threads or [None])
    loads = [False] if args.no_load else [False, True]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        files = teaching_files(root)
        print(f"{os.cpu_count()} cores; median of {args.repeat} runs of rodfeed fit --method auto")
        for loaded in loads:
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if loaded else None
            try:
                time.sleep(0.2 if loaded else 0.0)
                for label, path in files.items():
                    for n in threads:
                        runs = [fit_s(path, root / "model.json", n) for _ in range(args.repeat)]
                        shown = "pinned by rodfeed" if n is None else f"{n} set"
                        print(
                            f"{label:>16}, {'one core busy' if loaded else 'quiet':>13}, "
                            f"BLAS threads {shown:>17}: median {statistics.median(runs):6.2f} s "
                            f"(min {min(runs):.2f}, max {max(runs):.2f})",
                            flush=True,
                        )
            finally:
                if busy is not None:
                    busy.terminate()
                    busy.wait()


if __name__ == "__main__":
    main()
