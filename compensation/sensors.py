"""Sensor coefficient correction and two-point calibration (method §2, Eq. 10–13).

    value = k · (n − n0) + v0,        k' = span / (n2 − n1)

Pure array functions; a `SensorConfig` supplies k, n0 and v0.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from compensation.errors import InputError
from config.schema import SensorConfig

# An encoder count is a signed 32-bit integer on the bus (TPDO1, interfaces §4).
COUNT_MIN = -(2**31)
COUNT_MAX = 2**31 - 1


def corrected_value(count: ArrayLike, sensor: SensorConfig) -> NDArray[np.float64]:
    """The value (mm or degrees) of encoder counts under the sensor's calibration."""
    n = np.asarray(count, dtype=np.float64)
    return np.asarray(sensor.coefficient * (n - sensor.zero_count) + sensor.zero_value)


def value_to_count(value: ArrayLike, sensor: SensorConfig) -> NDArray[np.float64]:
    """The (fractional) count at which the sensor reads `value`; inverse of corrected_value."""
    v = np.asarray(value, dtype=np.float64)
    return np.asarray((v - sensor.zero_value) / sensor.coefficient + sensor.zero_count)


@dataclass(frozen=True)
class TwoPointCalibration:
    """k' from two limit positions and the travel measured between them."""

    count_1: int
    count_2: int
    span: float

    @property
    def coefficient(self) -> float:
        return self.span / (self.count_2 - self.count_1)


def two_point_calibration(count_1: int, count_2: int, span: float) -> TwoPointCalibration:
    """Validated two-point calibration; raises InputError for a degenerate one."""
    for count in (count_1, count_2):
        # Beyond 32 bits a count cannot come from the encoder, and n2 − n1 may not
        # even convert to a float.
        if not COUNT_MIN <= count <= COUNT_MAX:
            raise InputError(
                f"count {count} is not an encoder count (signed 32-bit, {COUNT_MIN} to {COUNT_MAX})"
            )
    if count_1 == count_2:
        raise InputError(f"the two counts must differ (both are {count_1})")
    if not np.isfinite(span) or span == 0.0:
        raise InputError(f"the measured span must be a nonzero finite number, got {span}")
    calibration = TwoPointCalibration(count_1, count_2, float(span))
    # A subnormal k loses its digits, and the factory error against it overflows.
    if abs(calibration.coefficient) < sys.float_info.min:
        raise InputError(
            f"span {span:g} over {count_2 - count_1} counts gives a coefficient too small to use"
        )
    return calibration


def factory_error_percent(factory_coefficient: float, coefficient: float) -> float:
    """How far the factory coefficient is off the corrected one, in % of the corrected."""
    return (factory_coefficient - coefficient) / coefficient * 100.0


def zero_point(count: int, reference_value: float) -> tuple[int, float]:
    """(n0, v0) for a sensor reading `count` at a position known to be `reference_value`."""
    if not np.isfinite(reference_value):
        raise InputError(f"the reference value must be finite, got {reference_value}")
    return count, float(reference_value)
