"""Where the fitted models refuse, and what they would have got wrong there:
the figure of docs/accuracy.md.

    .venv/bin/python benchmarks/accuracy_refusals.py [--out DIR] [--seed S]

Teaches the paper's layout (one sector, 16 poses: H 100/200 mm, θ 10/20°, L −110, 0,
220, 440 mm) on the simulated compliant rig, and a 24-pose plan beside it, and runs
`rodfeed evaluate --report` on 2000 held-out poses over the whole working range with
the shipped configuration; prints each report's "Where the models refuse" table and
copies the sector's figure to DIR/accuracy-refusals.png (default: docs/). Asserts
nothing.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.support.rig import paper_sector_csv

RODFEED = [sys.executable, "-m", "gateway.cli"]


def rodfeed(*args: object) -> None:
    subprocess.run([*RODFEED, *map(str, args)], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def section(report: Path) -> str:
    page = (report / "report.md").read_text()
    table = page.split("## Where the models refuse")[1].split("![")[0]
    return "\n".join(line for line in table.splitlines() if line.startswith("|"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        work = Path(scratch)
        sector = work / "sector.csv"
        sector.write_text(paper_sector_csv())
        rodfeed("plan", "--budget", 24, "--out", work / "plan24.csv")
        rodfeed("plan", "--random", 2000, "--seed", 5, "--out", work / "held.csv")
        truth = ("--structure", "compliant", "--seed", args.seed)
        rodfeed("simulate", work / "held.csv", "--exact", "--out", work / "heldout.csv", *truth)
        for name in ("sector", "plan24"):
            rodfeed("simulate", work / f"{name}.csv", "--out", work / f"{name}-taught.csv", *truth)
            report = work / f"report-{name}"
            rodfeed(
                "evaluate", work / f"{name}-taught.csv", work / "heldout.csv",
                "--method", "kinematic", "--method", "kinematic+gp", "--report", report,
            )  # fmt: skip
            print(f"{name} (compliant rig, seed {args.seed}), 2000 held-out poses:")
            print(section(report) if (report / "refusals.png").exists() else "nothing refused")
            print()
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copy(work / "report-sector" / "refusals.png", args.out / "accuracy-refusals.png")
        print(f"figure: {args.out / 'accuracy-refusals.png'}")


if __name__ == "__main__":
    main()
