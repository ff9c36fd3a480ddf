"""Where a fitted model may answer (method §8; interfaces §2, §14): its support and its
own predictive uncertainty. `compensation.methods` re-exports these names.

* Support: each fitted model keeps the taught sensor positions. `support_distance` is
  the Euclidean distance to the nearest of them in sensor space divided by the rig's
  support scale (`RigScales.support`; by default (100 mm, 100 mm, 10°), one step of
  the default sector grid); beyond `[compensation] max_support_distance` a query is
  refused (0x84).
* Uncertainty: a model that knows its predictive standard deviation is refused beyond
  `max_std_mm` or `max_std_deg`. In mm it is the position's, the norm over x, y, z:
  the identification's (`compensation.uncertainty`: what the taught poses leave
  uncertain in the rig's parameters, large where the model extrapolates) and, for
  `kinematic+gp`, the GP's of its residual, combined (`combined_std`). In degrees it is
  the orientation GP's. An orientation std that is not modelled (None, or NaN where
  the orientation GP was left out) refuses nothing; the support distance, and
  `max_correction_deg` before any target, stay in force beside it. A position std is
  required (`Bounds.std_required`, which every fitted method's predictor sets): where a
  model knows none (a model without the identification's covariance, which the model
  file reader refuses already), nothing bounds its error, and it is refused.

The shipped `max_std_mm` of 1 mm is the gripper's 2 mm tolerance at two sigma.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from compensation.errors import Reason
from config.schema import CompensationConfig

FloatArray = NDArray[np.float64]

# `[compensation] support_scale` as shipped, H mm, L mm, θ °: for callers without a
# configuration (the plan of poses, the guide's kept-back poses).
SHIPPED_SUPPORT_SCALE = CompensationConfig().support_scale.as_tuple()


@dataclass(frozen=True)
class MethodPrediction:
    corrected: FloatArray  # (N, 6) canonical x, y, z mm, a, b, c degrees
    uncertainty_mm: FloatArray | None  # (N,) predictive std of the position, when known
    support_distance: FloatArray  # (N,) in steps of the support scale
    uncertainty_deg: FloatArray | None = None  # (N,) the same of the orientation (NaN: none)


@dataclass(frozen=True)
class Bounds:
    """The validity bounds of one predictor, from `[compensation]`."""

    max_support_distance: float
    max_std_mm: float = np.inf
    max_std_deg: float = np.inf
    # Refuse where the position std is not known (None, NaN) rather than let it pass.
    std_required: bool = False

    def as_tuple(self) -> tuple[float, float, float]:
        return self.max_support_distance, self.max_std_mm, self.max_std_deg


def combined_std(first: FloatArray | None, second: FloatArray | None) -> FloatArray | None:
    """The std of the sum of two independent parts (either may be unmodelled: None)."""
    if first is None or second is None:
        return second if first is None else first
    return np.asarray(np.sqrt(first**2 + second**2))


def support_distance(support: FloatArray, sensors: FloatArray, scale: FloatArray) -> FloatArray:
    """Distance (N,) from each query to the nearest taught pose, in steps of `scale` (3,)."""
    tree = cKDTree(np.asarray(support) / scale)
    q = np.atleast_2d(np.asarray(sensors, dtype=np.float64)) / scale
    distance, _ = tree.query(q)
    return np.asarray(distance, dtype=np.float64)


def validity_reasons(
    prediction: MethodPrediction,
    max_support_distance: float,
    max_std_mm: float = np.inf,
    max_std_deg: float = np.inf,
    *,
    std_required: bool = False,
) -> NDArray[np.int64]:
    """0 where the query is within the support threshold and, where the model knows its
    predictive std, within the std bounds; else Reason.NO_COMPENSATION. `std_required`:
    a position std that is not known (None, NaN) refuses too."""
    far = ~(prediction.support_distance <= max_support_distance)  # NaN: refused too
    if std_required:
        far |= _std_unknown(prediction)
    for std, bound in (
        (prediction.uncertainty_mm, max_std_mm),
        (prediction.uncertainty_deg, max_std_deg),
    ):
        if std is not None:
            far |= np.asarray(std) > bound  # NaN, not modelled, is not beyond
    return np.where(far, int(Reason.NO_COMPENSATION), 0).astype(np.int64)


def _std_unknown(prediction: MethodPrediction) -> NDArray[np.bool_]:
    n = len(prediction.support_distance)
    if prediction.uncertainty_mm is None:
        return np.ones(n, dtype=bool)
    return np.asarray(np.isnan(prediction.uncertainty_mm))


def why_invalid(prediction: MethodPrediction, i: int, bounds: Bounds) -> str:
    """Why query `i` is beyond the validity (`validity_reasons`): the support, then the std."""
    distance = prediction.support_distance[i]
    if not distance <= bounds.max_support_distance:
        return (
            f"{distance:.2f} grid steps from the nearest taught pose, beyond the model's "
            f"validity ({bounds.max_support_distance:g})"
        )
    if bounds.std_required and _std_unknown(prediction)[i]:
        return (
            "the predictive std of the correction is not known (a model without the "
            "identification's covariance), so nothing bounds its error (max_std_mm); fit "
            "it again"
        )
    for std, bound, unit, key in (
        (prediction.uncertainty_mm, bounds.max_std_mm, "mm", "max_std_mm"),
        (prediction.uncertainty_deg, bounds.max_std_deg, "°", "max_std_deg"),
    ):
        if std is not None and std[i] > bound:
            return (
                f"the predictive std of the correction is {std[i]:.3g} {unit}, beyond the "
                f"bound of {bound:g} {unit} ({key})"
            )
    return "beyond the model's validity"
