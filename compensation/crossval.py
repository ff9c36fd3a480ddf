"""`auto`'s evidence (`compensation.auto`): K-fold cross-validation of the
identification with and without the residual GP. Pure: numpy in, numpy out."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from compensation.identification import KinematicModel, identify, orientation_residual_deg
from compensation.residual import ResidualModel
from compensation.rotations import matrix_from_zyz_deg
from compensation.teaching import TeachingSet
from config.schema import RigConfig

FloatArray = NDArray[np.float64]

AUTO_FOLDS = 5
# In cross-validation the GP hyperparameters are refitted on at most this many poses.
CV_MAX_POINTS = 120


def kinematic_residuals(
    model: KinematicModel, teaching: TeachingSet
) -> tuple[FloatArray, FloatArray]:
    """Taught − kinematic: positions (N, 3) mm and δ = log(R_taught · R_kinᵀ) (N, 3) degrees."""
    position, rotation = model.frames(teaching.sensors)
    taught = matrix_from_zyz_deg(teaching.poses[:, 3:])
    return teaching.poses[:, :3] - position, orientation_residual_deg(taught, rotation)


def subset(teaching: TeachingSet, rows: NDArray[np.intp]) -> TeachingSet:
    return TeachingSet(teaching.sensors[rows], teaching.poses[rows])


def cross_validate(
    teaching: TeachingSet,
    rig: RigConfig,
    *,
    full: KinematicModel,
    mm_per_deg: float,
    gp_input: FloatArray,
    seed: int,
    max_points: int = CV_MAX_POINTS,
    step: Callable[[str], None] = lambda what: None,
) -> dict[str, float]:
    """K-fold RMS errors of positions (mm) and orientations (°), without and with the GP.

    Each fold refits everything on its training part: the identification (warm-started)
    and the GP with its hyperparameters (one start, on at most `max_points` poses), so
    that a GP that only learnt the noise does not look better than it is."""
    n = len(teaching)
    order = np.random.default_rng(seed).permutation(n)
    sq: dict[str, list[FloatArray]] = {"kp": [], "kr": [], "gp": [], "gr": []}
    for fold in range(AUTO_FOLDS):
        step(f"cross-validation, fold {fold + 1} of {AUTO_FOLDS}")
        test = np.sort(order[fold::AUTO_FOLDS])
        train = np.setdiff1d(np.arange(n), test)
        train_set, test_set = subset(teaching, train), subset(teaching, test)
        kin = identify(train_set, rig, mm_per_deg=mm_per_deg, initial=full.values)
        rp, rr = kinematic_residuals(kin, train_set)
        tp, tr = kinematic_residuals(kin, test_set)
        gp = ResidualModel.fit(
            train_set.sensors,
            rp,
            rr,
            input_scale=gp_input,
            restarts=1,
            seed=seed + fold,
            max_points=max_points,
        )
        gp_p, gp_r, _, _ = gp.predict(test_set.sensors)
        sq["kp"].append(np.sum(tp**2, axis=1))
        sq["gp"].append(np.sum((tp - gp_p) ** 2, axis=1))
        sq["kr"].append(np.sum(tr**2, axis=1))
        sq["gr"].append(np.sum((tr - gp_r) ** 2, axis=1))
    out = {key: float(np.sqrt(np.mean(np.concatenate(v)))) for key, v in sq.items() if v}
    return {
        "position_kinematic_mm": out["kp"],
        "position_gp_mm": out["gp"],
        "orientation_kinematic_deg": out["kr"],
        "orientation_gp_deg": out["gr"],
    }
