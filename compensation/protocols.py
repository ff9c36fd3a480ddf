"""What every method's models are to their callers, whatever the method.

`FittedModel` is what a method's fit and its load give (`compensation.registry.fit`,
`load`): it gives its parameters for the model file and compiles, against a
`MethodSetup`, into a `Predictor`, the one interface the feed cycle, `rodfeed predict`
and the gateway use; a `Predictor`'s answers are a `Prediction`. `Fit`, `Load` and
`ModelFit` are the shapes of the functions a registry entry carries.

Names: a protocol is named for its role (`FittedModel`, `Predictor`, `Prediction`);
each concrete class that implements one is named for its method family (see
`compensation.registry`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from compensation.kinematics import Chain
from compensation.methods import FitCache, RigScales, Step
from compensation.model_file import ModelDocument
from compensation.teaching import TeachingSet
from config.schema import (
    CompensationConfig,
    PaperWeights,
    RigConfig,
    RodfeedConfig,
    SectorGridConfig,
    SensorsConfig,
    WorkingRangeConfig,
)

FloatArray = NDArray[np.float64]
# Rounds a computed number for output (the caller's choice of decimals).
Number = Callable[[float], float]
Model_co = TypeVar("Model_co", covariant=True)
Model = TypeVar("Model")


class Prediction(Protocol):
    """A batch of N answers. Refused queries have reason > 0 and NaN poses."""

    @property
    def theoretical(self) -> FloatArray: ...  # (N, 6) canonical, NaN where out of range

    @property
    def corrected(self) -> FloatArray: ...  # (N, 6) canonical, NaN where refused

    @property
    def reason(self) -> NDArray[np.int64]: ...  # 0 answered, else a Reason code

    @property
    def message(self) -> list[str | None]: ...  # why, where refused

    @property
    def answered(self) -> NDArray[np.bool_]: ...

    def detail(self, i: int, number: Number) -> dict[str, object]:
        """How answer `i` came about, JSON-ready (the method's own account)."""
        ...


class Predictor(Protocol):
    """A model compiled for fast repeated prediction."""

    @property
    def method(self) -> str: ...

    def predict(self, sensors: FloatArray, params: PaperWeights) -> Prediction:
        """Answers for queries (N, 3) of corrected height, translation, angle; `params` are
        the paper's weights (the other methods have none)."""
        ...


class ModelFit(Protocol[Model_co]):
    """A fitted method's fit on the rig's pieces, the same arguments for every one (as
    `compensation.methods.fit_kinematic_gp`), returning the method's own model."""

    def __call__(
        self,
        teaching: TeachingSet,
        chain: Chain,
        rig: RigConfig,
        sensors_cfg: SensorsConfig | None = ...,
        working: WorkingRangeConfig | None = ...,
        *,
        scales: RigScales,
        restarts: int = ...,
        seed: int = ...,
        gp_max_points: int = ...,
        step: Step = ...,
        cache: FitCache | None = ...,
    ) -> Model_co: ...


@dataclass(frozen=True)
class MethodSetup:
    """What the methods need of the configuration, with the chain built once."""

    rig: RigConfig
    chain: Chain
    sensors: SensorsConfig
    working: WorkingRangeConfig
    sectors: SectorGridConfig
    compensation: CompensationConfig
    scales: RigScales

    @classmethod
    def from_config(cls, config: RodfeedConfig) -> MethodSetup:
        return cls(
            config.rig,
            Chain.from_config(config.rig),
            config.sensors,
            config.working_range,
            config.sectors,
            config.compensation,
            RigScales.from_config(config.compensation),
        )

    def fit_with(
        self,
        model_fit: ModelFit[Model],
        teaching: TeachingSet,
        step: Step,
        cache: FitCache | None,
    ) -> Model:
        """`model_fit` on this setup's rig, with the GP's knobs at their defaults."""
        return model_fit(
            teaching,
            self.chain,
            self.rig,
            self.sensors,
            self.working,
            scales=self.scales,
            step=step,
            cache=cache,
        )


class FittedModel(Protocol):
    """A fitted model of some method, as `fit` and `load` return it."""

    @property
    def method(self) -> str:
        """What the model file says it is (`auto` answers with one of the others)."""
        ...

    @property
    def rows_used(self) -> int: ...  # taught poses the model rests on

    @property
    def unassigned_lines(self) -> tuple[int, ...]: ...  # teaching lines it could not use

    def to_parameters(self) -> dict[str, Any]:
        """The model file's `parameters` (JSON-ready)."""
        ...

    def compile(self, setup: MethodSetup) -> Predictor: ...

    def taught_queries(self) -> FloatArray:
        """Sensor positions (N, 3) it was taught at: where its corrections are checked."""
        ...

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        """What `rodfeed fit` reports of it, after the model's path: `requested` is the
        method asked for, `rows` the taught poses it was given."""
        ...


# A registry entry's fit: a teaching set in memory and the configuration's setup in; told
# each step; sharing the identification and the GP between fits through the cache.
Fit = Callable[[TeachingSet, MethodSetup, Step, FitCache | None], FittedModel]
# A registry entry's load: a validated model file document, checked against this rig;
# the string names the file in errors.
Load = Callable[[ModelDocument, MethodSetup, str], FittedModel]
