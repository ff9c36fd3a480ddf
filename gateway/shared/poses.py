"""Poses as JSON: the rounding every answer of rodfeed shares (interfaces §2)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from compensation.kinematics import POSE_KEYS

# JSON carries 9 decimals: far below a micrometre or a micro-degree, and free of
# round-off noise such as 179.99999999999997 for −180.
DECIMALS = 9


def number(value: float) -> float:
    rounded = round(float(value), DECIMALS)
    return 0.0 if rounded == 0.0 else rounded


def pose_json(pose: Sequence[float] | np.ndarray) -> dict[str, float]:
    values = [number(v) for v in pose]
    for i in (3, 5):
        # Rounding can push −179.9999999999 to 180; the contract range is [−180, 180).
        if values[i] >= 180.0:
            values[i] -= 360.0
    return dict(zip(POSE_KEYS, values, strict=True))
