"""`kinematic` and `kinematic+gp` as the registry holds them: `KinematicGPFit`, the
`FittedModel` of a `compensation.methods.KinematicGPModel`, and the entries' fit and
load.

A model compiles into `compensation.fitted_scalar.KinematicGPPredictor` (one query on
floats, a batch vectorised); its parameters are its own `to_parameters`, in the model
file's layout of the fitted methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from compensation.errors import ModelFileError
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.methods import FitCache, KinematicGPModel, Step
from compensation.model_file import FittedModelFile, ModelDocument, fitted_from_file
from compensation.protocols import (
    Fit,
    FittedModel,
    FloatArray,
    MethodSetup,
    ModelFit,
    Number,
    Predictor,
)
from compensation.teaching import TeachingSet


@dataclass(frozen=True)
class KinematicGPFit:
    """A model of `compensation.methods`: identified kinematics, perhaps with a GP."""

    fitted: KinematicGPModel

    @property
    def method(self) -> str:
        return self.fitted.method

    @property
    def rows_used(self) -> int:
        return len(self.fitted.support)

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return ()

    def to_parameters(self) -> dict[str, Any]:
        return self.fitted.to_parameters()

    def compile(self, setup: MethodSetup) -> Predictor:
        c = setup.compensation
        return KinematicGPPredictor(
            self.fitted,
            setup.chain,
            setup.working,
            c.max_support_distance,
            c.max_std_mm,
            c.max_std_deg,
        )

    def taught_queries(self) -> FloatArray:
        return np.asarray(self.fitted.support, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        del number  # the identification report is given as it is
        return {
            "method": self.method,
            "requested_method": requested,
            "rows": rows,
            "rows_used": rows,
            "choice": dict(self.fitted.choice) or None,
            "identification": self.fitted.kinematic.report,
        }


def fitter(model_fit: ModelFit[KinematicGPModel]) -> Fit:
    """The registry's fit of a method of this module: `model_fit`
    (`methods.fit_kinematic`, `fit_kinematic_gp`) on the configuration's setup."""

    def fit(
        teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
    ) -> FittedModel:
        return KinematicGPFit(setup.fit_with(model_fit, teaching, step, cache))

    return fit


def load(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    """The model of a validated document in the fitted layout, checked against this rig."""
    if not isinstance(document, FittedModelFile):  # parse_model_text gives each its layout
        raise ModelFileError(f"{source}: not in the layout of the fitted models")
    return KinematicGPFit(fitted_from_file(document, setup.rig, setup.scales.support, source))
