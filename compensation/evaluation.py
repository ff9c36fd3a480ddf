"""Accuracy metrics of predicted poses against true ones, JSON-ready.

Position error: the norm of the difference, mm (RMS, 95th percentile, max), and per
axis x, y, z (RMS and max |.|). Orientation error: the angle of the rotation between
predicted and true orientation, degrees (RMS, max), computed from rotation
matrices, never from differences of Euler angles. Rows with a NaN prediction (a
refused query) are left out and counted.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from compensation.errors import InputError
from compensation.rotations import matrix_from_zyz_deg, rotation_angle_deg

FloatArray = NDArray[np.float64]
Predictor = Callable[[FloatArray], FloatArray]


def _rms(values: FloatArray) -> float:
    return float(np.sqrt(np.mean(values**2))) if values.size else float("nan")


def point_errors(predicted: FloatArray, truth: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Per pose (N,): the position error norm (mm) and the orientation error angle (°);
    NaN where the prediction is NaN (a refused query)."""
    p = np.atleast_2d(np.asarray(predicted, dtype=np.float64))
    t = np.atleast_2d(np.asarray(truth, dtype=np.float64))
    if p.shape != t.shape or p.shape[-1] != 6:
        raise InputError(f"predicted {p.shape} and true {t.shape} poses must both be (N, 6)")
    answered = np.all(np.isfinite(p), axis=1)
    position = np.linalg.norm(p[:, :3] - t[:, :3], axis=1)
    angle = np.full(len(p), np.nan)
    angle[answered] = rotation_angle_deg(
        matrix_from_zyz_deg(p[answered, 3:]), matrix_from_zyz_deg(t[answered, 3:])
    )
    return position, angle


def pose_errors(predicted: FloatArray, truth: FloatArray) -> dict[str, object]:
    """Metrics of predicted poses (N, 6) against true poses (N, 6)."""
    p = np.atleast_2d(np.asarray(predicted, dtype=np.float64))
    t = np.atleast_2d(np.asarray(truth, dtype=np.float64))
    if p.shape != t.shape or p.shape[-1] != 6:
        raise InputError(f"predicted {p.shape} and true {t.shape} poses must both be (N, 6)")
    answered = np.all(np.isfinite(p), axis=1)
    norm, angle = (e[answered] for e in point_errors(p, t))
    p, t = p[answered], t[answered]
    diff = p[:, :3] - t[:, :3]
    empty = not len(p)
    return {
        "count": len(p),
        "refused": int(np.sum(~answered)),
        "position_mm": {
            "rms": _rms(norm),
            "p95": float("nan") if empty else float(np.percentile(norm, 95)),
            "max": float("nan") if empty else float(norm.max()),
            "axis": {
                axis: {
                    "rms": _rms(diff[:, k]),
                    "max_abs": float("nan") if empty else float(np.abs(diff[:, k]).max()),
                }
                for k, axis in enumerate("xyz")
            },
        },
        "orientation_deg": {
            "rms": _rms(angle),
            "max": float("nan") if empty else float(angle.max()),
        },
    }


def evaluate(
    predictors: Mapping[str, Predictor], sensors: FloatArray, truth: FloatArray
) -> dict[str, dict[str, object]]:
    """Metrics per method on a held-out set: sensors (N, 3), true poses (N, 6)."""
    return {name: pose_errors(predict(sensors), truth) for name, predict in predictors.items()}
