"""What the taught poses leave uncertain in an identified rig, and the Jacobian
the plan conditions.

An identification knows the covariance of its parameters (`KinematicModel.covariance`,
`compensation.linearisation`: the sandwich of the fit at the solution, from the residual
variances of positions and of orientations, so that a misfit the chain cannot
represent widens it too). Propagated to a query it is the predictive std of the
identified position there: small among the taught poses, growing where the model
extrapolates. Taught on the paper's one sector (16 poses, the compliant simulated
rig), 2000 queries over the range: 217 within 1 mm of std (their errors 0.82 mm RMS),
959 beyond it within the support distance (2.33 mm RMS had they been answered), 824
beyond the support (6.25 mm). On planned poses it follows the error: 12 poses on the
geometric rig, median std 0.32–0.49 mm against 0.36–0.55 mm RMS error.

`StdLattice` tabulates that std once per predictor at the nodes of a lattice over the
working range (one support step apart, the ends included) and answers each query with
the largest std at the corners of its cell: one number per cell, the same for the
vectorised and the one-query path, and never below the std at the corners (the std is
smooth, a quadratic form of the chain's derivatives). Pure: numpy in, numpy out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from compensation.errors import InputError
from compensation.identification import (
    KinematicModel,
    Layout,
    _as_sensors,
    _select_identifiable,
    forward,
    forward_batch,
    orientation_residual_deg,
)
from compensation.linearisation import central_differences
from config.schema import IDENTIFICATION_MM_PER_DEG, RigConfig, WorkingRangeConfig

FloatArray = NDArray[np.float64]


def position_jacobian(kin: KinematicModel, sensors: FloatArray) -> FloatArray:
    """d(feed position, mm)/d(free parameters) at `kin`, (N, 3, K) in the covariance's
    order, by central differences (as `identify`)."""
    s = _as_sensors(sensors)
    free = np.array(kin.free_parameters(), dtype=np.intp)
    if not len(free):
        return np.zeros((len(s), 3, 0))

    def positions(x: FloatArray) -> FloatArray:  # (B, K) -> (B, 3N)
        values = np.repeat(kin.values[None], len(x), axis=0)
        values[:, free] = x
        return forward_batch(kin.layout, values, s)[0].reshape(len(x), -1)

    jac = central_differences(positions, kin.values[free], kin.layout.steps()[free], len(s))
    return jac.reshape(len(s), 3, len(free))


def position_std_mm(kin: KinematicModel, sensors: FloatArray) -> FloatArray | None:
    """One standard deviation (N,) of the identified position (the norm over x, y, z:
    √ of the summed variances), or None where the model has no covariance."""
    if kin.covariance is None:
        return None
    jac = position_jacobian(kin, sensors)
    variance = np.einsum("nok,kl,nol->n", jac, kin.covariance, jac)
    return np.asarray(np.sqrt(np.clip(variance, 0.0, None)), dtype=np.float64)


@dataclass(frozen=True)
class StdLattice:
    """The identification's position std over the working range, one value per cell."""

    low: FloatArray  # (3,) the working range's lower corner, H mm, L mm, θ °
    step: FloatArray  # (3,) a cell's size
    cells: NDArray[np.intp]  # (3,) cells per axis
    cell_std_mm: FloatArray  # (cells H, cells L, cells θ): largest std at its corners
    # The same on floats and lists, for `std_one_mm` (a feed: a microsecond, not four).
    one: tuple[tuple[float, ...], tuple[float, ...], tuple[int, ...], list[list[list[float]]]] = (
        field(init=False, repr=False, compare=False)
    )

    def __post_init__(self) -> None:
        low = tuple(float(v) for v in self.low)
        step = tuple(float(v) for v in self.step)
        last = tuple(int(n) - 1 for n in self.cells)
        object.__setattr__(self, "one", (low, step, last, self.cell_std_mm.tolist()))

    @classmethod
    def build(
        cls,
        kin: KinematicModel,
        working: WorkingRangeConfig,
        support_scale: FloatArray,
        *,
        variance_share: float = 1.0,
    ) -> StdLattice | None:
        """None where `kin` has no covariance (a model written before models carried one).

        `variance_share` scales the covariance: with a residual GP on top, the share of
        the residual it leaves as noise (`ResidualModel.unexplained_position_share`).
        The identification's s² counts every misfit of the chain; the GP learns the
        smooth part of that misfit and states its own std for it, so counting it in both
        would refuse well-taught poses (48 planned poses: 1.1 mm instead of 0.5 mm)."""
        if not 0.0 <= variance_share <= 1.0:  # NaN too
            raise InputError(f"the variance share must be within [0, 1], got {variance_share}")
        if kin.covariance is None:
            return None
        boxes = (working.height_mm, working.translation_mm, working.angle_deg)
        low = np.array([b.min for b in boxes], dtype=np.float64)
        span = np.array([b.max - b.min for b in boxes], dtype=np.float64)
        cells = np.maximum(np.ceil(span / np.asarray(support_scale)), 1).astype(np.intp)
        axes = [np.linspace(lo, lo + sp, n + 1) for lo, sp, n in zip(low, span, cells, strict=True)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        std = position_std_mm(kin, nodes)
        assert std is not None
        grid = (std * np.sqrt(variance_share)).reshape(*(cells + 1))
        corners = [
            grid[i : i + cells[0], j : j + cells[1], k : k + cells[2]]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ]
        step = np.where(span > 0, span / cells, 1.0)
        return cls(low, step, cells, np.max(np.stack(corners), axis=0))

    def std_mm(self, sensors: FloatArray) -> FloatArray:
        """The std (N,) of each query's cell; a query beyond the range takes the nearest
        cell's (the range check refuses it anyway)."""
        s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        index = np.floor((s - self.low) / self.step).astype(np.intp)
        index = np.clip(index, 0, self.cells - 1)
        return np.asarray(self.cell_std_mm[index[:, 0], index[:, 1], index[:, 2]])

    def std_one_mm(self, height_mm: float, translation_mm: float, angle_deg: float) -> float:
        """`std_mm` of one query, on floats (the feed's path; a finite query, as the range
        check lets through)."""
        (h0, l0, t0), (dh, dl, dt), (nh, nl, nt), table = self.one
        i = min(max(math.floor((height_mm - h0) / dh), 0), nh)
        j = min(max(math.floor((translation_mm - l0) / dl), 0), nl)
        k = min(max(math.floor((angle_deg - t0) / dt), 0), nt)
        return table[i][j][k]


def jacobian_for_planning(
    rig: RigConfig, sensors: FloatArray, *, mm_per_deg: float = IDENTIFICATION_MM_PER_DEG
) -> tuple[FloatArray, list[str]]:
    """The identification Jacobian at the nominal rig, (6N, P') over the parameters that
    a rich set of poses can separate, and their names; rows are pose-major (6 per pose),
    orientation rows weighted by `mm_per_deg` as in `identify` (by default the shipped
    `[compensation] identification_mm_per_deg`)."""
    layout = Layout.from_rig(rig)
    s = _as_sensors(sensors)
    position, rotation = forward(layout, np.zeros(layout.size), s)

    def per_pose(values: FloatArray) -> FloatArray:  # (B, P) -> (B, 6N), pose-major
        p, r = forward_batch(layout, values, s)
        d = orientation_residual_deg(r, rotation) * mm_per_deg
        return np.concatenate([p - position, d], axis=2).reshape(len(values), -1)

    jac = central_differences(per_pose, np.zeros(layout.size), layout.steps(), len(s))
    kept, _ = _select_identifiable(jac, layout)
    return jac[:, kept], [layout.parameters[i].name for i in kept]
