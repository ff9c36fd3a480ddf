"""Payload hygiene of what the gateway publishes (interfaces §12): values rounded to what
they mean, units in names. Pure: the gateway keeps its own values at full precision and
rounds only the copy it publishes (`gateway.telemetry.publish`).

`tidy(payload)` rounds, by the unit its key names, every float in a JSON-like payload:

    *_mm, *_deg         0.001 (a micrometre, a thousandth of a degree: below what the
                        encoders resolve, so nothing an operator could act on is lost)
    x, y, z / a, b, c   0.001, in a pose object (exactly those six keys: mm, degrees)
    *_ms                1 ms, as an integer

Anything else (counts, coefficients, codes, text, booleans) is left as it is. A sensor's
corrected value is published as ``value_mm`` or ``value_deg`` (`value_key`), never a bare
``value`` whose unit a dashboard would have to guess.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

# The sensors' value keys are the rig's description's (one place for names and units).
from gateway.shared.rig_values import value_key

__all__ = ["tidy", "value_key"]

LENGTH_AND_ANGLE_DECIMALS = 3
POSE_KEYS = frozenset("xyzabc")


def _round(value: float, decimals: int) -> float:
    rounded = round(value, decimals)
    return 0.0 if rounded == 0.0 else rounded  # no -0.0 in a dashboard


def _tidy_value(key: str, value: Any, in_pose: bool) -> Any:
    if isinstance(value, float) and math.isfinite(value):
        if key.endswith("_ms"):
            return round(value)
        if key.endswith(("_mm", "_deg")) or in_pose:
            rounded = _round(value, LENGTH_AND_ANGLE_DECIMALS)
            # a and c are in [-180, 180) (interfaces §2): rounding must not make 180 of
            # -179.9996, as the pose of the command line never does either.
            if in_pose and key in ("a", "c") and rounded >= 180.0:
                rounded -= 360.0
            return rounded
        return value
    if isinstance(value, list | tuple):
        # [1.0, 2.0, 3.0] under feed_point_mm: each element has the key's unit.
        return [_tidy_value(key, v, False) for v in value]
    return tidy(value)


def tidy(payload: Any) -> Any:
    """A copy of `payload` (dicts, lists, tuples, scalars) with its floats rounded by the
    unit their key names; tuples become lists (JSON has no tuples)."""
    if isinstance(payload, Mapping):
        in_pose = set(payload) == POSE_KEYS
        return {k: _tidy_value(str(k), v, in_pose) for k, v in payload.items()}
    if isinstance(payload, list | tuple):
        return [tidy(v) for v in payload]
    return payload
