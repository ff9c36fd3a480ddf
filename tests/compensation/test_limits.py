"""Interfaces §14, target limits: the one check before every mailbox write."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation.evaluation import point_errors
from compensation.limits import TargetLimits, refuse_beyond_limits, violation, violations
from config import RodfeedConfig
from tests.envelope import envelope

THEORETICAL = np.array([-1.444760736, 1345.0, 916.249619459, 0.0, 159.96, -90.0])


@pytest.fixture(scope="module")
def limits(config: RodfeedConfig) -> TargetLimits:
    return TargetLimits.from_config(config.robot, config.compensation)


def test_a_small_correction_passes(limits: TargetLimits) -> None:
    target = THEORETICAL + np.array([6.0, 13.0, -4.0, 0.0, 0.5, 0.0])
    assert violation(THEORETICAL, target, limits) is None


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ((1e6, 0, 0, 0, 0, 0), "x = 999998.555 mm is outside the robot's workspace"),
        ((float("nan"), 0, 0, 0, 0, 0), "not finite"),
        ((0, 0, 0, float("inf"), 0, 0), "not finite"),
        ((0, 0, 31.0, 0, 0, 0), "31.000 mm from the theoretical pose"),
        ((0, 0, 0, 0, 4.0, 0), "4.000° from the theoretical pose"),
    ],
)
def test_each_limit_is_named(
    limits: TargetLimits, change: tuple[float, ...], fragment: str
) -> None:
    problem = violation(THEORETICAL, THEORETICAL + np.array(change), limits)
    assert problem is not None
    assert fragment in problem


def test_refusals_become_0x84_and_refused_rows_stay(limits: TargetLimits) -> None:
    theoretical = np.array([THEORETICAL] * 3)
    corrected = theoretical.copy()
    corrected[1, 0] += 100.0
    reason, message = refuse_beyond_limits(
        theoretical, corrected, np.array([0, 0, 0x82]), [None, None, "out of range"], limits
    )
    assert reason.tolist() == [0, 0x84, 0x82]
    assert message[0] is None
    assert message[1] is not None
    assert "100.000 mm" in message[1]
    assert message[2] == "out of range"


coordinate = st.floats(allow_nan=True, allow_infinity=True, width=64)


@envelope(examples=400)
@given(
    offset=st.lists(coordinate, min_size=6, max_size=6),
    scale=st.sampled_from([1e-3, 1.0, 10.0, 40.0, 1e3, 1e300]),
)
def test_a_target_that_passes_keeps_every_limit(
    offset: list[float], scale: float, config: RodfeedConfig
) -> None:
    limits = TargetLimits.from_config(config.robot, config.compensation)
    with np.errstate(all="ignore"):
        target = THEORETICAL + np.array(offset) * scale
    problems = violations(THEORETICAL[None], target[None], limits)
    if problems[0] is not None:
        assert problems[0].startswith("target limit: ")
        return
    assert np.all(np.isfinite(target))
    assert np.all(target[:3] >= limits.workspace_min_mm)
    assert np.all(target[:3] <= limits.workspace_max_mm)
    distance_mm, angle_deg = point_errors(target[None], THEORETICAL[None])
    assert distance_mm[0] <= limits.max_correction_mm
    assert angle_deg[0] <= limits.max_correction_deg
