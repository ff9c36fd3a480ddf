"""The paper's method as the registry holds it: `PaperFit`, the `FittedModel` of a
`compensation.paper.PaperModel`, and the entry's fit and load.

A model compiles into `compensation.paper_scalar.PaperPredictor` (one query on floats,
a batch vectorised); its parameters are the model file's paper layout
(`compensation.model_file.paper_parameters`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from compensation import paper
from compensation.errors import ModelFileError, UnfittableError
from compensation.grid import SectorGrid
from compensation.methods import FitCache, Step
from compensation.model_file import (
    ModelDocument,
    ModelFile,
    paper_model_from_file,
    paper_parameters,
)
from compensation.paper_scalar import PaperPredictor
from compensation.protocols import FittedModel, FloatArray, MethodSetup, Number, Predictor
from compensation.teaching import TeachingSet

# How many times its fit calls its `step`: the boundary-line fits are one.
PAPER_STEPS = 1


@dataclass(frozen=True)
class PaperFit:
    """A model of the paper's method: boundary-line fits on the sector grid."""

    model: paper.PaperModel

    @property
    def method(self) -> str:
        return paper.METHOD

    @property
    def rows_used(self) -> int:
        return sum(line.points for line in self.model.lines.values())

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return self.model.unassigned_rows

    def to_parameters(self) -> dict[str, Any]:
        return paper_parameters(self.model).model_dump(mode="json")

    def compile(self, setup: MethodSetup) -> Predictor:
        return PaperPredictor.build(self.model, setup.chain, setup.working)

    def taught_queries(self) -> FloatArray:
        """Each line's node at the ends and the middle of its taught translations."""
        hn, an = self.model.grid.height_nodes_mm, self.model.grid.angle_nodes_deg
        rows = []
        for (k, j), line in self.model.lines.items():
            lo, hi = line.translation_range_mm
            rows += [(hn[k], t, an[j]) for t in (lo, 0.5 * (lo + hi), hi)]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        grid, lines = self.model.grid, self.model.lines.values()
        hn, an = grid.height_nodes_mm, grid.angle_nodes_deg
        return {
            "method": requested,
            "rows": rows,
            "rows_used": self.rows_used,
            "lines": len(self.model.lines),
            "lines_possible": int(np.prod(grid.shape)),
            "unassigned_lines": list(self.model.unassigned_rows),
            "undersized_lines": [
                {"height_mm": float(hn[k]), "angle_deg": float(an[j])}
                for k, j in self.model.undersized_lines
            ],
            "position_rms_mm": number(max(line.position_rms_mm for line in lines)),
            "orientation_rms_deg": number(max(line.orientation_rms_deg for line in lines)),
            "line_fit": self.model.line_fit,
        }


def fit(
    teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
) -> FittedModel:
    """The boundary-line fits on the configuration's sector grid (`paper.fit`)."""
    del cache  # nothing to share: the paper's method fits its lines on its own
    step("boundary-line fits")
    grid = SectorGrid.from_config(setup.sectors, setup.working)
    model = paper.fit(
        teaching,
        setup.chain,
        grid,
        setup.sectors.min_points_per_line,
        setup.compensation.line_fit,
    )
    if not model.lines:
        raise UnfittableError(
            f"no boundary line has {setup.sectors.min_points_per_line} or more taught poses "
            "within the on-line tolerance of its node"
        )
    return PaperFit(model)


def load(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    """The model of a validated document in the paper's layout, checked against this rig."""
    if not isinstance(document, ModelFile):  # parse_model_text gives each method its layout
        raise ModelFileError(f"{source}: not in the layout of the paper's models")
    return PaperFit(paper_model_from_file(document, setup.rig, setup.sectors, source))
