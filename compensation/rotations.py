"""Rotation matrices and Z-Y-Z Euler angles, vectorised, in degrees.

Convention (the robot's own): R = Rz(A) · Ry(B) · Rz(C), intrinsic z-y'-z''.
The *canonical* triplet has B in [0°, 180°] and A, C in [−180°, 180°). At
B = 0° or 180° only A + C or A − C is defined; a reference triplet then
decides the split (the one nearest to it), which is how rodfeed keeps the rig's
orientation continuous through θ = 0.

Every difference of angles here is taken on the circle.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# Below this |sin B| the Z-Y-Z triplet is treated as singular (only A ± C defined).
GIMBAL_EPS = 1e-12
# Wrapped angles this close below +180° are written as −180°, so that round-off
# never makes the same rotation print as 179.99999999999997 and −180.
WRAP_SNAP_DEG = 1e-9


def wrap_deg(angle_deg: Array | float) -> Array:
    """Angles wrapped into [−180°, 180°)."""
    a = np.asarray(angle_deg, dtype=np.float64)
    wrapped = (a + 180.0) % 360.0 - 180.0
    return np.where(wrapped >= 180.0 - WRAP_SNAP_DEG, -180.0, wrapped)


def angle_diff_deg(a_deg: Array | float, b_deg: Array | float) -> Array:
    """a − b on the circle, in [−180°, 180°)."""
    return wrap_deg(np.asarray(a_deg, dtype=np.float64) - np.asarray(b_deg, dtype=np.float64))


# For a rotation about axis k: the plane (i, j) it turns, in right-handed order.
_PLANE = {"x": (1, 2, 0), "y": (2, 0, 1), "z": (0, 1, 2)}


def axis_rotation(axis: str, angle_deg: Array) -> Array:
    """Rotation matrices (…, 3, 3) about a principal axis by angle_deg (…)."""
    if axis not in _PLANE:
        raise ValueError(f"unknown axis {axis!r}")
    t = np.radians(np.asarray(angle_deg, dtype=np.float64))
    c, s = np.cos(t), np.sin(t)
    i, j, k = _PLANE[axis]
    out = np.zeros((*t.shape, 3, 3))
    out[..., k, k] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., j, i] = s
    out[..., i, j] = -s
    return out


def matrix_from_zyz_deg(euler_deg: Array) -> Array:
    """Rotation matrices (…, 3, 3) from Z-Y-Z triplets (…, 3) in degrees."""
    e = np.asarray(euler_deg, dtype=np.float64)
    return (
        axis_rotation("z", e[..., 0])
        @ axis_rotation("y", e[..., 1])
        @ axis_rotation("z", e[..., 2])
    )


def _gimbal_split(
    total_deg: Array, ref_first_deg: Array, ref_third_deg: Array, sign: Array
) -> tuple[Array, Array]:
    """Split A + sign·C = total between A and C, nearest to a reference (A₀, C₀)."""
    excess = angle_diff_deg(total_deg, ref_first_deg + sign * ref_third_deg)
    return ref_first_deg + excess / 2.0, ref_third_deg + sign * excess / 2.0


def zyz_deg_from_matrix(matrix: Array, reference_deg: Array | None = None) -> Array:
    """Canonical Z-Y-Z triplets (…, 3), B in [0°, 180°], A and C wrapped.

    `reference_deg` (broadcastable to (…, 3)) only matters at the singularity,
    where the split of A ± C nearest to it is taken; without one, A = 0 there.
    """
    m = np.asarray(matrix, dtype=np.float64)
    r22 = np.clip(m[..., 2, 2], -1.0, 1.0)
    sin_b = np.hypot(m[..., 0, 2], m[..., 1, 2])
    b = np.degrees(np.arctan2(sin_b, r22))
    a = np.degrees(np.arctan2(m[..., 1, 2], m[..., 0, 2]))
    c = np.degrees(np.arctan2(m[..., 2, 1], -m[..., 2, 0]))

    singular = sin_b < GIMBAL_EPS
    if np.any(singular):
        # B = 0: R = Rz(A + C).  B = 180°: R = Rz(A − C) · Ry(180°).
        up = r22 > 0
        total = np.where(
            up,
            np.degrees(np.arctan2(m[..., 1, 0], m[..., 0, 0])),
            np.degrees(np.arctan2(-m[..., 1, 0], -m[..., 0, 0])),
        )
        sign = np.where(up, 1.0, -1.0)
        if reference_deg is None:
            a_s, c_s = np.zeros_like(total), sign * total
        else:
            ref = np.broadcast_to(np.asarray(reference_deg, dtype=np.float64), (*m.shape[:-2], 3))
            a_s, c_s = _gimbal_split(total, ref[..., 0], ref[..., 2], sign)
        a = np.where(singular, a_s, a)
        c = np.where(singular, c_s, c)
        b = np.where(singular, np.where(up, 0.0, 180.0), b)
    return np.stack([wrap_deg(a), b, wrap_deg(c)], axis=-1)


def nearest_equivalent_zyz_deg(euler_deg: Array, reference_deg: Array) -> Array:
    """The Z-Y-Z triplet of the same rotation nearest (on the circle) to a reference.

    Every rotation has two Z-Y-Z branches, (A, B, C) and (A + 180°, −B, C + 180°),
    each modulo 360° per angle; the result is the one closest to the reference, so
    that differences to it are small and continuous (B may leave [0°, 180°]). At the
    singularity the split of A ± C nearest to the reference is taken.
    """
    e = np.asarray(euler_deg, dtype=np.float64)
    ref = np.broadcast_to(np.asarray(reference_deg, dtype=np.float64), e.shape)
    return nearest_branch_zyz_deg(zyz_deg_from_matrix(matrix_from_zyz_deg(e), ref), ref)


def nearest_branch_zyz_deg(canon: Array, ref: Array) -> Array:
    """`nearest_equivalent_zyz_deg` for a triplet that is canonical already."""
    flipped = canon + np.array([180.0, 0.0, 180.0])
    flipped[..., 1] = -canon[..., 1]
    d_canon = angle_diff_deg(canon, ref)
    d_flip = angle_diff_deg(flipped, ref)
    use_flip = np.sum(d_flip**2, axis=-1) < np.sum(d_canon**2, axis=-1)
    delta = np.where(use_flip[..., None], d_flip, d_canon)
    return np.asarray(ref + delta, dtype=np.float64)


def fold_zyz_deg(euler_deg: Array) -> Array:
    """Canonical form of a Z-Y-Z triplet by branch arithmetic, without a matrix.

    (A, B, C) is the same rotation as (A, B mod 360°, C) and as (A + 180°, −B, C + 180°);
    B is folded into [0°, 180°] with the matching A and C. At B = 0° or 180° the
    triplet's own split of A ± C is kept.
    """
    e = np.asarray(euler_deg, dtype=np.float64)
    b = wrap_deg(e[..., 1])
    flip = b < 0
    half = np.where(flip, 180.0, 0.0)
    return np.stack([wrap_deg(e[..., 0] + half), np.abs(b), wrap_deg(e[..., 2] + half)], axis=-1)


def canonical_zyz_deg(euler_deg: Array, reference_deg: Array | None = None) -> Array:
    """Canonical form (B in [0°, 180°], A and C wrapped) of any Z-Y-Z triplet."""
    return zyz_deg_from_matrix(matrix_from_zyz_deg(euler_deg), reference_deg)


def rotation_angle_deg(a_matrix: Array, b_matrix: Array) -> Array:
    """The angle of the rotation taking a to b (…), degrees in [0°, 180°]."""
    rel = np.swapaxes(a_matrix, -1, -2) @ b_matrix
    cos_t = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    # atan2 of sine and cosine keeps small angles exact, where arccos loses half the digits.
    axial = np.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        axis=-1,
    )
    sin_t = np.linalg.norm(axial, axis=-1) / 2.0
    return np.asarray(np.degrees(np.arctan2(sin_t, cos_t)), dtype=np.float64)
