"""The Kabsch fit of method §5 (Eq. 14–25), with its degenerate cases defined.

For theoretical points A and taught points B (n × 3): centroids cA, cB; centred
sets Ap, Bp; U = Apᵀ Bp = Ux · S · Uyᵀ; R = Uy · Uxᵀ; t = cB − R cA.

Points along a boundary line are collinear (the translation is a prismatic
joint), so U has rank 1 and the rotation about the line is not determined by
the data: every Kabsch solution maps the line the same way, and they differ
only off it. rodfeed makes the fit unique and proper:

* rank 3 or 2: the Kabsch rotation with the reflection corrected (the sign of
  the last singular vector flipped when det R = −1), the unique proper rotation;
* rank 1: the smallest rotation taking the line's direction in A to the
  direction that best fits B (Rodrigues), which leaves the directions normal to
  both alone;
* rank 0 (one point, or all points equal): R = I, a pure translation.

The rank counts only directions along which the theoretical points spread by
more than `min_spread` (RMS): a rotation estimated from a spread no larger
than the teaching jitter is noise. The paper says as much of its Euler
triplets ("the fit is in effect a translation"), and the same holds for the
rotation about a line estimated from points a millimetre off it.

On the line itself all of these agree with the paper's uncorrected fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Singular values below this fraction of the largest count as zero (round-off).
_RANK_RTOL = 1e-9


@dataclass(frozen=True)
class RigidFit:
    """corrected = rotation · a + translation."""

    rotation: FloatArray  # (3, 3)
    translation: FloatArray  # (3,)
    rank: int
    reflection_corrected: bool

    def apply(self, points: FloatArray) -> FloatArray:
        return np.asarray(points @ self.rotation.T + self.translation, dtype=np.float64)


def _minimal_rotation(u: FloatArray, w: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector u onto unit vector w."""
    axis = np.cross(u, w)
    s = float(np.linalg.norm(axis))
    c = float(np.dot(u, w))
    if s < 1e-15:
        if c > 0:
            return np.eye(3)
        # Opposite directions: a half turn about any axis normal to u.
        normal = np.cross(u, np.eye(3)[int(np.argmin(np.abs(u)))])
        normal /= np.linalg.norm(normal)
        return np.asarray(2.0 * np.outer(normal, normal) - np.eye(3), dtype=np.float64)
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.asarray(np.eye(3) + s * kx + (1.0 - c) * (kx @ kx), dtype=np.float64)


def paper_kabsch(theoretical: FloatArray, taught: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The paper's fit exactly as printed (no reflection correction): (R, t)."""
    ca, cb = theoretical.mean(axis=0), taught.mean(axis=0)
    ux, _, uyt = np.linalg.svd((theoretical - ca).T @ (taught - cb))
    r = uyt.T @ ux.T
    return r, cb - r @ ca


def as_printed(theoretical: FloatArray, taught: FloatArray) -> RigidFit:
    """`paper_kabsch` as a RigidFit: R may be a reflection, and the rotation about a line
    is whatever the SVD's round-off makes of it (`rodfeed fit --line-fit as-printed`).
    Its rank counts the singular values of U above round-off."""
    a = np.asarray(theoretical, dtype=np.float64)
    b = np.asarray(taught, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"need two (n, 3) point sets of equal size, got {a.shape}, {b.shape}")
    rotation, translation = paper_kabsch(a, b)
    s = np.linalg.svd((a - a.mean(axis=0)).T @ (b - b.mean(axis=0)), compute_uv=False)
    rank = int(np.sum(s > max(_RANK_RTOL * float(s[0]), 1e-300)))
    return RigidFit(np.asarray(rotation), np.asarray(translation), rank, False)


def kabsch(theoretical: FloatArray, taught: FloatArray, min_spread: float = 0.0) -> RigidFit:
    """The rigid motion taking theoretical points (n, 3) to taught ones, made unique.

    Directions along which the theoretical points spread less than `min_spread`
    (RMS, in their unit) count as undetermined.
    """
    a = np.asarray(theoretical, dtype=np.float64)
    b = np.asarray(taught, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise ValueError(f"need two (n, 3) point sets of equal size, got {a.shape}, {b.shape}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    ap, bp = a - ca, b - cb
    spread_a = np.linalg.svd(ap, compute_uv=False) / np.sqrt(len(a))
    floor = max(min_spread, _RANK_RTOL * float(spread_a[0]), 1e-15)
    rank_a = int(np.sum(spread_a > floor))

    corrected = False
    if rank_a == 0:
        rotation = np.eye(3)
        rank = 0
    else:
        ux, s, uyt = np.linalg.svd(ap.T @ bp)
        rank = min(rank_a, int(np.sum(s > _RANK_RTOL * s[0])))
        if rank == 0:
            rotation = np.eye(3)
        elif rank == 1:
            # Collinear theoretical points: only the line's direction is determined.
            rotation = _minimal_rotation(ux[:, 0], uyt[0])
            rank = 1
        else:
            d = np.sign(np.linalg.det(uyt.T @ ux.T))
            corrected = bool(d < 0)
            rotation = uyt.T @ np.diag([1.0, 1.0, d]) @ ux.T
    translation = cb - rotation @ ca
    return RigidFit(
        np.asarray(rotation, dtype=np.float64), np.asarray(translation), rank, corrected
    )
