"""The motion of the simulated rig: its TRUE sensor values h, l, θ over time.

A `Motion` is a script of `Hold`s and `MoveTo`s, linear in between; `random_motion`
draws one inside a working range. Pure: no clock, no I/O; the traffic samples it.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from config.schema import WorkingRangeConfig


class SensorValues(NamedTuple):
    """True (or read) values of the three sensors."""

    height_mm: float
    translation_mm: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class Hold:
    """Stay where the rig is for `duration_s` (a feed happens during a hold)."""

    duration_s: float


@dataclass(frozen=True, slots=True)
class MoveTo:
    """Move linearly to (height, translation, angle) over `duration_s`."""

    duration_s: float
    height_mm: float
    translation_mm: float
    angle_deg: float

    @property
    def target(self) -> SensorValues:
        return SensorValues(self.height_mm, self.translation_mm, self.angle_deg)


Segment = Hold | MoveTo


@dataclass(frozen=True, slots=True)
class HoldWindow:
    start_s: float
    end_s: float
    values: SensorValues


class Motion:
    """A scripted motion of the true sensor values; after the script the rig stays put."""

    def __init__(self, start: SensorValues | Sequence[float], segments: Iterable[Segment]):
        self.start = SensorValues(*(float(v) for v in start))
        self.segments: tuple[Segment, ...] = tuple(segments)
        # Breakpoints: at _times_s[i] the rig is at _points[i]; linear in between.
        times_s = [0.0]
        points = [self.start]
        holds: list[HoldWindow] = []
        for segment in self.segments:
            if segment.duration_s < 0 or not math.isfinite(segment.duration_s):
                raise ValueError(f"a segment needs a finite duration >= 0, got {segment}")
            here = points[-1]
            end_s = times_s[-1] + segment.duration_s
            if isinstance(segment, Hold):
                holds.append(HoldWindow(times_s[-1], end_s, here))
                nxt = here
            else:
                nxt = segment.target
            times_s.append(end_s)
            points.append(nxt)
        self._times_s = times_s
        self._points = points
        self.holds: tuple[HoldWindow, ...] = tuple(holds)

    @property
    def duration_s(self) -> float:
        return self._times_s[-1]

    def true_values_at(self, t_s: float) -> SensorValues:
        if t_s <= 0.0:
            return self._points[0]
        if t_s >= self._times_s[-1]:
            return self._points[-1]
        i = bisect.bisect_right(self._times_s, t_s) - 1
        t0_s, t1_s = self._times_s[i], self._times_s[i + 1]
        a, b = self._points[i], self._points[i + 1]
        if t1_s <= t0_s:
            return b
        f = (t_s - t0_s) / (t1_s - t0_s)
        return SensorValues(*(va + (vb - va) * f for va, vb in zip(a, b, strict=True)))

    def max_speeds(self) -> tuple[float, float, float]:
        """Highest speed of each axis over the script (mm/s, mm/s, deg/s)."""
        best = [0.0, 0.0, 0.0]
        for i in range(len(self._times_s) - 1):
            dt_s = self._times_s[i + 1] - self._times_s[i]
            if dt_s <= 0:
                continue
            for axis in range(3):
                speed = abs(self._points[i + 1][axis] - self._points[i][axis]) / dt_s
                best[axis] = max(best[axis], speed)
        return best[0], best[1], best[2]


def _in_exclusion(values: SensorValues, working_range: WorkingRangeConfig) -> bool:
    for box in working_range.exclusions:
        inside = all(
            interval is None or interval.contains(value)
            for interval, value in (
                (box.height_mm, values.height_mm),
                (box.translation_mm, values.translation_mm),
                (box.angle_deg, values.angle_deg),
            )
        )
        if inside:
            return True
    return False


def random_motion(
    working_range: WorkingRangeConfig,
    duration_s: float,
    seed: int,
    *,
    max_speed_mm_s: float = 50.0,
    max_speed_deg_s: float = 10.0,
    hold_range_s: tuple[float, float] = (1.0, 3.0),
    margin_mm: float = 5.0,
    margin_deg: float = 1.0,
) -> Motion:
    """Random targets inside the working range (not in an exclusion box), each reached at
    a random speed up to the maximum and held for a while, where a feed would happen.

    The straight path between two targets may cross an exclusion box: the rig's own
    controller avoids those, the encoders only see where it went.
    """
    rng = np.random.default_rng(seed)
    bounds = (
        (working_range.height_mm.min + margin_mm, working_range.height_mm.max - margin_mm),
        (
            working_range.translation_mm.min + margin_mm,
            working_range.translation_mm.max - margin_mm,
        ),
        (working_range.angle_deg.min + margin_deg, working_range.angle_deg.max - margin_deg),
    )

    def target() -> SensorValues:
        for _ in range(1000):
            values = SensorValues(*(float(rng.uniform(lo, hi)) for lo, hi in bounds))
            if not _in_exclusion(values, working_range):
                return values
        raise ValueError("the working range is (nearly) all excluded")

    start = target()
    segments: list[Segment] = []
    here = start
    elapsed_s = 0.0
    while elapsed_s < duration_s:
        hold_s = float(rng.uniform(*hold_range_s))
        segments.append(Hold(hold_s))
        elapsed_s += hold_s
        nxt = target()
        fraction = float(rng.uniform(0.4, 1.0))
        move_s = max(
            abs(nxt.height_mm - here.height_mm) / (max_speed_mm_s * fraction),
            abs(nxt.translation_mm - here.translation_mm) / (max_speed_mm_s * fraction),
            abs(nxt.angle_deg - here.angle_deg) / (max_speed_deg_s * fraction),
            0.1,
        )
        segments.append(MoveTo(move_s, *nxt))
        elapsed_s += move_s
        here = nxt
    return Motion(start, segments)
