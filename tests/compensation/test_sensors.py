"""Method §2: coefficient correction, with the paper's worked numbers."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation.errors import InputError
from compensation.sensors import (
    corrected_value,
    factory_error_percent,
    two_point_calibration,
    value_to_count,
)
from config import RodfeedConfig

FACTORY_K = 0.048828125


@pytest.mark.parametrize(
    ("n1", "n2", "span", "k"),
    [
        (1, 8282, 400.0, 0.048303345),
        (-9100, 9101, 880.0, 0.048348992),
        (0, 1043, 90.0, 0.086289549),
    ],
)
def test_two_point_coefficients_of_the_paper(n1: int, n2: int, span: float, k: float) -> None:
    assert two_point_calibration(n1, n2, span).coefficient == pytest.approx(k, abs=5e-10)


@pytest.mark.parametrize(
    ("sensor", "count", "factory", "corrected"),
    [
        ("lift", 4151, 202.686, 200.507),
        ("translation", 2068, 100.977, 99.986),
        ("angle", 116, 10.195, 10.010),
    ],
)
def test_readings_factory_versus_corrected(
    config: RodfeedConfig, sensor: str, count: int, factory: float, corrected: float
) -> None:
    cfg = getattr(config.sensors, sensor)
    as_factory = cfg.model_copy(update={"coefficient": cfg.factory_coefficient})
    assert float(corrected_value(count, as_factory)) == pytest.approx(factory, abs=5e-4)
    assert float(corrected_value(count, cfg)) == pytest.approx(corrected, abs=5e-4)


def test_factory_error_is_about_one_percent() -> None:
    assert factory_error_percent(FACTORY_K, 400 / 8281) == pytest.approx(1.0864, abs=1e-4)


@pytest.mark.parametrize(("n1", "n2", "span"), [(5, 5, 10.0), (0, 10, 0.0), (0, 10, float("nan"))])
def test_degenerate_calibrations_are_refused(n1: int, n2: int, span: float) -> None:
    with pytest.raises(InputError):
        two_point_calibration(n1, n2, span)


@given(
    count=st.integers(-(2**31), 2**31 - 1),
    zero_count=st.integers(-100_000, 100_000),
    zero_value=st.floats(-500, 500),
)
def test_value_and_count_are_inverse(
    config: RodfeedConfig, count: int, zero_count: int, zero_value: float
) -> None:
    cfg = config.sensors.lift.model_copy(
        update={"zero_count": zero_count, "zero_value": zero_value}
    )
    assert float(value_to_count(corrected_value(count, cfg), cfg)) == pytest.approx(count, abs=1e-3)


def test_zero_point_shifts_the_reading(config: RodfeedConfig) -> None:
    cfg = config.sensors.lift.model_copy(update={"zero_count": 100, "zero_value": 50.0})
    assert float(corrected_value(100, cfg)) == 50.0
    assert float(corrected_value(8381, cfg)) == pytest.approx(50.0 + 8281 * cfg.coefficient)
