"""Kinematic identification: the rig's real parameters from taught poses (issue 5).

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

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from compensation.errors import InputError
from compensation.kinematics import VARIABLES, Chain
from compensation.rotations import axis_rotation, matrix_from_zyz_deg, zyz_deg_from_matrix
from compensation.teaching import TeachingSet
from config.base import JOINT_VARIABLES, SENSOR_NAMES
from config.schema import IDENTIFICATION_MM_PER_DEG, RigConfig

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


def _rotvec_matrix(rotvec_deg: FloatArray) -> FloatArray:
    # Rodrigues: scipy's Rotation costs ten times as much, thousands of calls a fit.
    v = np.radians(np.asarray(rotvec_deg, dtype=np.float64))
    angle = float(np.sqrt(v @ v))
    kx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])  # [v]×
    a, b = (1.0, 0.5) if angle < 1e-6 else (np.sin(angle) / angle, (1 - np.cos(angle)) / angle**2)
    return np.asarray(np.eye(3) + a * kx + b * (kx @ kx), dtype=np.float64)


def forward(
    layout: Layout, values: FloatArray, sensors: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Feed positions (N, 3) and tool rotations (N, 3, 3) for parameter values (natural units)."""
    s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
    n = len(s)
    corrected = []
    for k, variable in enumerate(VARIABLES):
        sensor = SENSOR_FOR_VARIABLE[variable]
        unit = "deg" if variable == "angle" else "mm"
        scale = values[layout.index[f"sensor.{sensor}.scale"]]
        zero = values[layout.index[f"sensor.{sensor}.zero_{unit}"]]
        corrected.append((1.0 + scale) * s[:, k] + zero)
    rotation = np.broadcast_to(_rotvec_matrix(layout.vec(values, "base.rotvec_deg")), (n, 3, 3))
    position = np.broadcast_to(layout.vec(values, "base.offset_mm"), (n, 3)).copy()
    for link in layout.rig.links:
        rotation = rotation @ _rotvec_matrix(layout.vec(values, f"link.{link.name}.rotvec_deg"))
        step = np.broadcast_to(
            np.asarray(link.offset_mm) + layout.vec(values, f"link.{link.name}.offset_mm"), (n, 3)
        ).copy()
        if link.prismatic is not None:
            step[:, _AXIS_INDEX[link.prismatic_axis]] += corrected[VARIABLES.index(link.prismatic)]
        position += np.einsum("nij,nj->ni", rotation, step)
        if link.revolute is not None:
            tilt = _rotvec_matrix(layout.vec(values, f"link.{link.name}.axis_tilt_deg"))
            turn = axis_rotation(
                link.revolute_axis,
                layout.rig.angle_sign * corrected[VARIABLES.index(link.revolute)],
            )
            rotation = rotation @ tilt @ turn
    feed = np.asarray(layout.rig.feed_point_mm) + layout.vec(values, "feed_point.offset_mm")
    position += np.einsum("nij,j->ni", rotation, feed)
    tool = layout.chain.tool_mount @ _rotvec_matrix(layout.vec(values, "tool.rotvec_deg"))
    return position, np.asarray(rotation @ tool, dtype=np.float64)


def orientation_residual_deg(model: FloatArray, taught: FloatArray) -> FloatArray:
    """Rotation vectors (N, 3), degrees, of R_model · R_taughtᵀ (world frame)."""
    rel = model @ np.swapaxes(taught, -1, -2)
    return np.asarray(np.degrees(Rotation.from_matrix(rel).as_rotvec()), dtype=np.float64)


def _pose_residuals(
    layout: Layout,
    values: FloatArray,
    sensors: FloatArray,
    *,
    positions: FloatArray,
    rotations: FloatArray,
    mm_per_deg: float,
) -> FloatArray:
    p, r = forward(layout, values, sensors)
    return np.concatenate(
        [(p - positions).ravel(), mm_per_deg * orientation_residual_deg(r, rotations).ravel()]
    )


def _jacobian(
    f: Callable[[FloatArray], FloatArray], x: FloatArray, steps: FloatArray
) -> FloatArray:
    """Central differences: exact to round-off for these smooth, nearly linear models."""
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = steps[i]
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2.0 * steps[i]))
    return np.stack(cols, axis=1)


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

    def to_parameters(self) -> dict[str, object]:
        return {
            "method": METHOD,
            "parameters": {
                n: float(v) for n, v in zip(self.layout.names, self.values, strict=True)
            },
            "report": dict(self.report),
        }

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
        report = data.get("report", {})
        return cls(layout, values, dict(report) if isinstance(report, Mapping) else {})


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

    def full_residual(values: FloatArray) -> FloatArray:
        return _pose_residuals(
            layout, values, sensors, positions=positions, rotations=rotations, mm_per_deg=mm_per_deg
        )

    jac0 = _jacobian(full_residual, x_start, steps)
    kept, fixed = _select_identifiable(jac0, layout)
    weak, regularised = _weak_parameters(jac0, kept, layout)
    weak_pos = np.array([kept.index(w) for w in weak], dtype=np.intp)
    sigma = layout.prior_sigma()[kept]
    kept_arr = np.array(kept, dtype=np.intp)
    base = x_start.copy()
    base[[i for i in range(layout.size) if i not in kept]] = 0.0

    def expand(x: FloatArray) -> FloatArray:
        values = base.copy()
        values[kept_arr] = x
        return values

    def residual(x: FloatArray) -> FloatArray:
        data = full_residual(expand(x))
        prior = prior_weight_mm * x[weak_pos] / sigma[weak_pos]
        return np.concatenate([data, prior])

    def jacobian(x: FloatArray) -> FloatArray:
        return _jacobian(residual, x, steps[kept_arr])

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
    values = expand(np.asarray(result.x, dtype=np.float64))

    # The report, from the Jacobian at the solution.
    jac = _jacobian(residual, np.asarray(result.x), steps[kept_arr])
    n_data = 6 * len(sensors)
    data_jac = jac[:n_data]
    normed, _ = _normalise_columns(data_jac)
    sv = np.linalg.svd(normed, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    res = full_residual(values)
    pos_res = res[: 3 * len(sensors)].reshape(-1, 3)
    rot_res = res[3 * len(sensors) :].reshape(-1, 3) / mm_per_deg
    dof = max(n_data - len(kept), 1)
    s2 = float(np.sum(res**2) / dof)
    info = jac.T @ jac
    try:
        cov = s2 * np.linalg.pinv(info)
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
    return KinematicModel(layout, values, report)


def rig_from_chain(chain: Chain) -> RigConfig:
    """A rig configuration equivalent to a compiled chain (links named link1, link2 ...)."""
    links = []
    for k, link in enumerate(chain.links, start=1):
        entry: dict[str, object] = {"name": f"link{k}", "offset_mm": tuple(link.offset_mm)}
        if link.prismatic is not None:
            entry["prismatic"] = VARIABLES[link.prismatic]
            entry["prismatic_axis"] = _AXES[link.prismatic_axis]
        if link.revolute is not None:
            entry["revolute"] = VARIABLES[link.revolute]
            entry["revolute_axis"] = link.revolute_axis
        links.append(entry)
    # tool_mount = Ry(180°) · Rz(c0): Rz(c0) = Ry(180°)ᵀ · tool_mount.
    rz = axis_rotation("y", np.array(180.0)).T @ chain.tool_mount
    c0 = float(np.degrees(np.arctan2(rz[1, 0], rz[0, 0])))
    return RigConfig.model_validate(
        {
            "links": links,
            "feed_point_mm": tuple(chain.feed_point_mm),
            "angle_sign": int(chain.angle_sign),
            "gripper_c0_deg": c0,
        }
    )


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

    def per_pose(values: FloatArray) -> FloatArray:
        p, r = forward(layout, values, s)
        d = orientation_residual_deg(r, rotation) * mm_per_deg
        return np.concatenate([p - position, d], axis=1).ravel()

    jac = _jacobian(per_pose, np.zeros(layout.size), layout.steps())
    kept, _ = _select_identifiable(jac, layout)
    return jac[:, kept], [layout.parameters[i].name for i in kept]
