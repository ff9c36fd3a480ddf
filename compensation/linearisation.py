"""The linearisation of a fit (`compensation.identification`): its Jacobian by central
differences, and the covariance of its parameters, made from the fit and checked when
read from a model file. Pure: numpy in, numpy out."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from compensation.errors import InputError

FloatArray = NDArray[np.float64]

# A Jacobian evaluates its central differences in batches of at most this many poses
# (parameter vectors × poses): a few MB of rotation matrices at a time.
BATCH_POSES = 40_000


def central_differences(
    f: Callable[[FloatArray], FloatArray], x: FloatArray, steps: FloatArray, rows: int
) -> FloatArray:
    """Central differences of `f`, which maps B points (B, P) to B rows (B, R), at `x`:
    exact to round-off for these smooth, nearly linear models. `rows`: poses per
    evaluation (the batch size follows from it)."""
    shift = np.diag(steps)
    points = np.concatenate([x + shift, x - shift])  # (2P, P): all + first, then all −
    chunk = max(1, BATCH_POSES // max(rows, 1))
    values = np.concatenate([f(points[i : i + chunk]) for i in range(0, len(points), chunk)])
    plus, minus = values[: len(x)], values[len(x) :]
    return np.asarray(((plus - minus) / (2.0 * steps[:, None])).T, dtype=np.float64)


def covariance_of_fit(jac: FloatArray, data_residual: FloatArray, free: int) -> FloatArray:
    """The parameters' covariance (K, K) of the least-squares fit, from its Jacobian
    (rows: 3N positions, 3N weighted orientations, then the prior's) and its data
    residual at the solution.

    Positions and orientations have variances of their own (0.3 mm against 0.15° · 10
    mm/° = 1.5 mm per axis in the simulated teaching): one pooled s² would lend the
    positions the orientations' noise. Each block's s² is its residual per degree of
    freedom (the parameters' split evenly), the prior's rows count as positions, and
    the fit's unit weights make it the sandwich (JᵀJ)⁻¹ Jᵀ Σ J (JᵀJ)⁻¹."""
    n_half = len(data_residual) // 2
    dof = max(n_half - free / 2.0, 1.0)
    s2_position = float(np.sum(data_residual[:n_half] ** 2) / dof)
    s2_orientation = float(np.sum(data_residual[n_half:] ** 2) / dof)
    variance = np.full(len(jac), s2_position)
    variance[n_half : 2 * n_half] = s2_orientation
    bread = np.linalg.pinv(jac.T @ jac)
    meat = jac.T @ (variance[:, None] * jac)
    cov = bread @ meat @ bread
    return np.asarray(0.5 * (cov + cov.T), dtype=np.float64)


def checked_covariance(value: object, size: int, bound: float) -> FloatArray:
    """A stored covariance, checked: (size, size), finite, bounded, symmetric, and
    positive semidefinite (a damaged one would pass or refuse queries at random)."""
    try:
        c = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("kinematic model: 'covariance' must be a matrix of numbers") from None
    if c.shape != (size, size) or not np.all(np.abs(c) <= bound):
        raise InputError(f"kinematic model: 'covariance' must be {size} x {size} finite numbers")
    scale = max(float(np.max(np.abs(c), initial=0.0)), 1e-300)
    if not np.allclose(c, c.T, rtol=0.0, atol=1e-9 * scale):
        raise InputError("kinematic model: 'covariance' must be symmetric")
    if size and float(np.linalg.eigvalsh(c).min()) < -1e-9 * scale:
        raise InputError("kinematic model: 'covariance' must be positive semidefinite")
    return c
