"""`auto`: the method picked for a teaching set by cross-validation.

On poses spanning a small region (`compensation.sector.region_candidate`),
`kinematic+local` if its leave-one-line-out error is at least `AUTO_MIN_GAIN` below
the identification's on the same folds (`local_verdict`); else `kinematic` with fewer
than `AUTO_MIN_POSES` taught poses, or when the GP does not improve the K-fold
cross-validated error (`compensation.crossval`) by at least `AUTO_MIN_GAIN`; otherwise
`kinematic+gp`. The fitted model records which it picked and why (its `choice`), and is
stored, and loaded, under the name of the method it picked: `auto` has no models of
its own.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from compensation.crossval import AUTO_FOLDS, CV_MAX_POINTS, cross_validate, kinematic_residuals
from compensation.kinematic_gp_fit import KinematicGPFit
from compensation.kinematics import Chain
from compensation.local_fit import LocalFit
from compensation.methods import (
    FitCache,
    FittedName,
    KinematicGPModel,
    RigScales,
    Step,
    fit_identification,
    fit_residual,
    no_step,
    support_of,
)
from compensation.protocols import FittedModel, MethodSetup
from compensation.residual import HYPER_MAX_POINTS, ResidualModel
from compensation.sector import METHOD as LOCAL
from compensation.sector import LocalModel, fit_local, region_candidate
from compensation.teaching import TeachingSet
from config.schema import RigConfig, SensorsConfig, WorkingRangeConfig

METHOD = "auto"
# `auto` uses the GP from this many taught poses on ...
AUTO_MIN_POSES = 30
# ... if it lowers the cross-validated error by at least this fraction.
AUTO_MIN_GAIN = 0.05
SUMMARY = (
    "kinematic+local on poses spanning one small region when it lowers the "
    "leave-one-line-out error by "
    f"{AUTO_MIN_GAIN:.0%}; else kinematic below {AUTO_MIN_POSES} taught poses or when "
    "the GP does not lower the "
    f"{AUTO_FOLDS}-fold cross-validated error by {AUTO_MIN_GAIN:.0%}; kinematic+gp "
    "otherwise (the model records the choice)"
)


def fit_steps(poses: int) -> int:
    """How many times `fit_auto` calls its `step` on `poses` taught poses, at most: the
    identification, then, from AUTO_MIN_POSES on, the GP and the cross-validation's
    folds (a local model taken on a small region ends it after the identification)."""
    return 1 if poses < AUTO_MIN_POSES else 3 + AUTO_FOLDS


def local_verdict(model: LocalModel, min_gain: float) -> tuple[bool, dict[str, object]]:
    """Whether `auto` takes the local model (its leave-one-line-out RMS at least
    `min_gain` below the identification's on the same folds, in position or in
    orientation), and the account of it for the model's `choice`."""
    p, r = model.position, model.orientation
    use_p = p.cv_rms < (1.0 - min_gain) * p.cv_rms_kinematic
    use_r = r.cv_rms < (1.0 - min_gain) * r.cv_rms_kinematic
    taken = use_p or use_r
    note: dict[str, object] = {
        "requested": METHOD,
        "picked": LOCAL if taken else None,
        "local_cross_validation": {
            "position_local_mm": p.cv_rms,
            "position_kinematic_mm": p.cv_rms_kinematic,
            "orientation_local_deg": r.cv_rms,
            "orientation_kinematic_deg": r.cv_rms_kinematic,
        },
        "local_reason": (
            f"taught poses span one region; leave-one-line-out ({model.choice.get('folds')} "
            f"folds) position RMS {p.cv_rms:.3f} mm with the local model against "
            f"{p.cv_rms_kinematic:.3f} mm without, orientation {r.cv_rms:.4f}° against "
            f"{r.cv_rms_kinematic:.4f}°: "
            + ("used" if taken else f"not used (less than {min_gain:.0%} better)")
        ),
    }
    if taken:
        note["reason"] = note["local_reason"]
    else:
        del note["picked"], note["requested"]
    return taken, note


def fit_auto(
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
) -> KinematicGPModel | LocalModel:
    """The model `auto` picks (see the module), with its `choice`; the arguments are
    every fitted method's (`methods.fit_kinematic_gp`)."""
    del working
    kin = fit_identification(
        teaching, chain, rig, sensors_cfg, scales=scales, step=step, cache=cache
    )
    support, support_scale = support_of(teaching, scales)
    local_note: dict[str, object] = {}
    # Few poses in one region: the low-order local model, if its leave-one-line-out
    # error says it helps (one identification per line, seconds).
    if region_candidate(support, support_scale):
        local = fit_local(teaching, rig, kinematic=kin, scales=scales)
        verdict_local, local_note = local_verdict(local, AUTO_MIN_GAIN)
        if verdict_local:
            return dataclasses.replace(local, choice={**local_note, **local.choice})
    n = len(teaching)
    if n < AUTO_MIN_POSES:
        return KinematicGPModel(
            "kinematic",
            kin,
            None,
            support,
            support_scale,
            {
                "requested": METHOD,
                "picked": "kinematic",
                "reason": f"{n} taught poses, fewer than {AUTO_MIN_POSES}: too few to "
                "learn a residual beyond the kinematic parameters",
                **local_note,
            },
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
    cv = cross_validate(
        teaching,
        rig,
        full=kin,
        mm_per_deg=scales.mm_per_deg,
        gp_input=scales.gp_input,
        seed=seed,
        max_points=min(gp_max_points, CV_MAX_POINTS),
        step=step,
    )
    use_position = cv["position_gp_mm"] < (1.0 - AUTO_MIN_GAIN) * cv["position_kinematic_mm"]
    use_rotation = (
        cv["orientation_gp_deg"] < (1.0 - AUTO_MIN_GAIN) * cv["orientation_kinematic_deg"]
    )
    picked: FittedName = "kinematic+gp" if use_position or use_rotation else "kinematic"
    verdict = {True: "used", False: f"not used (less than {AUTO_MIN_GAIN:.0%} better)"}
    choice: dict[str, object] = {
        **local_note,
        "requested": METHOD,
        "picked": picked,
        "position_gp": use_position,
        "orientation_gp": use_rotation,
        "cross_validation": cv,
        "reason": (
            f"{AUTO_FOLDS}-fold cross-validated position RMS {cv['position_gp_mm']:.3f} mm "
            f"with the GP against {cv['position_kinematic_mm']:.3f} mm without: "
            f"{verdict[use_position]}; orientation RMS {cv['orientation_gp_deg']:.4f}° "
            f"against {cv['orientation_kinematic_deg']:.4f}°: {verdict[use_rotation]}"
        ),
    }
    if picked == "kinematic":
        return KinematicGPModel("kinematic", kin, None, support, support_scale, choice)
    if not use_position:
        # Only the orientation GP helps: the position group is kept with zero weights
        # (no position correction), its predictive std still describes the support.
        rp, _ = kinematic_residuals(kin, teaching)
        residual = ResidualModel(
            residual.sensors,
            residual.input_scale,
            residual.position.refit_weights(residual.inputs(teaching.sensors), np.zeros_like(rp)),
            residual.rotation,
        )
    elif not use_rotation:
        residual = ResidualModel(residual.sensors, residual.input_scale, residual.position, None)
    return KinematicGPModel("kinematic+gp", kin, residual, support, support_scale, choice)


def fit(
    teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
) -> FittedModel:
    """The registry's fit of `auto`: `fit_auto` on the configuration's setup, as the
    model family it picked."""
    model = setup.fit_with(fit_auto, teaching, step, cache)
    if isinstance(model, LocalModel):
        return LocalFit(model)
    return KinematicGPFit(model)
