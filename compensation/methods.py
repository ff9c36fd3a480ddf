"""The methods of the identified kinematics: `kinematic` and `kinematic+gp`; what
every fitted method shares (`RigScales`, `FitCache`, the checked identification
`fit_identification`, `FittedPrediction`). `compensation.registry` lists every method.

* `kinematic`: kinematic identification only (`compensation.identification`);
* `kinematic+gp`: identification, plus a Gaussian process on what it leaves
  (`compensation.residual`), with its own uncertainty.

The others build on this module: `kinematic+local` (`compensation.sector`), `auto`
(`compensation.auto`), and the one-query path on floats (`compensation.fitted_scalar`,
whose `KinematicGPPredictor` is what the models of this module compile into).

Orientation is corrected on the rotation group only: R = exp(δ) · R_kin with δ a
world-frame rotation vector; Euler angles appear only at output (canonical Z-Y-Z,
as `Chain.poses`).

Validity: each fitted model keeps its support, the taught sensor positions; a query
too far from them, or where its predictive std (the identification's,
`compensation.uncertainty`, and `kinematic+gp`'s GP's) exceeds its bounds, is refused
(0x84): `compensation.validity`, whose names this module re-exports.

The rig's units of sensor space (that support scale, the residual GP's input spans and
the identification's weight of degrees against mm) come from the configuration, in
`RigScales`: this module holds no rig's numbers.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from compensation.crossval import kinematic_residuals
from compensation.errors import InputError, Reason
from compensation.grid import out_of_range
from compensation.identification import KinematicModel, identify
from compensation.kinematics import Chain
from compensation.residual import HYPER_MAX_POINTS, ResidualModel
from compensation.rotations import zyz_deg_from_matrix
from compensation.teaching import TeachingSet
from compensation.uncertainty import StdLattice
from compensation.validity import Bounds, combined_std, why_invalid
from compensation.validity import MethodPrediction as MethodPrediction  # noqa: PLC0414
from compensation.validity import support_distance as support_distance  # noqa: PLC0414
from compensation.validity import validity_reasons as validity_reasons  # noqa: PLC0414
from config.schema import CompensationConfig, RigConfig, SensorsConfig, WorkingRangeConfig

FloatArray = NDArray[np.float64]
# Told what a long fit does next (a progress bar's step); compensation draws nothing.
Step = Callable[[str], None]

# What a fitted model of this module is (and what its model file says): `auto` is a
# request, answered with one of these (or with `kinematic+local`).
FittedName = Literal["kinematic", "kinematic+gp"]
FITTED_NAMES: tuple[FittedName, ...] = get_args(FittedName)
# How many times each fit calls its `step` (a progress bar's length).
KINEMATIC_STEPS = 1
KINEMATIC_GP_STEPS = 3


def no_step(what: str) -> None:
    """The `step` of a fit nobody watches."""
    del what


@dataclass(frozen=True)
class RigScales:
    """The rig's units of sensor space that the generic methods need."""

    support: FloatArray  # (3,) H mm, L mm, θ degrees: one step of the support distance
    gp_input: FloatArray  # (3,) H mm, L mm, θ degrees: the residual GP's input spans
    mm_per_deg: float  # identification: 1° of orientation residual weighs like this

    @classmethod
    def from_config(cls, compensation: CompensationConfig) -> RigScales:
        return cls(
            np.array(compensation.support_scale.as_tuple()),
            np.array(compensation.gp_input_scale.as_tuple()),
            compensation.identification_mm_per_deg,
        )


@dataclass(frozen=True)
class KinematicGPModel:
    """A fitted model of `kinematic` (no residual) or `kinematic+gp`, ready to predict."""

    method: FittedName
    kinematic: KinematicModel
    residual: ResidualModel | None
    support: FloatArray  # (N, 3) taught sensor positions
    support_scale: FloatArray  # (3,) one step of the support distance, see RigScales
    choice: Mapping[str, object] = field(default_factory=dict)  # what `auto` decided, why

    def predict(self, sensors: FloatArray) -> MethodPrediction:
        s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        position, rotation = self.kinematic.frames(s)
        uncertainty: FloatArray | None = None
        uncertainty_deg: FloatArray | None = None
        if self.residual is not None:
            dp, dr, uncertainty, uncertainty_deg = self.residual.predict(s)
            position = position + dp
            rotation = Rotation.from_rotvec(np.radians(dr)).as_matrix() @ rotation
        euler = zyz_deg_from_matrix(rotation, self.kinematic.layout.chain.chart_reference_deg)
        return MethodPrediction(
            np.concatenate([position, euler], axis=-1),
            uncertainty,
            support_distance(self.support, s, self.support_scale),
            uncertainty_deg,
        )

    def support_distance(self, sensors: FloatArray) -> FloatArray:
        return support_distance(self.support, sensors, self.support_scale)

    def to_parameters(self) -> dict[str, object]:
        return {
            "method": self.method,
            "kinematic": self.kinematic.to_parameters(),
            "residual": None if self.residual is None else self.residual.to_parameters(),
            "support": self.support.tolist(),
            "support_scale": self.support_scale.tolist(),
            "choice": dict(self.choice),
        }

    @classmethod
    def from_parameters(
        cls, data: Mapping[str, object], rig: RigConfig, support_scale: FloatArray
    ) -> KinematicGPModel:
        """The model of `to_parameters`; validity is judged in steps of today's
        `support_scale`, as the threshold it goes with is today's configuration."""
        method = next((m for m in FITTED_NAMES if m == data.get("method")), None)
        if method is None:
            raise InputError(f"unknown fitted method {data.get('method')!r}")
        kin, res = data.get("kinematic"), data.get("residual")
        if not isinstance(kin, Mapping):
            raise InputError("fitted method: 'kinematic' must be a mapping")
        residual = ResidualModel.from_parameters(res) if isinstance(res, Mapping) else None
        if (method == "kinematic+gp") != (residual is not None):
            raise InputError(f"fitted method {method!r}: residual model missing or unexpected")
        support = np.asarray(data.get("support"), dtype=np.float64).reshape(-1, 3)
        # JSON null reads as NaN here: a support pose that is not a number is no pose.
        if not len(support) or not np.all(np.abs(support) <= 1e6):  # NaN fails this too
            raise InputError("fitted method: 'support' must be taught poses of finite numbers")
        choice = data.get("choice", {})
        return cls(
            method,
            KinematicModel.from_parameters(kin, rig),
            residual,
            support,
            np.asarray(support_scale, dtype=np.float64),
            dict(choice) if isinstance(choice, Mapping) else {},
        )


@dataclass
class FitCache:
    """What fits of several methods to one teaching set share (`rodfeed evaluate` fits
    them all): the identification and the residual GP, each fitted once. The same
    numbers as fitting each method alone (the fits are deterministic); a cache is
    for one teaching set, and refuses another."""

    teaching: TeachingSet
    kinematic: KinematicModel | None = None
    residuals: dict[tuple[int, int, int], ResidualModel] = field(default_factory=dict)

    def check(self, teaching: TeachingSet) -> None:
        if teaching is not self.teaching:
            raise InputError("a fit cache belongs to the teaching set it was made for")


# Every fitted method's fit takes the same arguments (`compensation.protocols.ModelFit`):
# the teaching set, the nominal chain of `rig`, the plausible sensor values and the
# working range (either may be None), the rig's units of sensor space, the GP's knobs,
# what to tell a progress bar, and the cache shared between fits to one set.


def fit_identification(
    teaching: TeachingSet,
    chain: Chain,
    rig: RigConfig,
    sensors_cfg: SensorsConfig | None,
    *,
    scales: RigScales,
    step: Step,
    cache: FitCache | None,
) -> KinematicModel:
    """The identification every fitted method starts from, after the checks of its
    input: `chain` must be the nominal chain of `rig` (it only checks that), and
    `sensors_cfg` bounds the plausible sensor values of the teaching set. One step."""
    if not np.allclose(chain.feed_point_mm, rig.feed_point_mm):
        raise InputError("the chain does not belong to this rig configuration")
    if sensors_cfg is not None:
        for k, sensor in enumerate((sensors_cfg.lift, sensors_cfg.translation, sensors_cfg.angle)):
            values = teaching.sensors[:, k]
            if np.any((values < sensor.min_value) | (values > sensor.max_value)):
                raise InputError(
                    f"teaching sensor column {k} has values outside the plausible range "
                    f"[{sensor.min_value:g}, {sensor.max_value:g}]"
                )
    step("identification of the kinematic parameters")
    if cache is not None:
        cache.check(teaching)
    if cache is not None and cache.kinematic is not None:
        return cache.kinematic
    kin = identify(teaching, rig, mm_per_deg=scales.mm_per_deg)
    if cache is not None:
        cache.kinematic = kin
    return kin


def fit_residual(
    teaching: TeachingSet,
    kin: KinematicModel,
    *,
    scales: RigScales,
    restarts: int,
    seed: int,
    gp_max_points: int,
    step: Step,
    cache: FitCache | None,
) -> ResidualModel:
    """The GP of what the identification `kin` leaves. Two steps (also from the cache)."""
    key = (restarts, seed, gp_max_points)
    residual = None if cache is None else cache.residuals.get(key)
    if residual is not None:
        step("Gaussian process of the position residuals")  # as many steps as a fit
        step("Gaussian process of the orientation residuals")
        return residual
    rp, rr = kinematic_residuals(kin, teaching)
    residual = ResidualModel.fit(
        teaching.sensors,
        rp,
        rr,
        input_scale=scales.gp_input,
        restarts=restarts,
        seed=seed,
        max_points=gp_max_points,
        step=step,
    )
    if cache is not None:
        cache.residuals[key] = residual
    return residual


def support_of(teaching: TeachingSet, scales: RigScales) -> tuple[FloatArray, FloatArray]:
    """A fitted model's support (the taught sensor positions) and its scale."""
    support = np.asarray(teaching.sensors, dtype=np.float64).copy()
    return support, np.asarray(scales.support, dtype=np.float64)


def fit_kinematic(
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
) -> KinematicGPModel:
    """`kinematic`: the identification alone. `working` and the GP's knobs are taken for
    the common arguments: the support, not the range, limits these models."""
    del working, restarts, seed, gp_max_points
    kin = fit_identification(
        teaching, chain, rig, sensors_cfg, scales=scales, step=step, cache=cache
    )
    return KinematicGPModel("kinematic", kin, None, *support_of(teaching, scales))


def fit_kinematic_gp(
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
) -> KinematicGPModel:
    """`kinematic+gp`: the identification, then the GP of what it leaves; `restarts`
    and `gp_max_points` trade the GP's hyperparameter fit against time."""
    del working
    kin = fit_identification(
        teaching, chain, rig, sensors_cfg, scales=scales, step=step, cache=cache
    )
    residual = fit_residual(
        teaching,
        kin,
        scales=scales,
        restarts=restarts,
        seed=seed,
        gp_max_points=gp_max_points,
        step=step,
        cache=cache,
    )
    return KinematicGPModel("kinematic+gp", kin, residual, *support_of(teaching, scales))


@dataclass(frozen=True)
class FittedPrediction:
    """A batch of answers of a fitted method, in the shape the gateway and CLI read."""

    theoretical: FloatArray  # (N, 6) canonical, NaN where out of range
    corrected: FloatArray  # (N, 6) canonical, NaN where refused
    reason: NDArray[np.int64]  # 0 answered, else a Reason code
    message: list[str | None]
    uncertainty_mm: FloatArray | None
    support_distance: FloatArray  # (N,) in steps of the support scale
    max_support_distance: float  # beyond it the queries were refused (0x84)
    choice: Mapping[str, object]  # what `auto` decided and why, if it was asked
    uncertainty_deg: FloatArray | None = None  # (N,) NaN: the orientation is not modelled
    max_std_mm: float = np.inf  # beyond these predictive stds, refused too (0x84)
    max_std_deg: float = np.inf

    @property
    def answered(self) -> NDArray[np.bool_]:
        return np.asarray(self.reason == 0)

    def detail(self, i: int, number: Callable[[float], float]) -> dict[str, object]:
        """How answer `i` came about, JSON-ready; `number` rounds the computed values.
        `std_mm`, `std_deg`: one predictive standard deviation of the correction (null
        where the method has none); `max_std_mm`, `max_std_deg`: the bounds (null where
        there is none)."""

        def std(values: FloatArray | None) -> float | None:
            return None if values is None or np.isnan(values[i]) else number(values[i])

        def bound(value: float) -> float | None:
            return value if np.isfinite(value) else None  # null: no such bound

        return {
            "support_distance": number(self.support_distance[i]),
            "max_support_distance": self.max_support_distance,
            "std_mm": std(self.uncertainty_mm),
            "std_deg": std(self.uncertainty_deg),
            "max_std_mm": bound(self.max_std_mm),
            "max_std_deg": bound(self.max_std_deg),
            "choice": dict(self.choice) or None,
        }


@dataclass(frozen=True)
class KinematicGPBatchPredictor:
    """A model of this module with the checks every answer needs: working range, then
    support and std, vectorised over a batch of queries (one query on floats:
    `compensation.fitted_scalar.KinematicGPPredictor`, what a model compiles into).

    `max_support_distance` (in steps of the model's support scale) is where the model
    stops answering: beyond it, a query is refused with 0x84 instead of extrapolated."""

    fitted: KinematicGPModel
    chain: Chain
    working: WorkingRangeConfig
    max_support_distance: float
    # kinematic+gp: refused where its predictive std exceeds these (config keys of the name).
    max_std_mm: float = np.inf
    max_std_deg: float = np.inf

    @property
    def method(self) -> str:
        return self.fitted.method

    @functools.cached_property
    def identification_std(self) -> StdLattice | None:
        """The identification's position std over the working range (None: unknown)."""
        residual = self.fitted.residual
        return StdLattice.build(
            self.fitted.kinematic,
            self.working,
            self.fitted.support_scale,
            variance_share=1.0 if residual is None else residual.unexplained_position_share(),
        )

    def unchecked(self, sensors: FloatArray) -> MethodPrediction:
        """The model's answers (N, 6) with their stds and support distances, before any
        check: what `predict` judges (and the report shows where it refused)."""
        result = self.fitted.predict(sensors)
        lattice = self.identification_std
        if lattice is None:
            return result
        total = combined_std(result.uncertainty_mm, lattice.std_mm(sensors))
        return dataclasses.replace(result, uncertainty_mm=total)

    def predict(self, sensors: FloatArray, params: object = None) -> FittedPrediction:
        """Answers for queries (N, 3); `params` is unused (the paper's weights)."""
        del params
        q = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != 3:
            raise InputError(f"queries must be (N, 3) height, translation, angle; got {q.shape}")
        bad, messages = out_of_range(q, self.working)
        safe = np.where(bad[:, None], 0.0, q) if bad.any() else q
        theoretical = self.chain.poses(safe[:, 0], safe[:, 1], safe[:, 2])
        result = self.unchecked(safe)
        reason = np.where(bad, int(Reason.OUT_OF_RANGE), 0).astype(np.int64)
        bounds = Bounds(
            self.max_support_distance, self.max_std_mm, self.max_std_deg, std_required=True
        )
        reasons = validity_reasons(result, *bounds.as_tuple(), std_required=True)
        far = ~bad & (reasons != 0)
        for i in np.flatnonzero(far):
            messages[i] = (
                f"no compensation for height {q[i, 0]:g} mm, translation {q[i, 1]:g} mm, "
                f"angle {q[i, 2]:g}°: {why_invalid(result, int(i), bounds)}"
            )
        reason[far] = int(Reason.NO_COMPENSATION)
        answered = reason == 0
        corrected = np.where(answered[:, None], result.corrected, np.nan)
        return FittedPrediction(
            np.where(bad[:, None], np.nan, theoretical),
            corrected,
            reason,
            messages,
            result.uncertainty_mm,
            result.support_distance,
            self.max_support_distance,
            self.fitted.choice,
            result.uncertainty_deg,
            self.max_std_mm,
            self.max_std_deg,
        )
