"""One query of `kinematic` or `kinematic+gp` on floats (`compensation.scalar`), and
`KinematicGPPredictor`, the predictor their models compile into.

A feed asks for one pose, on which the vectorised path would spend most of its time
in numpy's fixed cost per call. `KinematicGPPredictor.predict` comes here for a single
query and gets the same `FittedPrediction` as the vectorised path of
`methods.KinematicGPBatchPredictor` (to round-off), or None where the query is refused
(out of range, beyond the support or the std bounds): the vectorised path says why.
This module builds on `compensation.methods`, never the reverse.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from compensation import methods
from compensation.scalar import (
    ResidualOne,
    ScalarChain,
    in_working_range,
    matmul,
    rotvec_matrix,
    zyz_deg,
)
from compensation.uncertainty import StdLattice


@dataclass(frozen=True)
class Compiled:
    """What one query of a KinematicGPModel needs, made once per predictor."""

    nominal: ScalarChain
    kinematic: ScalarChain
    residual: ResidualOne | None
    support_scaled: NDArray[np.float64]  # (N, 3) taught poses in steps of the support scale
    support_scale: NDArray[np.float64]
    identification_std: StdLattice | None

    @classmethod
    def of(cls, predictor: methods.KinematicGPBatchPredictor) -> Compiled:
        fitted = predictor.fitted
        residual = fitted.residual
        return cls(
            ScalarChain.from_chain(predictor.chain),
            ScalarChain.from_kinematic(fitted.kinematic),
            None if residual is None else ResidualOne.of(residual),
            np.ascontiguousarray(fitted.support / fitted.support_scale),
            fitted.support_scale,
            predictor.identification_std,
        )


def predict_one(
    predictor: methods.KinematicGPBatchPredictor,
    compiled: Compiled,
    query: tuple[float, float, float],
) -> methods.FittedPrediction | None:
    if not in_working_range(query, predictor.working):
        return None
    d = compiled.support_scaled - np.asarray(query) / compiled.support_scale
    distance = math.sqrt(float(np.min(np.einsum("ij,ij->i", d, d))))
    if not distance <= predictor.max_support_distance:
        return None
    lattice = compiled.identification_std
    if lattice is None and compiled.residual is None:
        return None  # no position std at all: the vectorised path refuses and says why
    sk = math.nan if lattice is None else lattice.std_one_mm(*query)
    if sk > predictor.max_std_mm:  # NaN: not modelled
        return None
    position, rotation = compiled.kinematic.frames(*query)
    std_mm = None if lattice is None else np.array([sk])
    std_deg: NDArray[np.float64] | None = None
    if compiled.residual is not None:
        dp, dr, sp, sr = compiled.residual.predict(query)
        if lattice is not None:
            sp = math.sqrt(sp**2 + sk**2)  # `validity.combined_std`
        # A NaN position std is refused (the vectorised path says so); an orientation
        # std of NaN is not modelled.
        if not sp <= predictor.max_std_mm or sr > predictor.max_std_deg:
            return None
        position = (position[0] + dp[0], position[1] + dp[1], position[2] + dp[2])
        rotation = matmul(rotvec_matrix(dr), rotation)
        std_mm, std_deg = np.array([sp]), np.array([sr])
    euler = zyz_deg(rotation, compiled.kinematic.chart_reference_deg)
    return methods.FittedPrediction(
        np.array([compiled.nominal.pose(*query)]),
        np.array([[*position, *euler]]),
        np.zeros(1, dtype=np.int64),
        [None],
        std_mm,
        np.array([distance]),
        predictor.max_support_distance,
        predictor.fitted.choice,
        std_deg,
        predictor.max_std_mm,
        predictor.max_std_deg,
    )


class KinematicGPPredictor(methods.KinematicGPBatchPredictor):
    """The compiled model of `kinematic` or `kinematic+gp`: one query on floats where
    `predict_one` answers it, else (a batch, a refusal) the vectorised path."""

    @functools.cached_property
    def scalar_tables(self) -> Compiled:
        """What the one-query path needs, made once."""
        return Compiled.of(self)

    def predict(
        self, sensors: NDArray[np.float64], params: object = None
    ) -> methods.FittedPrediction:
        """Answers for queries (N, 3); `params` is unused (the paper's weights)."""
        q = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        if q.shape == (1, 3):  # a feed: on floats
            h, tr, t = q[0].tolist()
            one = predict_one(self, self.scalar_tables, (h, tr, t))
            if one is not None:
                return one
        return super().predict(q, params)
