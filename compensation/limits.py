"""The target limits of the safety envelope (interfaces §14): pure checks, vectorised.

A target may be written to the robot only when it is

1. finite in all six coordinates;
2. inside the robot's reachable box (`[robot] workspace_min_mm` … `workspace_max_mm`,
   x/y/z in the robot base frame);
3. within `[compensation] max_correction_mm` (distance of the positions) and
   `max_correction_deg` (the angle of the rotation between the two orientations) of
   the theoretical pose it corrects.

`violations` says, per pose, which limit a target breaks (None where it keeps them all);
the gateway, `rodfeed replay`, `rodfeed predict` and the model checks on load all call
it, and the mailbox calls `workspace_violations` once more right before it writes.

A taught pose has a limit of its own: `[teaching] max_deviation_mm` and
`max_deviation_deg` from the theoretical pose at its sensor values (`too_far`); the live
`teach` refuses such a pose and `rodfeed fit` such rows (unless `--allow-far`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from compensation.errors import Reason
from compensation.evaluation import point_errors
from config.links import RobotConfig
from config.schema import CompensationConfig, TeachingConfig

FloatArray = NDArray[np.float64]
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class TargetLimits:
    workspace_min_mm: tuple[float, float, float]
    workspace_max_mm: tuple[float, float, float]
    max_correction_mm: float
    max_correction_deg: float

    @classmethod
    def from_config(cls, robot: RobotConfig, compensation: CompensationConfig) -> TargetLimits:
        return cls(
            robot.workspace_min_mm,
            robot.workspace_max_mm,
            compensation.max_correction_mm,
            compensation.max_correction_deg,
        )


def workspace_violations(
    target: FloatArray,
    workspace_min_mm: tuple[float, float, float],
    workspace_max_mm: tuple[float, float, float],
) -> list[str | None]:
    """Per target (N, 6): why it may not be written (not finite, outside the box)."""
    t = np.atleast_2d(np.asarray(target, dtype=np.float64))
    out: list[str | None] = [None] * len(t)
    finite = np.all(np.isfinite(t), axis=1)
    low, high = np.asarray(workspace_min_mm), np.asarray(workspace_max_mm)
    for i in np.flatnonzero(~finite):
        out[i] = "target limit: the target is not finite"
    with np.errstate(invalid="ignore"):
        outside = finite[:, None] & ((t[:, :3] < low) | (t[:, :3] > high))
    for i, axis in zip(*np.nonzero(outside), strict=True):
        if out[i] is None:
            out[i] = (
                f"target limit: {AXES[axis]} = {t[i, axis]:.3f} mm is outside the robot's "
                f"workspace [{low[axis]:g}, {high[axis]:g}] (robot.workspace_min_mm/max_mm)"
            )
    return out


def violations(
    theoretical: FloatArray, target: FloatArray, limits: TargetLimits
) -> list[str | None]:
    """Per pose (N, 6 each): the first limit the target breaks, or None."""
    th = np.atleast_2d(np.asarray(theoretical, dtype=np.float64))
    t = np.atleast_2d(np.asarray(target, dtype=np.float64))
    if th.shape != t.shape or t.shape[-1] != 6:
        raise ValueError(f"theoretical {th.shape} and target {t.shape} must both be (N, 6)")
    out = workspace_violations(t, limits.workspace_min_mm, limits.workspace_max_mm)
    checkable = np.array([v is None for v in out]) & np.all(np.isfinite(th), axis=1)
    for i in np.flatnonzero(~checkable):
        if out[i] is None:
            out[i] = "target limit: the theoretical pose is not finite"
    if not checkable.any():
        return out
    index = np.flatnonzero(checkable)
    distance_mm, angle_deg = point_errors(t[index], th[index])
    for i, mm, deg in zip(index, distance_mm, angle_deg, strict=True):
        if not mm <= limits.max_correction_mm:
            out[i] = (
                f"target limit: the correction moves the target {mm:.3f} mm from the "
                f"theoretical pose, more than compensation.max_correction_mm "
                f"({limits.max_correction_mm:g})"
            )
        elif not deg <= limits.max_correction_deg:
            out[i] = (
                f"target limit: the correction turns the target {deg:.3f}° from the "
                f"theoretical pose, more than compensation.max_correction_deg "
                f"({limits.max_correction_deg:g})"
            )
    return out


def violation(theoretical: FloatArray, target: FloatArray, limits: TargetLimits) -> str | None:
    """`violations` for one pose (6,)."""
    return violations(theoretical, target, limits)[0]


def refuse_beyond_limits(
    theoretical: FloatArray,
    corrected: FloatArray,
    reason: NDArray[np.int64],
    message: list[str | None],
    limits: TargetLimits,
) -> tuple[NDArray[np.int64], list[str | None]]:
    """Answered rows (reason 0) whose target breaks a limit become refusals (0x84)."""
    answered = np.flatnonzero(np.asarray(reason) == 0)
    if not len(answered):
        return reason, message
    found = violations(theoretical[answered], corrected[answered], limits)
    reason, message = np.array(reason, dtype=np.int64), list(message)
    for i, problem in zip(answered, found, strict=True):
        if problem is not None:
            reason[i] = int(Reason.NO_COMPENSATION)
            message[i] = problem
    return reason, message


def too_far(
    theoretical: FloatArray, taught: FloatArray, teaching: TeachingConfig
) -> list[str | None]:
    """Per taught pose (N, 6, with the theoretical poses at its sensor values): why it
    is too far from its theoretical pose to be one of this rig's (None where it is not)."""
    th = np.atleast_2d(np.asarray(theoretical, dtype=np.float64))
    t = np.atleast_2d(np.asarray(taught, dtype=np.float64))
    if th.shape != t.shape or t.shape[-1] != 6:
        raise ValueError(f"theoretical {th.shape} and taught {t.shape} must both be (N, 6)")
    distance_mm, angle_deg = point_errors(t, th)
    out: list[str | None] = []
    for mm, deg in zip(distance_mm, angle_deg, strict=True):
        if not mm <= teaching.max_deviation_mm:
            out.append(
                f"the taught pose is {mm:.1f} mm from the theoretical pose, more than "
                f"teaching.max_deviation_mm ({teaching.max_deviation_mm:g})"
            )
        elif not deg <= teaching.max_deviation_deg:
            out.append(
                f"the taught pose is turned {deg:.2f}° from the theoretical pose, more than "
                f"teaching.max_deviation_deg ({teaching.max_deviation_deg:g})"
            )
        else:
            out.append(None)
    return out
