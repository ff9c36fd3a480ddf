"""Teaching plans: inside the range, deterministic, well conditioned, covering."""

from __future__ import annotations

import numpy as np
import pytest

from compensation.errors import InputError
from compensation.grid import out_of_range
from compensation.kinematics import Chain
from compensation.planning import plan_poses
from compensation.uncertainty import jacobian_for_planning
from compensation.validity import support_distance
from config import RodfeedConfig
from config.schema import Exclusion, Interval
from tests.support.rig import random_sensors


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


@pytest.mark.parametrize("budget", [12, 24])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_small_plans_leave_no_part_of_the_range_unanswered(
    config: RodfeedConfig, chain: Chain, budget: int, seed: int
) -> None:
    # Coverage in the validity's own unit. In the unit cube 12 poses left 22 %
    # of the range beyond the support distance.
    c = config.compensation
    scale = np.array(c.support_scale.as_tuple())
    plan = plan_poses(budget, chain, config.working_range, seed=seed, support_scale=scale)
    probe = random_sensors(4000, np.random.default_rng(seed + 10))
    answered = support_distance(plan, probe, scale) <= c.max_support_distance
    assert answered.mean() >= 0.98


def test_a_tighter_support_distance_spreads_the_plan(config: RodfeedConfig, chain: Chain) -> None:
    scale = np.array(config.compensation.support_scale.as_tuple())
    probe = random_sensors(4000, np.random.default_rng(5))
    within = {}
    for limit in (3.0, 5.0):
        plan = plan_poses(24, chain, config.working_range, seed=0, max_support_distance=limit)
        within[limit] = float((support_distance(plan, probe, scale) <= 3.0).mean())
    assert within[3.0] > within[5.0] + 0.02


@pytest.mark.parametrize(
    "keywords",
    [
        {"support_scale": np.array([100.0, 0.0, 10.0])},
        {"support_scale": np.array([100.0, 10.0])},
        {"support_scale": np.array([100.0, -1.0, 10.0])},
        {"max_support_distance": 0.0},
        {"max_support_distance": float("nan")},
    ],
)
def test_a_bad_support_unit_is_refused(
    config: RodfeedConfig, chain: Chain, keywords: dict[str, object]
) -> None:
    with pytest.raises(InputError):
        plan_poses(12, chain, config.working_range, **keywords)  # type: ignore[arg-type]
