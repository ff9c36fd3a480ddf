"""A smooth model of what the kinematic model leaves: Gaussian-process regression.

Inputs are sensor values divided by the rig's nominal span of each axis, e.g.
u = (H / 400 mm, L / 880 mm, θ / 180°) for the ZDY4500LK, so that one unit is the
whole span of each axis; the kernel's length scales (one per axis, ARD) are fitted on
top of that. The spans are the caller's (`[compensation] gp_input_scale`), and a
fitted model keeps the ones it was fitted with: its length scales are in their units.
Kernel: Matérn 5/2 (smooth, but less over-confident than the RBF far from data),
k(u, u') = σ² (1 + √5 r + 5 r²/3) exp(−√5 r), r = |diag(1/ℓ)(u − u')|, plus a
noise variance on the diagonal. Zero prior mean: far from the data the correction
fades to none, i.e. back to the kinematic model.

Two groups of three outputs: the position residual (mm) and the orientation
residual as a rotation vector (degrees). Each of the six outputs is one GP: the
same kernel family, its own hyperparameters (ℓ per axis, σ, noise) on the output
divided by its RMS, fitted by maximising the log marginal likelihood (analytic
gradient, L-BFGS-B) from a few starts. Separate hyperparameters because the
components differ: sag is smooth along L, column play wiggles along H. The
orientation group can be left out (`rotation=None`): no orientation correction.

Orientation convention (the same as `compensation.identification`): the residual
is δ = log(R_taught · R_kinᵀ), a world-frame rotation vector, and the corrected
rotation is R = exp(δ) · R_kin.

`predict` returns the mean correction and the predictive standard deviation of the
latent correction (not including teaching noise): the norm over the three
position outputs in mm, and over the three rotation outputs in degrees.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_solve, solve_triangular
from scipy.linalg.lapack import dpotri
from scipy.optimize import minimize

from compensation.errors import InputError

FloatArray = NDArray[np.float64]

# Bounds of the hyperparameters (log space): length scales in units of the span,
# noise as a fraction of the output RMS.
LENGTH_BOUNDS = (0.05, 20.0)
SIGNAL_BOUNDS = (1e-2, 1e2)
NOISE_BOUNDS = (1e-4, 2.0)
# A weak log-normal hyperprior (MAP-II) keeps few-pose fits from chasing the noise
# with tiny length scales or a vanishing noise: centres and spreads in log space.
PRIOR_LOG_LENGTH = (np.log(0.5), 1.0)
PRIOR_LOG_NOISE = (np.log(0.3), 1.5)
# By default hyperparameters are fitted on at most this many poses (a deterministic
# subset), since the cost grows as N³; callers in a hurry pass less.
HYPER_MAX_POINTS = 400
# With more poses than this, the hyperparameter fit's starts are compared on a subset
# of this many (deterministic), and only the best one is refined on all of them.
EXPLORE_MAX_POINTS = 120
# Added to the diagonal (relative to σ²) so that the Cholesky never fails.
JITTER = 1e-10
_SQRT5 = np.sqrt(5.0)


def _matern52(a: FloatArray, b: FloatArray, length: FloatArray, signal: float) -> FloatArray:
    d = (a[:, None, :] - b[None, :, :]) / length
    r = np.sqrt(np.sum(d * d, axis=-1))
    return np.asarray(signal**2 * (1.0 + _SQRT5 * r + 5.0 / 3.0 * r * r) * np.exp(-_SQRT5 * r))


def squared_differences(u: FloatArray) -> FloatArray:
    """(3, N, N) squared differences of the inputs (N, 3) per axis: what `_nll_and_grad`
    needs of them, computed once per fit rather than once per evaluation."""
    return np.asarray((u.T[:, :, None] - u.T[:, None, :]) ** 2)


def _nll_and_grad(theta: FloatArray, sq: FloatArray, y: FloatArray) -> tuple[float, FloatArray]:
    """Negative log marginal likelihood of one output and its gradient in log θ.

    θ = (log ℓ₁, log ℓ₂, log ℓ₃, log σ, log noise); `sq` = `squared_differences(u)`;
    dK/dlog ℓₖ of the Matérn 5/2 is σ² (5/3)(1 + √5 r) e^(−√5 r) dₖ²/ℓₖ² (no division
    by r, so r = 0 is harmless). Written for few passes over the N × N arrays: on the
    full grid this is most of a fit's time.
    """
    signal, noise = float(np.exp(theta[3])), float(np.exp(theta[4]))
    n = len(y)
    d2 = sq * np.exp(-2.0 * theta[:3])[:, None, None]  # (u_i − u_j)² / ℓ², per axis
    r2 = d2[0] + d2[1] + d2[2]
    r = np.sqrt(r2)
    e = np.exp(-_SQRT5 * r)
    s2 = signal**2
    k_signal = s2 * (1.0 + _SQRT5 * r + 5.0 / 3.0 * r2) * e
    k = k_signal.copy()
    k[np.diag_indices(n)] += noise**2 + JITTER * s2
    try:
        c = np.linalg.cholesky(k)
    except np.linalg.LinAlgError:
        return 1e10, np.zeros(5)
    alpha = cho_solve((c, True), y)
    nll = 0.5 * float(y @ alpha) + float(np.sum(np.log(np.diag(c)))) + 0.5 * n * np.log(2 * np.pi)
    inv, info = dpotri(c, lower=True)
    if info != 0:
        return 1e10, np.zeros(5)
    # dpotri fills the lower triangle (the factor's upper one is zero). Every sum below is
    # against a symmetric matrix, so the lower triangle counted twice and the diagonal
    # once stand for the whole inverse, without the N × N transpose of building it.
    inv *= 2.0
    inv[np.diag_indices(n)] *= 0.5
    inner = inv - np.outer(alpha, alpha)
    grad = np.empty(5)
    weighted = inner * (s2 * (5.0 / 3.0) * (1.0 + _SQRT5 * r) * e)
    grad[:3] = 0.5 * np.tensordot(d2, weighted, axes=([1, 2], [0, 1]))
    grad[3] = float(np.vdot(inner, k_signal))
    grad[4] = float(np.trace(inner)) * noise**2
    # The hyperprior.
    (ml, sl), (mn, sn) = PRIOR_LOG_LENGTH, PRIOR_LOG_NOISE
    nll += float(np.sum((theta[:3] - ml) ** 2)) / (2 * sl**2) + (theta[4] - mn) ** 2 / (2 * sn**2)
    grad[:3] += (theta[:3] - ml) / sl**2
    grad[4] += (theta[4] - mn) / sn**2
    return nll, grad


@dataclass(frozen=True)
class ComponentGP:
    """One output: Matérn 5/2 with its own length scales, signal and noise."""

    inputs: FloatArray  # (N, 3) normalised
    output_scale: float  # RMS of the output; the GP sees output / scale
    length: FloatArray  # (3,)
    signal: float  # σ (standardised units)
    noise: float
    alpha: FloatArray  # (N,) K⁻¹ y (standardised)
    cholesky: FloatArray  # (N, N) lower factor of K (recomputed on load, not stored)

    @classmethod
    def fit(
        cls,
        inputs: FloatArray,
        output: FloatArray,
        restarts: int,
        rng: np.random.Generator,
        max_points: int = HYPER_MAX_POINTS,
    ) -> ComponentGP:
        rms = float(np.sqrt(np.mean(output**2)))
        scale = rms if rms > 1e-12 else 1.0
        y = output / scale
        if len(inputs) > max_points:
            rows = np.sort(rng.permutation(len(inputs))[:max_points])
            fit_u, fit_y = inputs[rows], y[rows]
        else:
            fit_u, fit_y = inputs, y
        bounds = [np.log(LENGTH_BOUNDS)] * 3 + [np.log(SIGNAL_BOUNDS), np.log(NOISE_BOUNDS)]
        starts = [np.log([0.5, 0.5, 0.5, 1.0, 0.1])]
        for _ in range(max(restarts - 1, 0)):
            starts.append(
                np.array([rng.uniform(np.log(0.1), np.log(3.0)) for _ in range(3)] + [0.0, -2.0])
            )
        box = [(float(lo), float(hi)) for lo, hi in bounds]

        def descend(
            start: FloatArray, sq: FloatArray, target: FloatArray
        ) -> tuple[float, FloatArray]:
            res = minimize(
                _nll_and_grad,
                start,
                args=(sq, target),
                jac=True,
                method="L-BFGS-B",
                bounds=box,
                options={"maxiter": 100, "ftol": 1e-9, "gtol": 1e-5},
            )
            return float(res.fun), np.asarray(res.x, dtype=np.float64)

        # Many poses: the starts race on a subset, and only the best is taken on to all
        # of them; the cost per evaluation grows as N³ (the full grid's fit went from
        # minutes to seconds). Up to EXPLORE_MAX_POINTS nothing changes.
        explore_u, explore_y = fit_u, fit_y
        subset = len(starts) > 1 and len(fit_u) > EXPLORE_MAX_POINTS
        if subset:
            rows = np.sort(rng.permutation(len(fit_u))[:EXPLORE_MAX_POINTS])
            explore_u, explore_y = fit_u[rows], fit_y[rows]
        sq = squared_differences(explore_u)
        theta = min((descend(start, sq, explore_y) for start in starts), key=lambda b: b[0])[1]
        if subset:
            theta = descend(theta, squared_differences(fit_u), fit_y)[1]
        return cls.build(
            inputs, scale, np.exp(theta[:3]), float(np.exp(theta[3])), float(np.exp(theta[4])), y=y
        )

    @classmethod
    def build(
        cls,
        inputs: FloatArray,
        scale: float,
        length: FloatArray,
        signal: float,
        noise: float,
        *,
        y: FloatArray | None = None,
        alpha: FloatArray | None = None,
    ) -> ComponentGP:
        """The factor and (unless given) the weights, for fixed hyperparameters."""
        k = _matern52(inputs, inputs, length, signal)
        k[np.diag_indices(len(inputs))] += noise**2 + JITTER * signal**2
        chol = np.linalg.cholesky(k)
        if alpha is None:
            assert y is not None
            alpha = cho_solve((chol, True), y)
        return cls(
            inputs,
            scale,
            np.asarray(length, dtype=np.float64),
            signal,
            noise,
            np.asarray(alpha, dtype=np.float64),
            np.asarray(chol, dtype=np.float64),
        )

    def refit_weights(self, inputs: FloatArray, output: FloatArray) -> ComponentGP:
        """The same hyperparameters on other data (cross-validation)."""
        return ComponentGP.build(
            inputs,
            self.output_scale,
            self.length,
            self.signal,
            self.noise,
            y=output / self.output_scale,
        )

    def predict(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Mean (M,) and latent variance (M,), in output units."""
        ks = _matern52(u, self.inputs, self.length, self.signal)
        mean = (ks @ self.alpha) * self.output_scale
        v = solve_triangular(self.cholesky, ks.T, lower=True)
        var = np.clip(self.signal**2 - np.sum(v * v, axis=0), 0.0, None) * self.output_scale**2
        return np.asarray(mean), np.asarray(var)

    def to_parameters(self) -> dict[str, object]:
        return {
            "output_scale": self.output_scale,
            "length_scale": self.length.tolist(),
            "signal": self.signal,
            "noise": self.noise,
            "alpha": self.alpha.tolist(),
        }

    @classmethod
    def from_parameters(cls, data: Mapping[str, object], inputs: FloatArray) -> ComponentGP:
        length, alpha = _array(data["length_scale"]), _array(data["alpha"])
        signal, noise = _number(data["signal"]), _number(data["noise"])
        scale = _number(data["output_scale"])
        # Far beyond what a fit gives (inputs are normalised to about [0, 1]), and where
        # the kernel's arithmetic would overflow: a damaged model, not a rig.
        if length.shape != (3,) or not np.all((length >= 1e-6) & (length <= 1e6)):
            raise InputError("residual model: length scales must be within [1e-6, 1e6]")
        if not (0 < signal <= 1e6 and 0 <= noise <= 1e6 and 0 < scale <= 1e6):
            raise InputError("residual model: signal, noise and output scale out of bounds")
        if alpha.shape != (len(inputs),) or not np.all(np.abs(alpha) <= 1e15):
            raise InputError("residual model: one bounded weight per training pose")
        try:
            return cls.build(inputs, scale, length, signal, noise, alpha=alpha)
        except np.linalg.LinAlgError as exc:
            raise InputError(f"residual model: its kernel is not positive definite: {exc}") from exc


@dataclass(frozen=True)
class GroupGP:
    """Three outputs (x, y, z of a vector), one GP each with the same kernel family."""

    components: tuple[ComponentGP, ComponentGP, ComponentGP]

    @classmethod
    def fit(
        cls,
        inputs: FloatArray,
        outputs: FloatArray,
        restarts: int,
        rng: np.random.Generator,
        max_points: int = HYPER_MAX_POINTS,
    ) -> GroupGP:
        a, b, c = (
            ComponentGP.fit(inputs, outputs[:, k], restarts, rng, max_points) for k in range(3)
        )
        return cls((a, b, c))

    def refit_weights(self, inputs: FloatArray, outputs: FloatArray) -> GroupGP:
        a, b, c = (g.refit_weights(inputs, outputs[:, k]) for k, g in enumerate(self.components))
        return GroupGP((a, b, c))

    def predict(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Mean (M, 3) in output units and the std of the latent vector's norm (M,)."""
        parts = [g.predict(u) for g in self.components]
        mean = np.stack([m for m, _ in parts], axis=1)
        std = np.sqrt(sum(v for _, v in parts))
        return mean, np.asarray(std)

    def to_parameters(self) -> dict[str, object]:
        return {"components": [g.to_parameters() for g in self.components]}

    @classmethod
    def from_parameters(cls, data: Mapping[str, object], inputs: FloatArray) -> GroupGP:
        comps = data.get("components")
        if not isinstance(comps, Sequence) or len(comps) != 3:
            raise InputError("residual model: a group needs three components")
        parts = []
        for comp in comps:
            if not isinstance(comp, Mapping):
                raise InputError("residual model: a component must be a mapping")
            parts.append(ComponentGP.from_parameters(comp, inputs))
        return cls((parts[0], parts[1], parts[2]))


def _array(value: object) -> FloatArray:
    if not isinstance(value, Sequence):
        raise InputError("residual model: expected a list of numbers")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("residual model: expected a list of numbers") from None
    # JSON null reads as NaN: a parameter that is not a number is a broken model.
    if not np.all(np.isfinite(array)):
        raise InputError("residual model: expected finite numbers")
    return array


def _number(value: object) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise InputError("residual model: expected a number")
    number = float(value)
    if not math.isfinite(number):
        raise InputError("residual model: expected a finite number")
    return number


def as_input_scale(value: object) -> FloatArray:
    """(3,) positive finite spans of height mm, translation mm, angle degrees."""
    try:
        scale = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("residual model: the input scale must be three numbers") from None
    if scale.shape != (3,) or not np.all(np.isfinite(scale)) or not np.all(scale > 0):
        raise InputError("residual model: the input scale must be three positive numbers")
    return scale


def normalise(sensors: FloatArray, scale: FloatArray) -> FloatArray:
    """Sensor rows (N, 3) divided by the spans `scale` (3,): the GP's inputs."""
    s = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
    if s.ndim != 2 or s.shape[1] != 3:
        raise InputError(f"sensors must be (N, 3) height, translation, angle; got {s.shape}")
    return np.asarray(s / scale)


@dataclass(frozen=True)
class ResidualModel:
    """GP corrections of position (mm) and orientation (rotation vector, degrees)."""

    sensors: FloatArray  # (N, 3) training inputs, sensor units
    input_scale: FloatArray  # (3,) spans the inputs are divided by, mm, mm, degrees
    position: GroupGP
    rotation: GroupGP | None  # None: the orientation is not corrected

    @classmethod
    def fit(
        cls,
        sensors: FloatArray,
        delta_position_mm: FloatArray,
        delta_rotvec_deg: FloatArray,
        *,
        input_scale: FloatArray,
        restarts: int = 3,
        seed: int = 0,
        rotation: bool = True,
        max_points: int = HYPER_MAX_POINTS,
        step: Callable[[str], None] = lambda what: None,
    ) -> ResidualModel:
        """Fit to residuals taught − kinematic: positions (N, 3) and δ = log(R_t R_kᵀ) (N, 3).

        `input_scale`: the spans (3,) the sensor values are divided by (see the module).
        `max_points`: hyperparameters are fitted on a deterministic subset of at most
        this many poses (the cost grows as N³); the model itself uses them all."""
        scale = as_input_scale(input_scale)
        u = normalise(sensors, scale)
        if len(u) < 3:
            raise InputError("the residual model needs at least 3 taught poses")
        rng = np.random.default_rng(seed)
        step("Gaussian process of the position residuals")
        pos = GroupGP.fit(
            u, np.asarray(delta_position_mm, dtype=np.float64), restarts, rng, max_points
        )
        if rotation:
            step("Gaussian process of the orientation residuals")
        rot = (
            GroupGP.fit(
                u, np.asarray(delta_rotvec_deg, dtype=np.float64), restarts, rng, max_points
            )
            if rotation
            else None
        )
        return cls(np.asarray(sensors, dtype=np.float64), scale, pos, rot)

    def unexplained_position_share(self) -> float:
        """The share of the kinematic residual's variance the position GP leaves as
        noise (its noise variance over the residual's, in [0, 1]); 1 where it corrects
        nothing (zero weights, as `auto` keeps it when only the orientation GP helps)."""
        parts = self.position.components
        if all(not np.any(g.alpha) for g in parts):
            return 1.0
        noise = sum((g.noise * g.output_scale) ** 2 for g in parts)
        total = sum(g.output_scale**2 for g in parts)
        return float(min(max(noise / total, 0.0), 1.0)) if total > 0 else 1.0

    def inputs(self, sensors: FloatArray) -> FloatArray:
        """Sensor rows (N, 3) in this model's input units."""
        return normalise(sensors, self.input_scale)

    def predict(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """delta_position (N, 3) mm, delta_rotvec_deg (N, 3), std_position_mm (N,),
        std_angle_deg (N,) (NaN without an orientation group).
        Apply as p = p_kin + Δp, R = exp(δ) · R_kin."""
        u = self.inputs(sensors)
        dp, sp = self.position.predict(u)
        if self.rotation is None:
            dr, sr = np.zeros_like(dp), np.full(len(u), np.nan)
        else:
            dr, sr = self.rotation.predict(u)
        return dp, dr, sp, sr

    def to_parameters(self) -> dict[str, object]:
        return {
            "kernel": "matern52",
            "input_scale": self.input_scale.tolist(),
            "sensors": self.sensors.tolist(),
            "position": self.position.to_parameters(),
            "rotation": None if self.rotation is None else self.rotation.to_parameters(),
        }

    @classmethod
    def from_parameters(cls, data: Mapping[str, object]) -> ResidualModel:
        # The scales it was fitted with, not today's configuration: its length scales and
        # weights are in those units.
        scale = as_input_scale(data["input_scale"])
        sensors = _array(data["sensors"]).reshape(-1, 3)
        if not np.all(np.abs(sensors) <= 1e6):  # no sensor reads a kilometre
            raise InputError("residual model: training poses out of bounds")
        u = normalise(sensors, scale)
        pos, rot = data["position"], data["rotation"]
        if not isinstance(pos, Mapping) or not (rot is None or isinstance(rot, Mapping)):
            raise InputError("residual model: 'position' and 'rotation' must be mappings")
        return cls(
            sensors,
            scale,
            GroupGP.from_parameters(pos, u),
            None if rot is None else GroupGP.from_parameters(rot, u),
        )
