"""Teaching plans: inside the range, deterministic, well conditioned, covering."""

from __future__ import annotations

import numpy as np
import pytest

from compensation.errors import InputError
from compensation.grid import out_of_range
from compensation.identification import jacobian_for_planning
from compensation.kinematics import Chain
from compensation.planning import plan_poses
from config import RodfeedConfig
from config.schema import Exclusion, Interval
from tests.conftest import random_sensors


def _logdet(config: RodfeedConfig, sensors: np.ndarray) -> float:
    jac, _ = jacobian_for_planning(config.rig, sensors)
    sign, value = np.linalg.slogdet(jac.T @ jac)
    return float(value) if sign > 0 else -np.inf


def _covering_radius(sensors: np.ndarray) -> float:
    """The largest distance from a point of the range to the plan, in the unit cube."""
    low, span = np.array([0.0, -440.0, -90.0]), np.array([400.0, 880.0, 180.0])
    probe = np.random.default_rng(0).uniform(size=(4000, 3))
    unit = (sensors - low) / span
    return float(np.max(np.min(np.linalg.norm(probe[:, None] - unit[None], axis=2), axis=1)))


@pytest.mark.parametrize("budget", [12, 24, 48, 96])
def test_plan_is_inside_the_range_and_deterministic(
    config: RodfeedConfig, chain: Chain, budget: int
) -> None:
    plan = plan_poses(budget, chain, config.working_range, seed=3)
    assert plan.shape == (budget, 3)
    bad, _ = out_of_range(plan, config.working_range)
    assert not bad.any()
    assert len(np.unique(plan, axis=0)) == budget
    np.testing.assert_array_equal(plan, plan_poses(budget, chain, config.working_range, seed=3))


def test_exclusions_are_respected(config: RodfeedConfig, chain: Chain) -> None:
    hoses = Exclusion(
        name="hoses", height_mm=Interval(min=0.0, max=150.0), angle_deg=Interval(min=-90, max=-30)
    )
    working = config.working_range.model_copy(update={"exclusions": (hoses,)})
    plan = plan_poses(48, chain, working, seed=0)
    inside = (plan[:, 0] <= 150.0) & (plan[:, 2] <= -30.0)
    assert not inside.any()
    bad, _ = out_of_range(plan, working)
    assert not bad.any()


def test_plan_conditions_the_identification_better_than_random(
    config: RodfeedConfig, chain: Chain
) -> None:
    for budget in (12, 24):
        plan = plan_poses(budget, chain, config.working_range, seed=0)
        rng = np.random.default_rng(1)
        random_logdets = [_logdet(config, random_sensors(budget, rng)) for _ in range(5)]
        assert _logdet(config, plan) > max(random_logdets)


def test_coverage_term_spreads_the_plan(config: RodfeedConfig, chain: Chain) -> None:
    mixed = plan_poses(48, chain, config.working_range, seed=0)
    d_only = plan_poses(48, chain, config.working_range, seed=0, coverage_weight=0.0)
    assert _covering_radius(mixed) < 0.8 * _covering_radius(d_only)


def test_budget_must_be_positive(config: RodfeedConfig, chain: Chain) -> None:
    with pytest.raises(InputError):
        plan_poses(0, chain, config.working_range)
