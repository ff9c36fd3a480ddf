"""One query without numpy's fixed cost per call: the scalar twins of the chain, the
identified chain, the Z-Y-Z conversions and the GP.

A feed asks for one pose; the vectorised path spends about 150 numpy calls of a few
µs each on it (about 340 µs). These are the same formulas in plain `math` on floats
(the GP keeps small numpy: its sums run over every taught pose). Each returns what its
vectorised twin returns to round-off; tests/compensation/test_scalar.py holds them to 1e-9 over the
working range. Rare cases (a refusal, a singular weight) are not repeated here: the
callers take the vectorised path for them, which defines them.

Pure: floats in, floats out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.blas import dtrsv

from compensation.identification import SENSOR_FOR_VARIABLE, KinematicModel
from compensation.kinematics import VARIABLES, Chain
from compensation.residual import ComponentGP, ResidualModel
from compensation.rotations import GIMBAL_EPS, WRAP_SNAP_DEG
from config.schema import WorkingRangeConfig

Vec = tuple[float, float, float]
Mat = tuple[Vec, Vec, Vec]
IDENTITY: Mat = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_PLANE = {"x": (1, 2, 0), "y": (2, 0, 1), "z": (0, 1, 2)}  # as compensation.rotations
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
_SQRT5 = math.sqrt(5.0)


# --- rotations (compensation.rotations) ---------------------------------------------------


def wrap(angle_deg: float) -> float:
    wrapped = (angle_deg + 180.0) % 360.0 - 180.0
    return -180.0 if wrapped >= 180.0 - WRAP_SNAP_DEG else wrapped


def mat(m: Sequence[Sequence[float]] | NDArray[np.float64]) -> Mat:
    """A 3 × 3 of floats from nested sequences or a numpy matrix."""
    if isinstance(m, np.ndarray):
        m = m.tolist()
    return (
        (float(m[0][0]), float(m[0][1]), float(m[0][2])),
        (float(m[1][0]), float(m[1][1]), float(m[1][2])),
        (float(m[2][0]), float(m[2][1]), float(m[2][2])),
    )


def matmul(a: Mat, b: Mat) -> Mat:
    # Unrolled: this is most of the chain's cost, and a loop or a closure doubles it.
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    (b00, b01, b02), (b10, b11, b12), (b20, b21, b22) = b
    return (
        (a00 * b00 + a01 * b10 + a02 * b20, a00 * b01 + a01 * b11 + a02 * b21,
         a00 * b02 + a01 * b12 + a02 * b22),
        (a10 * b00 + a11 * b10 + a12 * b20, a10 * b01 + a11 * b11 + a12 * b21,
         a10 * b02 + a11 * b12 + a12 * b22),
        (a20 * b00 + a21 * b10 + a22 * b20, a20 * b01 + a21 * b11 + a22 * b21,
         a20 * b02 + a21 * b12 + a22 * b22),
    )  # fmt: skip


def matvec(a: Mat, v: Sequence[float]) -> Vec:
    return (
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    )


def axis_rotation(axis: str, angle_deg: float) -> Mat:
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    i, j, k = _PLANE[axis]
    out = [[0.0] * 3 for _ in range(3)]
    out[k][k] = 1.0
    out[i][i] = out[j][j] = c
    out[j][i], out[i][j] = s, -s
    return mat(out)


def rotvec_matrix(rotvec_deg: Sequence[float]) -> Mat:
    """exp of a rotation vector in degrees, by its quaternion (as scipy's from_rotvec)."""
    x, y, z = (math.radians(v) for v in rotvec_deg)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle <= 1e-3:  # scipy's Taylor series of sin(θ/2)/θ
        scale = 0.5 - angle**2 / 48 + angle**4 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    qx, qy, qz, w = x * scale, y * scale, z * scale, math.cos(angle / 2)
    return (
        (1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * w), 2 * (qx * qz + qy * w)),
        (2 * (qx * qy + qz * w), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * w)),
        (2 * (qx * qz - qy * w), 2 * (qy * qz + qx * w), 1 - 2 * (qx * qx + qy * qy)),
    )


def zyz_deg(m: Mat, reference: Sequence[float] | None = None) -> Vec:
    """`zyz_deg_from_matrix` of one matrix: canonical, B in [0°, 180°]."""
    r22 = min(max(m[2][2], -1.0), 1.0)
    sin_b = math.hypot(m[0][2], m[1][2])
    b = math.degrees(math.atan2(sin_b, r22))
    a = math.degrees(math.atan2(m[1][2], m[0][2]))
    c = math.degrees(math.atan2(m[2][1], -m[2][0]))
    if sin_b < GIMBAL_EPS:
        up = r22 > 0
        if up:
            total = math.degrees(math.atan2(m[1][0], m[0][0]))
        else:
            total = math.degrees(math.atan2(-m[1][0], -m[0][0]))
        sign = 1.0 if up else -1.0
        if reference is None:
            a, c = 0.0, sign * total
        else:
            excess = wrap(total - (reference[0] + sign * reference[2]))
            a, c = reference[0] + excess / 2.0, reference[2] + sign * excess / 2.0
        b = 0.0 if up else 180.0
    return wrap(a), b, wrap(c)


def nearest_branch(canon: Sequence[float], ref: Sequence[float]) -> Vec:
    """`nearest_branch_zyz_deg` of one canonical triplet."""
    d_canon = [wrap(canon[i] - ref[i]) for i in range(3)]
    flipped = (canon[0] + 180.0, -canon[1], canon[2] + 180.0)
    d_flip = [wrap(flipped[i] - ref[i]) for i in range(3)]
    use_flip = sum(d * d for d in d_flip) < sum(d * d for d in d_canon)
    delta = d_flip if use_flip else d_canon
    return ref[0] + delta[0], ref[1] + delta[1], ref[2] + delta[2]


def fold(e: Sequence[float]) -> Vec:
    """`fold_zyz_deg` of one triplet."""
    b = wrap(e[1])
    half = 180.0 if b < 0 else 0.0
    return wrap(e[0] + half), abs(b), wrap(e[2] + half)


# --- chains (compensation.kinematics, compensation.identification) ------------------------


@dataclass(frozen=True)
class _Link:
    turn_before: Mat  # a constant rotation before the link's translation (I: none)
    offset_mm: Vec
    prismatic: int | None  # index of (height, translation, angle)
    prismatic_axis: int
    revolute: int | None
    revolute_axis: str
    tilt: Mat  # a constant rotation before the joint's (I: none)


@dataclass(frozen=True)
class ScalarChain:
    """A chain as a program on floats: the nominal chain, or an identified one."""

    base_rotation: Mat
    base_offset_mm: Vec
    links: tuple[_Link, ...]
    feed_point_mm: Vec
    tool: Mat  # the tool mounting, after the last link
    angle_sign: float
    sensor_scale: Vec  # each sensor value v enters as (1 + scale) · v + zero
    sensor_zero: Vec
    chart_reference_deg: Vec

    @classmethod
    def from_chain(cls, chain: Chain) -> ScalarChain:
        links = tuple(
            _Link(
                IDENTITY,
                _vec(link.offset_mm),
                link.prismatic,
                link.prismatic_axis,
                link.revolute,
                link.revolute_axis,
                IDENTITY,
            )
            for link in chain.links
        )
        zeros = (0.0, 0.0, 0.0)
        return cls(
            IDENTITY,
            zeros,
            links,
            _vec(chain.feed_point_mm),
            mat(chain.tool_mount),
            chain.angle_sign,
            zeros,
            zeros,
            _vec(chain.chart_reference_deg),
        )

    @classmethod
    def from_kinematic(cls, model: KinematicModel) -> ScalarChain:
        """The identified chain of `identification.forward`, its constants taken once."""
        layout, values = model.layout, model.values
        rig = layout.rig

        def vec(prefix: str) -> Vec:
            return _vec(layout.vec(values, prefix))

        def value(name: str) -> float:
            return float(values[layout.index[name]])

        links = []
        for link in rig.links:
            name = f"link.{link.name}"
            offset = np.asarray(link.offset_mm) + layout.vec(values, f"{name}.offset_mm")
            links.append(
                _Link(
                    rotvec_matrix(vec(f"{name}.rotvec_deg")),
                    _vec(offset),
                    None if link.prismatic is None else VARIABLES.index(link.prismatic),
                    _AXIS_INDEX[link.prismatic_axis],
                    None if link.revolute is None else VARIABLES.index(link.revolute),
                    link.revolute_axis,
                    rotvec_matrix(vec(f"{name}.axis_tilt_deg"))
                    if link.revolute is not None
                    else IDENTITY,
                )
            )
        sensors = [SENSOR_FOR_VARIABLE[v] for v in VARIABLES]
        units = ["deg" if v == "angle" else "mm" for v in VARIABLES]
        feed = np.asarray(rig.feed_point_mm) + layout.vec(values, "feed_point.offset_mm")
        return cls(
            rotvec_matrix(vec("base.rotvec_deg")),
            vec("base.offset_mm"),
            tuple(links),
            _vec(feed),
            matmul(mat(layout.chain.tool_mount), rotvec_matrix(vec("tool.rotvec_deg"))),
            rig.angle_sign,
            _vec([value(f"sensor.{s}.scale") for s in sensors]),
            _vec([value(f"sensor.{s}.zero_{u}") for s, u in zip(sensors, units, strict=True)]),
            _vec(layout.chain.chart_reference_deg),
        )

    def frames(self, height_mm: float, translation_mm: float, angle_deg: float) -> tuple[Vec, Mat]:
        """Feed-point position and tool rotation of one query."""
        raw = (height_mm, translation_mm, angle_deg)
        var = [(1.0 + self.sensor_scale[k]) * raw[k] + self.sensor_zero[k] for k in range(3)]
        rotation, position = self.base_rotation, list(self.base_offset_mm)
        for link in self.links:
            if link.turn_before is not IDENTITY:
                rotation = matmul(rotation, link.turn_before)
            step = list(link.offset_mm)
            if link.prismatic is not None:
                step[link.prismatic_axis] += var[link.prismatic]
            moved = matvec(rotation, step)
            position = [position[i] + moved[i] for i in range(3)]
            if link.revolute is not None:
                turn = axis_rotation(link.revolute_axis, self.angle_sign * var[link.revolute])
                if link.tilt is not IDENTITY:
                    turn = matmul(link.tilt, turn)
                rotation = matmul(rotation, turn)
        feed = matvec(rotation, self.feed_point_mm)
        tip = (position[0] + feed[0], position[1] + feed[1], position[2] + feed[2])
        return tip, matmul(rotation, self.tool)

    def pose(self, height_mm: float, translation_mm: float, angle_deg: float) -> list[float]:
        """`Chain.poses` of one query: x, y, z, canonical a, b, c."""
        position, rotation = self.frames(height_mm, translation_mm, angle_deg)
        return [*position, *zyz_deg(rotation, self.chart_reference_deg)]


def _vec(values: Sequence[float] | NDArray[np.float64]) -> Vec:
    return float(values[0]), float(values[1]), float(values[2])


def in_working_range(q: Vec, working: WorkingRangeConfig) -> bool:
    """True where `out_of_range` finds nothing wrong (it says what, where it does)."""
    boxes = (working.height_mm, working.translation_mm, working.angle_deg)
    if not all(box.min <= v <= box.max for box, v in zip(boxes, q, strict=True)):
        return False  # NaN too
    for exclusion in working.exclusions:
        bounds = (exclusion.height_mm, exclusion.translation_mm, exclusion.angle_deg)
        if all(b is None or b.min <= v <= b.max for b, v in zip(bounds, q, strict=True)):
            return False
    return True


# --- the residual GP (compensation.residual) ----------------------------------------------


@dataclass(frozen=True)
class ResidualOne:
    """A `ResidualModel` for one query: Δp (mm), δ (rotation vector, °) and their stds.

    The six outputs' kernels are evaluated together, (C, N) at once; each output's
    triangular solve stays its own (the same LAPACK as `ComponentGP.predict`)."""

    input_scale: NDArray[np.float64]  # (3,)
    inputs: NDArray[np.float64]  # (C, N, 3) training inputs divided by each length scale
    inverse_length: NDArray[np.float64]  # (C, 3)
    signal2: NDArray[np.float64]  # (C, 1)
    alpha_scaled: NDArray[np.float64]  # (C, N) K⁻¹y times the output scale
    cholesky_f: tuple[NDArray[np.float64], ...]  # lower factors, Fortran order for dtrsv
    output_scale2: tuple[float, ...]
    rotation: bool

    @classmethod
    def of(cls, model: ResidualModel) -> ResidualOne:
        groups = [model.position] + ([model.rotation] if model.rotation is not None else [])
        gps: list[ComponentGP] = [g for group in groups for g in group.components]
        return cls(
            model.input_scale,
            np.stack([g.inputs / g.length for g in gps]),
            np.stack([1.0 / g.length for g in gps]),
            np.array([[g.signal**2] for g in gps]),
            np.stack([g.alpha * g.output_scale for g in gps]),
            tuple(np.asfortranarray(g.cholesky) for g in gps),
            tuple(g.output_scale**2 for g in gps),
            model.rotation is not None,
        )

    def predict(self, sensors: Vec) -> tuple[Vec, Vec, float, float]:
        u = np.asarray(sensors, dtype=np.float64) / self.input_scale
        d = self.inputs - (u * self.inverse_length)[:, None, :]
        r = np.sqrt(np.einsum("cij,cij->ci", d, d))
        k = self.signal2 * (1.0 + _SQRT5 * r + 5.0 / 3.0 * r * r) * np.exp(-_SQRT5 * r)
        mean = np.einsum("cn,cn->c", k, self.alpha_scaled).tolist()
        var = []
        for c, chol in enumerate(self.cholesky_f):
            v = dtrsv(chol, k[c], lower=1)
            var.append(max(float(self.signal2[c, 0]) - float(v @ v), 0.0) * self.output_scale2[c])
        dp = (mean[0], mean[1], mean[2])
        sp = math.sqrt(var[0] + var[1] + var[2])
        if not self.rotation:
            return dp, (0.0, 0.0, 0.0), sp, math.nan
        return dp, (mean[3], mean[4], mean[5]), sp, math.sqrt(var[3] + var[4] + var[5])
