"""The commissioning guide's core (interfaces §13): pure, no I/O, no clock of its own.

From a plan (the query CSV `rodfeed plan` writes) and the labels already in the
gateway's teaching file it says what to do next: the next pose to teach, how far the
live sensors are from it (mm for H and L, degrees for θ, and whether within a
tolerance), progress k of N, which poses are kept back for the check, and after the fit
the verdict from those kept-back poses.

Every pose is named by a label derived from the plan file: ``plan-<sha8>-<i>`` for a
pose taught for the fit, ``check-<sha8>-<i>`` for a kept-back pose (``<sha8>``: the
first 8 hex digits of the SHA-256 of the plan file's bytes, ``<i>`` its row in the plan,
from 1). The teaching file holds the labels, so progress is recovered from the teaching
data itself, and `teach` is idempotent by label: no restart repeats or loses a pose.

The split is deterministic: one pose in every `keep_back_every` of the plan is kept back
(⌊N / keep_back_every⌋ of them; 0 keeps none back: then there is no check, and no
"ready" verdict), and those are the ones the taught poses around them cover best: one
by one, the pose nearest (in steps of the support scale) to the poses still to be
taught, the lower row on a tie. A plan spread for coverage (`rodfeed plan`) has no pose
to spare at its corners: kept back there, the model refuses it, and the check says
nothing of where the model answers.
The order: every pose for the fit in plan order, then the fit, then the kept-back poses.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from compensation.teaching import parse_query_csv
from compensation.validity import SHIPPED_SUPPORT_SCALE

Kind = Literal["teach", "check"]
Phase = Literal["teaching", "fitting", "checking", "done"]

TEACH_PREFIX = "plan"
CHECK_PREFIX = "check"
# The gripper takes a rod placed within 2 mm and 1° (the paper's success criterion).
GRIPPER_POSITION_MM = 2.0
GRIPPER_ANGLE_DEG = 1.0
# A handful of kept-back poses underestimates the worst case over the working range:
# "ready" needs the worst of them within this fraction of the gripper's tolerance.
READY_MARGIN = 0.75


@dataclass(frozen=True)
class Tolerance:
    """How close the live sensors must be to a planned pose to teach it."""

    height_mm: float = 1.0
    translation_mm: float = 1.0
    angle_deg: float = 0.2

    def __post_init__(self) -> None:
        for name in ("height_mm", "translation_mm", "angle_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"tolerance {name} must be a positive number, got {value}")


@dataclass(frozen=True)
class PlannedPose:
    index: int  # the row in the plan, from 1
    label: str
    kind: Kind
    height_mm: float
    translation_mm: float
    angle_deg: float

    def as_json(self) -> dict[str, object]:
        return {
            "index": self.index,
            "label": self.label,
            "kind": self.kind,
            "height_mm": self.height_mm,
            "translation_mm": self.translation_mm,
            "angle_deg": self.angle_deg,
        }


@dataclass(frozen=True)
class Plan:
    plan_id: str
    poses: tuple[PlannedPose, ...]

    @property
    def teach(self) -> tuple[PlannedPose, ...]:
        return tuple(p for p in self.poses if p.kind == "teach")

    @property
    def check(self) -> tuple[PlannedPose, ...]:
        return tuple(p for p in self.poses if p.kind == "check")


def plan_id(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:8]


def kept_back(
    sensors: Sequence[Sequence[float]], count: int, support_scale: Sequence[float]
) -> set[int]:
    """The rows (from 0) of the `count` poses to keep back (see the module)."""
    steps = np.asarray(sensors, dtype=np.float64).reshape(-1, 3) / np.asarray(support_scale)
    distance = np.linalg.norm(steps[:, None] - steps[None], axis=2)
    np.fill_diagonal(distance, np.inf)
    back: list[int] = []
    for _ in range(min(count, len(steps) - 1)):
        nearest = distance.min(axis=1)
        nearest[back] = np.inf
        pick = int(np.argmin(nearest))  # the first of equals: the lower row
        back.append(pick)
        distance[:, pick] = np.inf  # no longer taught: covers nothing
    return set(back)


def load_plan(
    data: bytes,
    source: str,
    keep_back_every: int = 5,
    support_scale: Sequence[float] = SHIPPED_SUPPORT_SCALE,
) -> Plan:
    """The plan of a query CSV's bytes; TeachingDataError (file and line) when it is not
    one, ValueError for a split that leaves nothing to fit. `support_scale`: H mm, L mm,
    θ degrees of one step (`[compensation] support_scale`)."""
    if keep_back_every < 0 or keep_back_every == 1:
        raise ValueError("keep-back-every must be 0 (none kept back) or at least 2")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("utf-8", errors="replace")  # the parser then names the line
    queries = parse_query_csv(text, source)
    pid = plan_id(data)
    sensors = queries.sensors.tolist()
    count = len(sensors) // keep_back_every if keep_back_every else 0
    back = kept_back(sensors, count, support_scale)
    poses = []
    for i, (h, tr, a) in enumerate(sensors, start=1):
        kind: Kind = "check" if i - 1 in back else "teach"
        prefix = CHECK_PREFIX if kind == "check" else TEACH_PREFIX
        poses.append(PlannedPose(i, f"{prefix}-{pid}-{i}", kind, h, tr, a))
    return Plan(pid, tuple(poses))


# --- progress ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Progress:
    """Where commissioning stands: `k` of `n` poses of the plan in the teaching file."""

    phase: Phase
    k: int
    n: int
    next: PlannedPose | None  # the pose to drive to and teach (teaching, checking)


def progress(
    plan: Plan, taught: Collection[str], *, fitted: bool, checked: Collection[str] = ()
) -> Progress:
    """What comes next. `taught`: the labels in the teaching file; `fitted`: whether the
    model was fitted from every pose for the fit (in this run, or before a check began);
    `checked`: the kept-back labels whose check result the guide holds."""
    labels = set(taught)
    k = sum(p.label in labels for p in plan.poses)
    n = len(plan.poses)
    for pose in plan.teach:
        if pose.label not in labels:
            return Progress("teaching", k, n, pose)
    if not fitted:
        return Progress("fitting", k, n, None)
    for pose in plan.check:
        if pose.label not in checked:
            return Progress("checking", k, n, pose)
    return Progress("done", k, n, None)


def fit_needed(plan: Plan, taught: Collection[str]) -> bool:
    """Whether the guide may (re)fit now: only before any kept-back pose is in the
    teaching file, since a fit over the whole file would then learn the very poses that
    are to check it."""
    labels = set(taught)
    return not any(p.label in labels for p in plan.check)


# --- distance ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Distance:
    """Live minus planned, per axis (mm, mm, degrees), and whether within tolerance."""

    height_mm: float
    translation_mm: float
    angle_deg: float
    within: bool

    def as_json(self) -> dict[str, float]:
        return {
            "height_mm": round(self.height_mm, 2),
            "translation_mm": round(self.translation_mm, 2),
            "angle_deg": round(self.angle_deg, 3),
        }


def distance(pose: PlannedPose, live: Sequence[float], tolerance: Tolerance) -> Distance:
    dh = float(live[0]) - pose.height_mm
    dl = float(live[1]) - pose.translation_mm
    da = float(live[2]) - pose.angle_deg
    within = (
        abs(dh) <= tolerance.height_mm
        and abs(dl) <= tolerance.translation_mm
        and abs(da) <= tolerance.angle_deg
    )
    return Distance(dh, dl, da, within)


class Stillness:
    """How long the live sensors have stayed put: within a fraction of the tolerance of
    where they were when they settled. Fed with (time in s, values); pure."""

    def __init__(self, tolerance: Tolerance, fraction: float = 0.25) -> None:
        self._limits = (
            tolerance.height_mm * fraction,
            tolerance.translation_mm * fraction,
            tolerance.angle_deg * fraction,
        )
        self._anchor: tuple[float, tuple[float, ...]] | None = None

    def update(self, t_s: float, values: Sequence[float]) -> float:
        """Seconds the rig has been still at `t_s`."""
        here = tuple(float(v) for v in values)
        if self._anchor is not None:
            since_s, at = self._anchor
            if all(abs(v - a) <= lim for v, a, lim in zip(here, at, self._limits, strict=True)):
                return t_s - since_s
        self._anchor = (t_s, here)
        return 0.0


# --- verdict ----------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckResult:
    """One kept-back pose: the model's error against the robot's reported pose there, or
    why the model gave no target (refused: outside its validity or the limits)."""

    label: str
    position_mm: float | None
    angle_deg: float | None
    refused: str | None = None


@dataclass(frozen=True)
class Verdict:
    ready: bool
    reason: str
    checked: int
    position_rms_mm: float | None
    position_max_mm: float | None
    angle_rms_deg: float | None
    angle_max_deg: float | None
    # The share of the working range the model answers (its validity), when known.
    answers_of_working_range: float | None = None

    def as_json(self) -> dict[str, object]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(v, 3)

        return {
            "ready": self.ready,
            "reason": self.reason,
            "checked": self.checked,
            "position_mm": {"rms": r(self.position_rms_mm), "max": r(self.position_max_mm)},
            "angle_deg": {"rms": r(self.angle_rms_deg), "max": r(self.angle_max_deg)},
            "answers_of_working_range": r(self.answers_of_working_range),
            "line": self.line(),
        }

    def line(self) -> str:
        """The sentence an operator reads."""
        share = self.answers_of_working_range
        where = "" if share is None else f" (the model answers {share:.0%} of the working range)"
        if self.position_max_mm is None or self.angle_max_deg is None:
            return f"not ready for automatic feeding: {self.reason}{where}"
        error = (
            f"expected error {self.position_rms_mm:.2f} mm RMS (max {self.position_max_mm:.2f} "
            f"mm), {self.angle_rms_deg:.2f}° RMS (max {self.angle_max_deg:.2f}°) on "
            f"{self.checked} kept-back poses"
        )
        if self.ready:
            return f"{error}: ready for automatic feeding{where}"
        return f"{error}: not ready for automatic feeding: {self.reason}{where}"


def _rms(values: Iterable[float]) -> float:
    items = list(values)
    return math.sqrt(sum(v * v for v in items) / len(items))


def verdict(
    results: Sequence[CheckResult],
    *,
    position_mm: float = GRIPPER_POSITION_MM,
    angle_deg: float = GRIPPER_ANGLE_DEG,
    margin: float = READY_MARGIN,
) -> Verdict:
    """Ready when every kept-back pose got a target within `margin` of the gripper's
    tolerance; otherwise say why not."""
    answered = [r for r in results if r.position_mm is not None and r.angle_deg is not None]
    refused = [r for r in results if r.refused is not None]
    if not results:
        return Verdict(False, "no pose was kept back to check the model", 0, *(None,) * 4)
    if not answered:
        return Verdict(
            False,
            f"the model refused every kept-back pose ({refused[0].refused})",
            0,
            *(None,) * 4,
        )
    pos = [r.position_mm for r in answered if r.position_mm is not None]
    ang = [r.angle_deg for r in answered if r.angle_deg is not None]
    stats = (_rms(pos), max(pos), _rms(ang), max(ang))
    limit_mm, limit_deg = position_mm * margin, angle_deg * margin
    reasons = []
    if refused:
        reasons.append(
            f"the model refused {len(refused)} of {len(results)} kept-back poses "
            f"({refused[0].label}: {refused[0].refused}); teach more poses there"
        )
    if stats[1] > limit_mm:
        reasons.append(
            f"position error up to {stats[1]:.2f} mm, above {limit_mm:.2f} mm "
            f"({margin:.0%} of the gripper's {position_mm:g} mm)"
        )
    if stats[3] > limit_deg:
        reasons.append(
            f"orientation error up to {stats[3]:.2f}°, above {limit_deg:.2f}° "
            f"({margin:.0%} of the gripper's {angle_deg:g}°)"
        )
    if reasons:
        return Verdict(False, "; ".join(reasons), len(answered), *stats)
    return Verdict(
        True,
        f"within {margin:.0%} of the gripper's {position_mm:g} mm / {angle_deg:g}°",
        len(answered),
        *stats,
    )
