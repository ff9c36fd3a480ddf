"""Kinematic identification: the rig's real parameters from taught poses.

The forward model is the configured link table (method §3) with corrections:

    T = Base · Π_links [ exp(w_i) · Trans(offset_i + δ_i + v_i · axis_i) · exp(a_i) · Raxis(±v_i) ]
    p = T · (feed + δ_feed),   R_tool = R_T · Ry(180°) · Rz(c0) · exp(w_tool)

* `Base` is the robot-base-to-rig transform (rotation vector, translation);
* per link: a rotation error `w_i` before its translation (for the link after a
  revolute joint it tilts that link's prismatic axis), an offset correction `δ_i`,
  and for revolute links an axis tilt `a_i` before the joint rotation;
* the feed point correction and the gripper/tool mounting rotation (it holds the
  error of c0 as its z component);
* each sensor value v is corrected as (1 + s) · v + z before it enters the chain.

Rotation vectors are in degrees. Residuals are positions in mm and orientations
as the rotation vector of R_model · R_taughtᵀ (world frame, degrees) times
`mm_per_deg`, so that 1° weighs like that many mm. That weight is the rig's, not this
module's: callers pass `[compensation] identification_mm_per_deg`.

Many of these corrections cannot be told apart by any data (a translation before
the first rotation is the base translation; a rotation after a constant link is
the base rotation; a sensor zero is a link offset ...). The fit finds them from the
Jacobian: an ordered Gram-Schmidt pass over the column-normalised Jacobian fixes
each parameter that is (numerically) a linear combination of parameters earlier
in a preference order, and an SVD of what is left finds weakly determined
directions, whose parameters get a Tikhonov prior toward zero correction. Only
those are biased; the others are fitted freely. The result says which and why.

Pure: numpy in, numpy out.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from compensation.errors import InputError
from compensation.kinematics import VARIABLES, Chain
from compensation.linearisation import central_differences, checked_covariance, covariance_of_fit
from compensation.rotations import axis_rotation, matrix_from_zyz_deg, zyz_deg_from_matrix
from compensation.teaching import TeachingSet
from config.base import JOINT_VARIABLES, SENSOR_NAMES
from config.schema import RigConfig

FloatArray = NDArray[np.float64]
Loss = Literal["linear", "soft_l1", "huber", "cauchy"]

METHOD = "kinematic"
_AXES = ("x", "y", "z")
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
SENSOR_FOR_VARIABLE: dict[str, str] = dict(zip(JOINT_VARIABLES, SENSOR_NAMES, strict=True))
# No parameter of a rig is this large (mm, degrees, scale fractions); see from_parameters.
MAX_ABS_PARAMETER = 1e4
# A column whose part not explained by the preferred columns is below this fraction
# of its norm is a linear combination of them: the data cannot separate it.
DEPENDENT_TOL = 1e-6
# Directions whose singular value is below this fraction of the largest one (on the
# column-normalised Jacobian) are weakly determined and regularised.
WEAK_RATIO = 1e-3
# Parameters loading a weak direction more than this (unit singular vector) are named.
WEAK_LOADING = 0.2
# Prior standard deviations of the corrections, per kind (natural units).
PRIOR_SIGMA = {"mm": 10.0, "deg": 1.0, "scale": 0.01}
# Central-difference steps per kind (natural units).
_STEP = {"mm": 1e-4, "deg": 1e-5, "scale": 1e-7}


@dataclass(frozen=True)
class ParameterInfo:
    name: str
    kind: str  # "mm", "deg" or "scale"
    preference: int  # lower: kept first when parameters cannot be separated


@dataclass(frozen=True)
class Layout:
    """Where each correction sits in the parameter vector, for one rig."""

    rig: RigConfig
    chain: Chain
    parameters: tuple[ParameterInfo, ...]
    index: Mapping[str, int]

    @classmethod
    def from_rig(cls, rig: RigConfig) -> Layout:
        entries: list[ParameterInfo] = []

        def add(prefix: str, kind: str, preference: int) -> None:
            for axis in _AXES:
                entries.append(ParameterInfo(f"{prefix}.{axis}", kind, preference))

        # Preference order: the base and the tool first (every rig has them, they are
        # what an integrator measures), then the feed point, sensor zeros and scales,
        # joint-axis rotations, and link offsets last (most often redundant).
        add("base.rotvec_deg", "deg", 0)
        add("base.offset_mm", "mm", 0)
        add("tool.rotvec_deg", "deg", 1)
        add("feed_point.offset_mm", "mm", 2)
        for variable in VARIABLES:
            sensor = SENSOR_FOR_VARIABLE[variable]
            unit = "deg" if variable == "angle" else "mm"
            entries.append(ParameterInfo(f"sensor.{sensor}.zero_{unit}", unit, 3))
        for variable in VARIABLES:
            entries.append(
                ParameterInfo(f"sensor.{SENSOR_FOR_VARIABLE[variable]}.scale", "scale", 4)
            )
        for link in rig.links:
            if link.revolute is not None:
                add(f"link.{link.name}.axis_tilt_deg", "deg", 5)
        for link in rig.links:
            add(f"link.{link.name}.rotvec_deg", "deg", 6)
        for link in rig.links:
            add(f"link.{link.name}.offset_mm", "mm", 7)
        params = tuple(entries)
        return cls(rig, Chain.from_config(rig), params, {p.name: i for i, p in enumerate(params)})

    @property
    def size(self) -> int:
        return len(self.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def vec(self, values: FloatArray, prefix: str) -> FloatArray:
        i = self.index[f"{prefix}.x"]
        return values[i : i + 3]

    def steps(self) -> FloatArray:
        return np.array([_STEP[p.kind] for p in self.parameters])

    def prior_sigma(self) -> FloatArray:
        return np.array([PRIOR_SIGMA[p.kind] for p in self.parameters])


def _rotvec_matrices(rotvec_deg: FloatArray) -> FloatArray:
    """Rotation matrices (B, 3, 3) of rotation vectors (B, 3), degrees: Rodrigues (scipy's
    Rotation costs ten times as much, thousands of calls a fit)."""
    v = np.radians(np.asarray(rotvec_deg, dtype=np.float64))
    angle = np.sqrt(np.sum(v * v, axis=-1))
    kx = np.zeros((*v.shape[:-1], 3, 3))  # [v]×
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    kx[..., 1, 0], kx[..., 2, 0], kx[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0, np.sin(safe) / safe)[..., None, None]
    b = np.where(small, 0.5, (1 - np.cos(safe)) / safe**2)[..., None, None]
    return np.asarray(np.eye(3) + a * kx + b * (kx @ kx), dtype=np.float64)


def forward_batch(
    layout: Layout, values: FloatArray, sensors: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """`forward` for B parameter vectors at once (B, P): positions (B, N, 3) and tool
    rotations (B, N, 3, 3). One call for a whole Jacobian's central differences."""
    v = np.atleast_2d(np.asarray(values, dtype=np.float64))
    s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))

    def vec(prefix: str) -> FloatArray:
        i = layout.index[f"{prefix}.x"]
        return v[:, i : i + 3]

    corrected = []
    for k, variable in enumerate(VARIABLES):
        sensor = SENSOR_FOR_VARIABLE[variable]
        unit = "deg" if variable == "angle" else "mm"
        scale = v[:, layout.index[f"sensor.{sensor}.scale"], None]
        zero = v[:, layout.index[f"sensor.{sensor}.zero_{unit}"], None]
        corrected.append((1.0 + scale) * s[None, :, k] + zero)  # (B, N)
    rotation = _rotvec_matrices(vec("base.rotvec_deg"))[:, None]  # (B, 1 or N, 3, 3)
    position = np.broadcast_to(vec("base.offset_mm")[:, None], (len(v), len(s), 3)).copy()
    for link in layout.rig.links:
        rotation = rotation @ _rotvec_matrices(vec(f"link.{link.name}.rotvec_deg"))[:, None]
        offset = np.asarray(link.offset_mm) + vec(f"link.{link.name}.offset_mm")
        step = np.broadcast_to(offset[:, None], (len(v), len(s), 3)).copy()
        if link.prismatic is not None:
            step[..., _AXIS_INDEX[link.prismatic_axis]] += corrected[
                VARIABLES.index(link.prismatic)
            ]
        position += (rotation @ step[..., None])[..., 0]
        if link.revolute is not None:
            tilt = _rotvec_matrices(vec(f"link.{link.name}.axis_tilt_deg"))[:, None]
            turn = axis_rotation(
                link.revolute_axis,
                layout.rig.angle_sign * corrected[VARIABLES.index(link.revolute)],
            )
            rotation = rotation @ tilt @ turn
    feed = np.asarray(layout.rig.feed_point_mm) + vec("feed_point.offset_mm")
    position += (rotation @ feed[:, None, :, None])[..., 0]
    tool = layout.chain.tool_mount @ _rotvec_matrices(vec("tool.rotvec_deg"))
    rotation = np.broadcast_to(rotation @ tool[:, None], (len(v), len(s), 3, 3))
    return position, np.asarray(rotation, dtype=np.float64)


def forward(
    layout: Layout, values: FloatArray, sensors: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Feed positions (N, 3) and tool rotations (N, 3, 3) for parameter values (natural units)."""
    position, rotation = forward_batch(layout, np.asarray(values)[None], sensors)
    return position[0], rotation[0]


def orientation_residual_deg(model: FloatArray, taught: FloatArray) -> FloatArray:
    """Rotation vectors (…, 3), degrees, of R_model · R_taughtᵀ (world frame), for
    rotations (…, 3, 3) that broadcast."""
    rel = model @ np.swapaxes(taught, -1, -2)
    rotvec = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec()
    return np.asarray(np.degrees(rotvec).reshape(*rel.shape[:-1]), dtype=np.float64)


def _pose_residuals(
    layout: Layout,
    values: FloatArray,
    sensors: FloatArray,
    *,
    positions: FloatArray,
    rotations: FloatArray,
    mm_per_deg: float,
) -> FloatArray:
    """Residuals (B, 6N) of B parameter vectors (B, P): positions (3N, pose-major), then
    weighted orientations (3N)."""
    p, r = forward_batch(layout, values, sensors)
    d = mm_per_deg * orientation_residual_deg(r, rotations)
    return np.concatenate([(p - positions).reshape(len(p), -1), d.reshape(len(p), -1)], axis=1)


def _normalise_columns(jac: FloatArray) -> tuple[FloatArray, FloatArray]:
    norms = np.linalg.norm(jac, axis=0)
    safe = np.where(norms > 0, norms, 1.0)
    return jac / safe, norms


def _select_identifiable(
    jac: FloatArray, layout: Layout
) -> tuple[list[int], list[dict[str, object]]]:
    """Ordered Gram-Schmidt: keep a column unless it is a combination of kept ones."""
    normed, norms = _normalise_columns(jac)
    order = sorted(range(layout.size), key=lambda i: (layout.parameters[i].preference, i))
    kept: list[int] = []
    basis: list[FloatArray] = []
    fixed: list[dict[str, object]] = []
    for i in order:
        name = layout.parameters[i].name
        if norms[i] == 0.0:
            fixed.append({"name": name, "reason": "no effect on any taught pose"})
            continue
        col = normed[:, i].copy()
        for b in basis:
            col -= (b @ col) * b
        for b in basis:  # twice is enough (Kahan–Parlett)
            col -= (b @ col) * b
        rest = float(np.linalg.norm(col))
        if rest < DEPENDENT_TOL:
            # Name the kept parameters it is made of, largest share first.
            coef, *_ = np.linalg.lstsq(normed[:, kept], normed[:, i], rcond=None)
            top = np.argsort(-np.abs(coef))[:4]
            partners = [layout.parameters[kept[t]].name for t in top if abs(coef[t]) > 1e-3]
            fixed.append(
                {
                    "name": name,
                    "reason": "the data cannot separate it from " + ", ".join(partners),
                }
            )
            continue
        kept.append(i)
        basis.append(col / rest)
    kept.sort()
    return kept, fixed


def _weak_parameters(
    jac: FloatArray, kept: list[int], layout: Layout
) -> tuple[list[int], list[dict[str, object]]]:
    normed, _ = _normalise_columns(jac[:, kept])
    _, sv, vt = np.linalg.svd(normed, full_matrices=False)
    weak: dict[int, dict[str, object]] = {}
    for k in np.flatnonzero(sv < WEAK_RATIO * sv[0]):
        loading = np.abs(vt[k])
        members = [kept[j] for j in np.flatnonzero(loading > WEAK_LOADING)]
        names = [layout.parameters[m].name for m in members]
        for m in members:
            weak.setdefault(
                m,
                {
                    "name": layout.parameters[m].name,
                    "reason": (
                        f"weakly determined direction (singular value {sv[k] / sv[0]:.1e} of the "
                        f"largest) shared by {', '.join(names)}; prior toward zero correction"
                    ),
                },
            )
    return sorted(weak), [weak[m] for m in sorted(weak)]


@dataclass(frozen=True)
class KinematicModel:
    """An identified rig: the corrected link table, as parameter values with their report."""

    layout: Layout
    values: FloatArray  # (P,) natural units, in layout order
    report: Mapping[str, object] = field(default_factory=dict)
    # The fit's parameter covariance (K, K) over report["free_parameters"], in natural
    # units: what the taught poses left uncertain (`position_std_mm`). None: not known
    # (a model written before models carried their covariance).
    covariance: FloatArray | None = None

    def frames(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Positions (N, 3) and tool rotations (N, 3, 3) of the identified rig."""
        return forward(self.layout, self.values, _as_sensors(sensors))

    def predict(self, sensors: FloatArray) -> FloatArray:
        """Poses (N, 6): x, y, z mm and canonical Z-Y-Z degrees, as `Chain.poses`."""
        position, rotation = self.frames(sensors)
        euler = zyz_deg_from_matrix(rotation, self.layout.chain.chart_reference_deg)
        return np.concatenate([position, euler], axis=-1)

    def parameter(self, name: str) -> float:
        return float(self.values[self.layout.index[name]])

    def free_parameters(self) -> tuple[int, ...]:
        """Layout indices of the fitted parameters (the covariance's order)."""
        names = self.report.get("free_parameters", ())
        assert isinstance(names, list | tuple)
        return tuple(self.layout.index[str(n)] for n in names)

    def to_parameters(self) -> dict[str, object]:
        out: dict[str, object] = {
            "method": METHOD,
            "parameters": {
                n: float(v) for n, v in zip(self.layout.names, self.values, strict=True)
            },
            "report": dict(self.report),
        }
        if self.covariance is not None:
            out["covariance"] = self.covariance.tolist()
        return out

    @classmethod
    def from_parameters(cls, data: Mapping[str, object], rig: RigConfig) -> KinematicModel:
        layout = Layout.from_rig(rig)
        params = data.get("parameters")
        if not isinstance(params, Mapping):
            raise InputError("kinematic model: 'parameters' must be a mapping of names to values")
        unknown = sorted(set(params) - set(layout.names))
        if unknown:
            raise InputError(f"kinematic model: unknown parameter(s) {', '.join(unknown)}")
        values = np.zeros(layout.size)
        for name, value in params.items():
            # bool is an int to Python; null, text and 1e400 are no parameter values.
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise InputError(f"kinematic model: parameter {name} is not a number")
            number = float(value)
            # Offsets in mm, rotations in degrees, scale errors as fractions: a parameter
            # beyond ±1e4 is a damaged model (and would overflow the chain's arithmetic).
            if not abs(number) <= MAX_ABS_PARAMETER:
                raise InputError(f"kinematic model: parameter {name} is out of bounds")
            values[layout.index[name]] = number
        stored = data.get("report", {})
        report: dict[str, object] = dict(stored) if isinstance(stored, Mapping) else {}
        free = report.get("free_parameters", [])
        if not isinstance(free, list) or not all(n in layout.index for n in free):
            raise InputError("kinematic model: 'free_parameters' must name parameters")
        covariance = None
        if data.get("covariance") is not None:
            covariance = checked_covariance(data["covariance"], len(free), MAX_ABS_PARAMETER**2)
        return cls(layout, values, report, covariance)


def _as_sensors(sensors: FloatArray) -> FloatArray:
    s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
    if s.ndim != 2 or s.shape[1] != 3:
        raise InputError(f"sensors must be (N, 3) height, translation, angle; got {s.shape}")
    return s


def identify(
    teaching: TeachingSet,
    rig: RigConfig,
    *,
    mm_per_deg: float,
    loss: Loss = "linear",
    prior_weight_mm: float = 1.0,
    initial: FloatArray | None = None,
) -> KinematicModel:
    """Fit the corrections to a teaching set (any taught poses) by nonlinear least squares.

    `mm_per_deg`: how many mm of position residual 1° of orientation residual weighs.
    `prior_weight_mm`: the weight of the Tikhonov prior on weakly determined
    parameters, as the residual (mm) a correction of one prior sigma costs.
    `initial`: start values (natural units, layout order), e.g. for a warm start.
    """
    layout = Layout.from_rig(rig)
    sensors = _as_sensors(teaching.sensors)
    if len(sensors) < 2:
        raise InputError("kinematic identification needs at least 2 taught poses")
    positions = teaching.poses[:, :3]
    rotations = matrix_from_zyz_deg(teaching.poses[:, 3:])
    steps = layout.steps()
    x_start = np.zeros(layout.size) if initial is None else np.asarray(initial, dtype=np.float64)

    def full_residual(values: FloatArray) -> FloatArray:  # (B, P) -> (B, 6N)
        return _pose_residuals(
            layout, values, sensors, positions=positions, rotations=rotations, mm_per_deg=mm_per_deg
        )

    n = len(sensors)
    jac0 = central_differences(full_residual, x_start, steps, n)
    kept, fixed = _select_identifiable(jac0, layout)
    weak, regularised = _weak_parameters(jac0, kept, layout)
    weak_pos = np.array([kept.index(w) for w in weak], dtype=np.intp)
    sigma = layout.prior_sigma()[kept]
    kept_arr = np.array(kept, dtype=np.intp)
    base = x_start.copy()
    base[[i for i in range(layout.size) if i not in kept]] = 0.0

    def expand(x: FloatArray) -> FloatArray:  # (B, K) -> (B, P)
        values = np.repeat(base[None], len(x), axis=0)
        values[:, kept_arr] = x
        return values

    def residuals(x: FloatArray) -> FloatArray:  # (B, K) -> (B, 6N + weak)
        data = full_residual(expand(x))
        prior = prior_weight_mm * x[:, weak_pos] / sigma[weak_pos]
        return np.concatenate([data, prior], axis=1)

    def residual(x: FloatArray) -> FloatArray:
        return np.asarray(residuals(np.asarray(x)[None])[0])

    def jacobian(x: FloatArray) -> FloatArray:
        return central_differences(residuals, x, steps[kept_arr], n)

    result = least_squares(
        residual,
        base[kept_arr],
        jac=jacobian,
        loss=loss,
        x_scale="jac",
        method="trf",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    values = expand(np.asarray(result.x, dtype=np.float64)[None])[0]

    # The report, from the Jacobian at the solution.
    jac = central_differences(residuals, np.asarray(result.x), steps[kept_arr], n)
    n_data = 6 * len(sensors)
    data_jac = jac[:n_data]
    normed, _ = _normalise_columns(data_jac)
    sv = np.linalg.svd(normed, compute_uv=False)
    # None (JSON null): singular, the condition number is unbounded.
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else None
    res = full_residual(values[None])[0]
    pos_res = res[: 3 * len(sensors)].reshape(-1, 3)
    rot_res = res[3 * len(sensors) :].reshape(-1, 3) / mm_per_deg
    cov: FloatArray | None = None
    try:
        cov = covariance_of_fit(jac, res, len(kept))
        std_kept = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    except np.linalg.LinAlgError:  # pragma: no cover - pinv converges for finite input
        std_kept = np.full(len(kept), np.nan)
    std: dict[str, float | None] = dict.fromkeys(layout.names)
    for j, i in enumerate(kept):
        std[layout.parameters[i].name] = float(std_kept[j])
    report: dict[str, object] = {
        "poses": len(sensors),
        "free_parameters": [layout.parameters[i].name for i in kept],
        "fixed": fixed,
        "regularised": regularised,
        "residual_rms_mm": float(np.sqrt(np.mean(np.sum(pos_res**2, axis=1)))),
        "residual_rms_deg": float(np.sqrt(np.mean(np.sum(rot_res**2, axis=1)))),
        "condition_number": condition,
        "std": std,
        "mm_per_deg": mm_per_deg,
        "loss": loss,
        "evaluations": int(result.nfev),
        "converged": bool(result.status > 0),
    }
    return KinematicModel(layout, values, report, cov)
