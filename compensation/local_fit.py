"""`kinematic+local` as the registry holds it: `LocalFit`, the `FittedModel` of a
`compensation.sector.LocalModel`, and the entry's fit and load.

A model compiles into `compensation.sector.LocalPredictor`; its parameters are its own
`to_parameters`, in the model file's layout of the fitted methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from compensation import sector
from compensation.errors import ModelFileError
from compensation.methods import FitCache, Step
from compensation.model_file import FittedModelFile, ModelDocument, local_from_file
from compensation.protocols import FittedModel, FloatArray, MethodSetup, Number, Predictor
from compensation.teaching import TeachingSet


@dataclass(frozen=True)
class LocalFit:
    """A model of `compensation.sector`: shrunk identification plus a low-order
    correction over the one region it was taught on."""

    model: sector.LocalModel

    @property
    def method(self) -> str:
        return self.model.method

    @property
    def rows_used(self) -> int:
        return len(self.model.support)

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return ()

    def to_parameters(self) -> dict[str, Any]:
        return self.model.to_parameters()

    def compile(self, setup: MethodSetup) -> Predictor:
        c = setup.compensation
        return sector.LocalPredictor(
            self.model,
            setup.chain,
            setup.working,
            c.max_support_distance,
            c.max_std_mm,
            c.max_std_deg,
        )

    def taught_queries(self) -> FloatArray:
        return np.asarray(self.model.support, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        del number  # the reports are given as they are
        return {
            "method": self.method,
            "requested_method": requested,
            "rows": rows,
            "rows_used": rows,
            "choice": dict(self.model.choice) or None,
            "region": {
                "low": self.model.region_low.tolist(),
                "high": self.model.region_high.tolist(),
            },
            "identification": self.model.kinematic.report,
        }


def fit(
    teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
) -> FittedModel:
    """The registry's fit of `kinematic+local`: `sector.fit_kinematic_local` on the
    configuration's setup."""
    return LocalFit(setup.fit_with(sector.fit_kinematic_local, teaching, step, cache))


def load(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    """The model of a validated `kinematic+local` document, checked against this rig."""
    if not isinstance(document, FittedModelFile):  # parse_model_text gives each its layout
        raise ModelFileError(f"{source}: not in the layout of the fitted models")
    return LocalFit(local_from_file(document, setup.rig, setup.scales.support, source))
