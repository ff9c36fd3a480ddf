"""`kinematic+local`: few taught poses in one region.

With 16 poses on the four lines of one sector, a Gaussian process has little to learn
from, and the identification, poorly conditioned there, leaves a smooth, low-order
error. This method adds to the identified kinematics a low-order model of what it
leaves, over the region's local coordinates x = (s − centre) / half-span ∈ [−1, 1]³
of (H, L, θ):

    position  p = p_kin(s) + Φ(x) · β_p                    (mm)
    rotation  R = exp(Φ(x) · β_r) · R_kin(s)                 (β_r: rotation vectors, °)

Φ is one of `ORDERS` (constant … bilinear plus L², the gripper's sag), and β is a
ridge fit, shrunk toward zero, i.e. toward the identification's own prediction:
minimise |y − Φβ|² + λ·n·|β|² per output. The order and λ of each group (position,
orientation) are chosen by cross-validation over whole lines: each fold leaves out
the poses of one boundary line (poses sharing H and θ), refits the identification on
the rest (warm-started) and predicts the line it did not see. λ = ∞ is the
identification alone: the same folds say whether the local model helps at all, and
`auto` compares it so (`compensation.auto.local_verdict`).

Validity: the model answers inside its region only, the box its taught poses span
widened by `REGION_MARGIN` steps of the support scale (a low-order model extrapolates
badly), within the support distance like the other fitted methods, and where its
predictive std of the position is within `max_std_mm`: the identification's std
(`compensation.uncertainty`, from the covariance of the identification before it was
shrunk, which a shrinkage toward the nominal rig only narrows: an upper bound), at its
full variance (the low-order correction learns from the same residual and states no
std of its own). Outside, `LocalPredictor` refuses with 0x84.

Pure: numpy in, numpy out.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from compensation.crossval import kinematic_residuals
from compensation.errors import InputError, Reason
from compensation.grid import out_of_range
from compensation.identification import (
    KinematicModel,
    forward,
    forward_batch,
    orientation_residual_deg,
)
from compensation.kinematics import Chain
from compensation.linearisation import central_differences
from compensation.methods import (
    FitCache,
    FittedPrediction,
    RigScales,
    Step,
    fit_identification,
    no_step,
)
from compensation.residual import HYPER_MAX_POINTS
from compensation.rotations import zyz_deg_from_matrix
from compensation.teaching import TeachingSet
from compensation.uncertainty import StdLattice
from compensation.validity import (
    Bounds,
    MethodPrediction,
    support_distance,
    validity_reasons,
    why_invalid,
)
from config.schema import RigConfig, SensorsConfig, WorkingRangeConfig

FloatArray = NDArray[np.float64]

METHOD: Literal["kinematic+local"] = "kinematic+local"
# How many times its fit calls its `step`: the identification, the local model.
LOCAL_STEPS = 2
# Terms of each order, over local coordinates h, l, t ∈ [−1, 1].
ORDERS: dict[str, tuple[str, ...]] = {
    "constant": ("1",),
    "linear": ("1", "h", "l", "t"),
    "linear+ll": ("1", "h", "l", "t", "ll"),
    "bilinear": ("1", "h", "l", "t", "hl", "ht", "lt"),
    "bilinear+ll": ("1", "h", "l", "t", "hl", "ht", "lt", "ll"),
}
# The orders cross-validation chooses from (all of ORDERS load): the higher ones, chosen
# by four folds, fitted the noise more often than the error on the simulated sector.
CANDIDATE_ORDERS = ("constant", "linear")
# Ridge weights tried (relative to the mean of the squared features); inf: none.
RIDGES = (0.0, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0, float("inf"))
# Scales α of the identification's prior sigmas tried for the shrinkage toward the
# nominal rig (`_shrunk`); inf: none, the identification as it is.
# One scale, not a search: with four lines, leave-one-line-out extrapolates to a
# corner and picks the shrinkage by its noise (on the simulated sector, a search over
# 0.1…5 was worse than 0.3 on the median draw, and far worse on the worst one).
SHRINKAGES = (0.3, float("inf"))
# The region answered: the taught box widened by this many support steps per side.
REGION_MARGIN = 0.25
# `auto` considers this method when the taught poses span at most this many support
# steps in height and in angle (two sectors of the default grid): beyond, a low-order
# polynomial cannot describe the error, and the identification and GP are for that.
REGION_MAX_STEPS = 2.0
# Poses within these fractions of a support step in H and θ are on one line (a fold).
LINE_TOLERANCE = 0.05
# More lines than this are grouped into this many folds (the cost is one fit a fold).
MAX_FOLDS = 8
# A region's half-span is at least this fraction of a support step (all poses at one θ).
MIN_HALF_SPAN = 0.05


def features(local: FloatArray, terms: tuple[str, ...]) -> FloatArray:
    """Φ (N, len(terms)) at local coordinates (N, 3)."""
    h, tr, t = local[:, 0], local[:, 1], local[:, 2]
    by_name = {"1": np.ones_like(h), "h": h, "l": tr, "t": t}
    by_name |= {"hl": h * tr, "ht": h * t, "lt": tr * t, "ll": tr * tr - 1.0 / 3.0}
    return np.stack([by_name[name] for name in terms], axis=1)


def _ridge(phi: FloatArray, y: FloatArray, ridge: float) -> FloatArray:
    """β (p, 3) minimising |y − Φβ|² + ridge·n·|β|²; zero for an infinite ridge."""
    if not np.isfinite(ridge):
        return np.zeros((phi.shape[1], y.shape[1]))
    n, p = phi.shape
    gram = phi.T @ phi + ridge * n * np.eye(p)
    # lstsq rather than solve: at ridge 0 an order can exceed what the lines determine.
    beta, *_ = np.linalg.lstsq(gram, phi.T @ y, rcond=1e-10)
    return np.asarray(beta, dtype=np.float64)


@dataclass(frozen=True)
class LocalGroup:
    """The chosen low-order model of one group (position mm or rotation vector °)."""

    order: str
    ridge: float  # inf: no correction (the identification alone)
    coefficients: FloatArray  # (len(terms), 3)
    cv_rms: float  # cross-validated RMS of the chosen model
    cv_rms_kinematic: float  # the same folds, identification alone

    @property
    def terms(self) -> tuple[str, ...]:
        return ORDERS[self.order]

    def to_parameters(self) -> dict[str, object]:
        return {
            "order": self.order,
            "ridge": None if not np.isfinite(self.ridge) else self.ridge,
            "coefficients": self.coefficients.tolist(),
            "cv_rms": self.cv_rms,
            "cv_rms_kinematic": self.cv_rms_kinematic,
        }

    @classmethod
    def from_parameters(cls, data: object, where: str) -> LocalGroup:
        if not isinstance(data, Mapping) or data.get("order") not in ORDERS:
            raise InputError(f"{where}: 'order' must be one of {', '.join(ORDERS)}")
        order = str(data["order"])
        coef = np.asarray(data.get("coefficients"), dtype=np.float64)
        if coef.shape != (len(ORDERS[order]), 3) or not np.all(np.abs(coef) <= 1e3):
            raise InputError(f"{where}: 'coefficients' must be {len(ORDERS[order])} × 3 numbers")
        ridge = data.get("ridge")
        cv, cvk = data.get("cv_rms", 0.0), data.get("cv_rms_kinematic", 0.0)
        if not all(isinstance(v, int | float) for v in (cv, cvk)):
            raise InputError(f"{where}: cross-validated errors must be numbers")
        return cls(
            order,
            float("inf") if ridge is None else float(ridge),
            coef,
            float(cv),
            float(cvk),
        )


def line_groups(sensors: FloatArray, scale: FloatArray) -> NDArray[np.intp]:
    """Fold number (N,) of each pose: poses within LINE_TOLERANCE steps in H and θ share
    a line; lines beyond MAX_FOLDS are dealt round-robin into MAX_FOLDS folds."""
    key = sensors[:, [0, 2]] / scale[[0, 2]]
    line = np.full(len(sensors), -1, dtype=np.intp)
    count = 0
    for i in range(len(sensors)):
        if line[i] >= 0:
            continue
        near = (line < 0) & np.all(np.abs(key - key[i]) <= LINE_TOLERANCE, axis=1)
        line[near] = count
        count += 1
    return np.asarray(line % MAX_FOLDS, dtype=np.intp)


@dataclass(frozen=True)
class LocalModel:
    """Identified kinematics plus a low-order correction over one region."""

    kinematic: KinematicModel
    centre: FloatArray  # (3,) H mm, L mm, θ °: the taught box's centre
    half_span: FloatArray  # (3,) its half-widths (local coordinate ±1)
    region_low: FloatArray  # (3,) the region answered (taught box plus margin)
    region_high: FloatArray  # (3,)
    position: LocalGroup
    orientation: LocalGroup
    support: FloatArray  # (N, 3) taught sensor positions
    support_scale: FloatArray  # (3,)
    choice: Mapping[str, object] = field(default_factory=dict)

    method: Literal["kinematic+local"] = METHOD

    def outside(self, sensors: FloatArray) -> NDArray[np.bool_]:
        """Queries (N,) outside the region the model was taught on."""
        s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        inside = np.all((s >= self.region_low) & (s <= self.region_high), axis=1)
        return np.asarray(~inside)

    def predict(self, sensors: FloatArray) -> MethodPrediction:
        s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        position, rotation = self.kinematic.frames(s)
        x = (s - self.centre) / self.half_span
        position = position + features(x, self.position.terms) @ self.position.coefficients
        dr = features(x, self.orientation.terms) @ self.orientation.coefficients
        rotation = Rotation.from_rotvec(np.radians(dr)).as_matrix() @ rotation
        euler = zyz_deg_from_matrix(rotation, self.kinematic.layout.chain.chart_reference_deg)
        return MethodPrediction(
            np.concatenate([position, euler], axis=-1),
            None,
            support_distance(self.support, s, self.support_scale),
        )

    def to_parameters(self) -> dict[str, object]:
        return {
            "method": self.method,
            "kinematic": self.kinematic.to_parameters(),
            "centre": self.centre.tolist(),
            "half_span": self.half_span.tolist(),
            "region_low": self.region_low.tolist(),
            "region_high": self.region_high.tolist(),
            "position": self.position.to_parameters(),
            "orientation": self.orientation.to_parameters(),
            "support": self.support.tolist(),
            "support_scale": self.support_scale.tolist(),
            "choice": dict(self.choice),
        }

    @classmethod
    def from_parameters(
        cls, data: Mapping[str, object], rig: RigConfig, support_scale: FloatArray
    ) -> LocalModel:
        """The model of `to_parameters`; its support distance in today's `support_scale`
        (as `KinematicGPModel.from_parameters`), its region as it was fitted."""
        if data.get("method") != METHOD:
            raise InputError(f"not a {METHOD} model: method {data.get('method')!r}")
        kin = data.get("kinematic")
        if not isinstance(kin, Mapping):
            raise InputError(f"{METHOD}: 'kinematic' must be a mapping")
        boxes = {}
        for key in ("centre", "half_span", "region_low", "region_high"):
            v = np.asarray(data.get(key), dtype=np.float64).reshape(-1)
            if v.shape != (3,) or not np.all(np.abs(v) <= 1e6):  # NaN fails this too
                raise InputError(f"{METHOD}: '{key}' must be three finite numbers")
            boxes[key] = v
        if np.any(boxes["half_span"] <= 0) or np.any(boxes["region_low"] > boxes["region_high"]):
            raise InputError(f"{METHOD}: the region is empty")
        support = np.asarray(data.get("support"), dtype=np.float64).reshape(-1, 3)
        if not len(support) or not np.all(np.abs(support) <= 1e6):
            raise InputError(f"{METHOD}: 'support' must be taught poses of finite numbers")
        choice = data.get("choice", {})
        return cls(
            KinematicModel.from_parameters(kin, rig),
            boxes["centre"],
            boxes["half_span"],
            boxes["region_low"],
            boxes["region_high"],
            LocalGroup.from_parameters(data.get("position"), f"{METHOD}: position"),
            LocalGroup.from_parameters(data.get("orientation"), f"{METHOD}: orientation"),
            support,
            np.asarray(support_scale, dtype=np.float64),
            dict(choice) if isinstance(choice, Mapping) else {},
        )


def _jacobian(kin: KinematicModel, sensors: FloatArray, mm_per_deg: float) -> FloatArray:
    """d(position mm, mm_per_deg · rotation vector °)/d(values) at `kin`, (N, 6, P)."""
    layout, x0 = kin.layout, kin.values
    _, r0 = forward(layout, x0, sensors)

    def per_pose(values: FloatArray) -> FloatArray:  # (B, P) -> (B, 6N), pose-major
        p, r = forward_batch(layout, values, sensors)
        # R(x) · R(x0)ᵀ as a rotation vector: the residual convention of `identify`.
        d = mm_per_deg * orientation_residual_deg(r, r0)
        return np.concatenate([p, d], axis=2).reshape(len(values), -1)

    jac = central_differences(per_pose, x0, layout.steps(), len(sensors))
    return jac.reshape(len(sensors), 6, layout.size)


def _shrunk(
    jac: FloatArray, y: FloatArray, x0: FloatArray, prior: FloatArray, alpha: float
) -> FloatArray:
    """The step d from x0 of the MAP identification, linearised at x0: minimise
    |y − J d|² + |(x0 + d) / (α · prior)|² (the prior centred at the nominal rig, one
    prior sigma costing 1 mm of residual); α = ∞: least squares (the identification)."""
    a = jac.reshape(-1, jac.shape[-1])
    gram, rhs = a.T @ a, a.T @ y.reshape(-1)
    if np.isfinite(alpha):
        precision = 1.0 / (alpha * prior) ** 2
        gram = gram + np.diag(precision)
        rhs = rhs - precision * x0
    d, *_ = np.linalg.lstsq(gram, rhs, rcond=1e-12)
    return np.asarray(d, dtype=np.float64)


def fit_local(
    teaching: TeachingSet,
    rig: RigConfig,
    *,
    kinematic: KinematicModel,
    scales: RigScales,
) -> LocalModel:
    """The local model from the identification `kinematic` (on all of `teaching`):
    first its parameters shrunk toward the nominal rig (MAP, prior scale `SHRINKAGES`),
    then the low-order correction of what is left; the prior scale, and the order and
    ridge of each group, chosen by leave-one-line-out cross-validation.

    The folds use the model linearised at `kinematic` (the chain is linear to well
    below the teaching noise over a correction of this size): no refit per fold."""
    del rig  # the layout comes with `kinematic`
    s = np.asarray(teaching.sensors, dtype=np.float64)
    n = len(s)
    scale = np.asarray(scales.support, dtype=np.float64)
    w = scales.mm_per_deg
    folds = line_groups(s, scale)
    fold_ids = np.unique(folds)
    if len(fold_ids) < 2:
        raise InputError(f"{METHOD} needs poses on at least two lines to cross-validate")
    low, high = s.min(axis=0), s.max(axis=0)
    centre = 0.5 * (low + high)
    half_span = np.maximum(0.5 * (high - low), MIN_HALF_SPAN * scale)
    x = (s - centre) / half_span
    phis = {order: features(x, ORDERS[order]) for order in CANDIDATE_ORDERS}
    rp, rr = kinematic_residuals(kinematic, teaching)
    y = np.concatenate([rp, w * rr], axis=1)  # (N, 6), the identification's weighting
    jac = _jacobian(kinematic, s, w)
    x0, prior = kinematic.values, kinematic.layout.prior_sigma()
    # Each fold's shrunk step and what it leaves on all poses, per prior scale.
    # inf in both: the identification alone is always a candidate, and the reference.
    alphas = tuple(dict.fromkeys((*SHRINKAGES, float("inf"))))
    ridges = tuple(dict.fromkeys((*RIDGES, float("inf"))))
    left: dict[float, list[FloatArray]] = {}
    for alpha in alphas:
        for fold in fold_ids:
            train = folds != fold
            d = _shrunk(jac[train], y[train], x0, prior, alpha)
            left.setdefault(alpha, []).append(y - jac @ d)
    sq: dict[tuple[float, str, str, float], float] = {}
    for alpha, per_fold in left.items():
        for fold, rest in zip(fold_ids, per_fold, strict=True):
            test, train = folds == fold, folds != fold
            for group, cols in (("position", slice(0, 3)), ("orientation", slice(3, 6))):
                for order, phi in phis.items():
                    for ridge in ridges:
                        beta = _ridge(phi[train], rest[train, cols], ridge)
                        err = float(np.sum((rest[test, cols] - phi[test] @ beta) ** 2))
                        key = (alpha, group, order, ridge)
                        sq[key] = sq.get(key, 0.0) + err
    # The prior scale, by the pose error of both groups with their best corrections.
    best = {
        alpha: {
            g: min((v, o, r) for (a, gg, o, r), v in sq.items() if a == alpha and gg == g)
            for g in ("position", "orientation")
        }
        for alpha in alphas
    }
    alpha = min(alphas, key=lambda a: best[a]["position"][0] + best[a]["orientation"][0])
    ident = float("inf")  # the identification alone: no shrinkage, no correction
    values = x0 + _shrunk(jac, y, x0, prior, alpha)
    report = {**kinematic.report, "shrinkage": None if not np.isfinite(alpha) else alpha}
    # The covariance of the identification before the shrinkage: the shrunk one's is
    # narrower, so its std is an upper bound of the shrunk model's (the validity's).
    shrunk = KinematicModel(kinematic.layout, values, report, kinematic.covariance)
    rp, rr = kinematic_residuals(shrunk, teaching)
    chosen: dict[str, LocalGroup] = {}
    for group, res, unit in (("position", rp, 1.0), ("orientation", rr, w)):
        err, order, ridge = best[alpha][group]
        chosen[group] = LocalGroup(
            order,
            ridge,
            _ridge(phis[order], res, ridge),
            float(np.sqrt(err / n)) / unit,
            float(np.sqrt(sq[ident, group, "constant", ident] / n)) / unit,
        )
    margin = REGION_MARGIN * scale
    return LocalModel(
        shrunk,
        centre,
        half_span,
        low - margin,
        high + margin,
        chosen["position"],
        chosen["orientation"],
        s.copy(),
        scale,
        {
            "folds": len(fold_ids),
            "shrinkage": report["shrinkage"],
            "position": _describe(chosen["position"], "mm"),
            "orientation": _describe(chosen["orientation"], "°"),
        },
    )


def _describe(group: LocalGroup, unit: str) -> str:
    if not np.isfinite(group.ridge):
        return (
            f"no local correction: leave-one-line-out RMS {group.cv_rms_kinematic:.3f} {unit} "
            "with the identification alone is the lowest"
        )
    return (
        f"{group.order}, ridge {group.ridge:g}: leave-one-line-out RMS {group.cv_rms:.3f} "
        f"{unit} against {group.cv_rms_kinematic:.3f} {unit} with the identification alone"
    )


def fit_kinematic_local(
    teaching: TeachingSet,
    chain: Chain,
    rig: RigConfig,
    sensors_cfg: SensorsConfig | None = None,
    working: WorkingRangeConfig | None = None,
    *,
    scales: RigScales,
    restarts: int = 3,
    seed: int = 0,
    gp_max_points: int = HYPER_MAX_POINTS,
    step: Step = no_step,
    cache: FitCache | None = None,
) -> LocalModel:
    """`kinematic+local`: the identification (`methods.fit_identification`), then the
    local model of what it leaves (`fit_local`). It fits no GP: the GP's knobs, and
    `working`, are taken for the common arguments."""
    del working, restarts, seed, gp_max_points
    kin = fit_identification(
        teaching, chain, rig, sensors_cfg, scales=scales, step=step, cache=cache
    )
    step("local model, leave-one-line-out")
    return fit_local(teaching, rig, kinematic=kin, scales=scales)


def region_candidate(
    sensors: FloatArray, scale: FloatArray, max_steps: float = REGION_MAX_STEPS
) -> bool:
    """Whether taught poses span a region small enough for a low-order model: at most
    `max_steps` support steps in height and in angle."""
    s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
    extent = (s.max(axis=0) - s.min(axis=0)) / scale
    return bool(extent[0] <= max_steps and extent[2] <= max_steps)


@dataclass(frozen=True)
class LocalPredictor:
    """A local model with the checks every answer needs: working range, then its region
    (refused 0x84 outside it: a low-order model does not extrapolate), then the
    support distance and the std bound (`compensation.validity.validity_reasons`)."""

    model: LocalModel
    chain: Chain
    working: WorkingRangeConfig
    max_support_distance: float
    max_std_mm: float = np.inf
    # The local model has no orientation std: the bound is carried for the answer's
    # account, and `max_correction_deg` bounds the orientation before any target.
    max_std_deg: float = np.inf

    @property
    def method(self) -> str:
        return self.model.method

    @functools.cached_property
    def identification_std(self) -> StdLattice | None:
        """The identification's position std over the working range (None: unknown)."""
        return StdLattice.build(self.model.kinematic, self.working, self.model.support_scale)

    def predict(self, sensors: FloatArray, params: object = None) -> FittedPrediction:
        """Answers for queries (N, 3); `params` is unused (the paper's weights)."""
        del params
        q = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != 3:
            raise InputError(f"queries must be (N, 3) height, translation, angle; got {q.shape}")
        bad, messages = out_of_range(q, self.working)
        safe = np.where(bad[:, None], 0.0, q) if bad.any() else q
        theoretical = self.chain.poses(safe[:, 0], safe[:, 1], safe[:, 2])
        result = self.model.predict(safe)
        lattice = self.identification_std
        if lattice is not None:
            result = dataclasses.replace(result, uncertainty_mm=lattice.std_mm(safe))
        reason = np.where(bad, int(Reason.OUT_OF_RANGE), 0).astype(np.int64)
        outside = ~bad & self.model.outside(safe)
        bounds = Bounds(
            self.max_support_distance, self.max_std_mm, self.max_std_deg, std_required=True
        )
        reasons = validity_reasons(result, *bounds.as_tuple(), std_required=True)
        far = ~bad & ~outside & (reasons != 0)
        lo, hi = self.model.region_low, self.model.region_high
        for i in np.flatnonzero(outside | far):
            why = (
                f"outside the region the local model was taught on (H {lo[0]:g}…{hi[0]:g} "
                f"mm, L {lo[1]:g}…{hi[1]:g} mm, θ {lo[2]:g}…{hi[2]:g}°)"
                if outside[i]
                else why_invalid(result, int(i), bounds)
            )
            messages[i] = (
                f"no compensation for height {q[i, 0]:g} mm, translation {q[i, 1]:g} mm, "
                f"angle {q[i, 2]:g}°: {why}"
            )
        reason[outside | far] = int(Reason.NO_COMPENSATION)
        answered = reason == 0
        return FittedPrediction(
            np.where(bad[:, None], np.nan, theoretical),
            np.where(answered[:, None], result.corrected, np.nan),
            reason,
            messages,
            result.uncertainty_mm,
            result.support_distance,
            self.max_support_distance,
            self.model.choice,
            None,
            self.max_std_mm,
            self.max_std_deg,
        )
