"""Kinematic identification: exact recovery of a geometric truth, identifiability report."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation.errors import InputError
from compensation.identification import (
    KinematicModel,
    Layout,
    forward,
    forward_batch,
    identify,
)
from compensation.kinematics import Chain, rig_from_chain
from compensation.linearisation import central_differences
from compensation.planning import plan_poses
from compensation.rotations import matrix_from_zyz_deg, rotation_angle_deg
from compensation.teaching import TeachingSet
from config import RodfeedConfig
from drivers.sim.truth import GroundTruth
from tests.support.rig import random_sensors


def _random_sensors(n: int, seed: int) -> np.ndarray:
    return random_sensors(n, np.random.default_rng(seed))


def _identify(config: RodfeedConfig, sensors: np.ndarray, poses: np.ndarray) -> KinematicModel:
    """The kinematic identification of a teaching set, as the configuration asks for it."""
    return identify(
        TeachingSet(sensors, poses),
        config.rig,
        mm_per_deg=config.compensation.identification_mm_per_deg,
    )


def _exact_truth(config: RodfeedConfig, seed: int) -> GroundTruth:
    truth = GroundTruth.from_seed(config.rig, seed, structure="geometric")
    return dataclasses.replace(
        truth, sag_mm_at_full_reach=0, play_mm=0, teaching_noise_mm=0, teaching_noise_deg=0
    )


def _errors(predicted: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    position = np.linalg.norm(predicted[:, :3] - truth[:, :3], axis=1).max()
    angle = rotation_angle_deg(
        matrix_from_zyz_deg(predicted[:, 3:]), matrix_from_zyz_deg(truth[:, 3:])
    ).max()
    return float(position), float(angle)


def test_zero_corrections_are_the_nominal_chain(config: RodfeedConfig, chain: Chain) -> None:
    layout = Layout.from_rig(config.rig)
    model = KinematicModel(layout, np.zeros(layout.size))
    sensors = _random_sensors(300, 1)
    np.testing.assert_allclose(model.predict(sensors), chain.poses(*sensors.T), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 5])
def test_recovers_a_geometric_truth_from_24_planned_poses(
    config: RodfeedConfig, chain: Chain, seed: int
) -> None:
    truth = _exact_truth(config, seed)
    plan = plan_poses(24, chain, config.working_range, seed=seed)
    model = _identify(config, plan, truth.teach(plan, np.random.default_rng(0)))
    held_out = _random_sensors(1000, 100 + seed)
    position, angle = _errors(model.predict(held_out), truth.pose(held_out))
    assert position < 0.05
    assert angle < 0.01
    assert model.report["residual_rms_mm"] < 1e-3  # type: ignore[operator]


def test_any_set_of_poses_not_just_grid_lines(config: RodfeedConfig) -> None:
    truth = _exact_truth(config, 2)
    sensors = _random_sensors(30, 7)
    model = _identify(config, sensors, truth.pose(sensors))
    held_out = _random_sensors(500, 8)
    position, angle = _errors(model.predict(held_out), truth.pose(held_out))
    assert position < 0.05
    assert angle < 0.01


def test_redundant_parameters_are_fixed_and_named(config: RodfeedConfig) -> None:
    truth = _exact_truth(config, 0)
    sensors = _random_sensors(40, 3)
    model = _identify(config, sensors, truth.pose(sensors))
    fixed = {str(f["name"]): str(f["reason"]) for f in model.report["fixed"]}  # type: ignore[attr-defined]
    # A translation before the first rotation is the base translation.
    assert "link.base-column.offset_mm.x" in fixed
    assert "base.offset_mm.x" in fixed["link.base-column.offset_mm.x"]
    # The lift zero is a shift along the lift axis: the base translation again.
    assert "sensor.lift.zero_mm" in fixed
    # A fixed parameter stays at zero and has no standard deviation.
    assert model.parameter("link.base-column.offset_mm.x") == 0.0
    std = model.report["std"]
    assert isinstance(std, dict)
    assert std["link.base-column.offset_mm.x"] is None
    assert all(std[name] is not None for name in model.report["free_parameters"])  # type: ignore[attr-defined]
    assert np.isfinite(model.report["condition_number"])  # type: ignore[arg-type]


def test_data_at_one_angle_cannot_separate_the_angle_scale(config: RodfeedConfig) -> None:
    truth = _exact_truth(config, 1)
    rng = np.random.default_rng(4)
    sensors = np.column_stack(
        [rng.uniform(0, 400, 20), rng.uniform(-440, 440, 20), np.full(20, 30.0)]
    )
    model = _identify(config, sensors, truth.pose(sensors))
    report = model.report
    named = {str(f["name"]) for f in [*report["fixed"], *report["regularised"]]}  # type: ignore[misc]
    # The angle's scale and zero are one and the same correction at a single angle.
    assert {"sensor.angle.scale", "sensor.angle.zero_deg"} & named
    assert not {"sensor.angle.scale", "sensor.angle.zero_deg"} <= set(
        report["free_parameters"]  # type: ignore[arg-type]
    )
    # Still, the taught angle itself is predicted exactly.
    position, angle = _errors(model.predict(sensors), truth.pose(sensors))
    assert position < 1e-3
    assert angle < 1e-4


def test_standard_deviations_shrink_with_more_poses(config: RodfeedConfig, chain: Chain) -> None:
    truth = GroundTruth.from_seed(config.rig, 3, structure="geometric")
    stds = []
    for budget in (24, 96):
        plan = plan_poses(budget, chain, config.working_range, seed=1)
        taught = truth.teach(plan, np.random.default_rng(1))
        model = _identify(config, plan, taught)
        std = model.report["std"]
        assert isinstance(std, dict)
        stds.append(std["base.offset_mm.z"])
        assert 0.2 < model.report["residual_rms_mm"] < 2.0  # type: ignore[operator]
    assert 0.0 < stds[1] < 0.75 * stds[0] < 2.0


def test_round_trip_through_json(config: RodfeedConfig) -> None:
    truth = GroundTruth.from_seed(config.rig, 4, structure="compliant")
    sensors = _random_sensors(30, 9)
    model = _identify(config, sensors, truth.teach(sensors, np.random.default_rng(2)))
    data = json.loads(json.dumps(model.to_parameters()))
    again = KinematicModel.from_parameters(data, config.rig)
    queries = _random_sensors(200, 10)
    np.testing.assert_array_equal(again.predict(queries), model.predict(queries))
    assert again.report["fixed"] == model.report["fixed"]


def test_unknown_parameter_is_refused(config: RodfeedConfig) -> None:
    with pytest.raises(InputError, match="unknown parameter"):
        KinematicModel.from_parameters({"parameters": {"nope": 1.0}}, config.rig)


def test_rig_from_chain_is_the_same_rig(config: RodfeedConfig, chain: Chain) -> None:
    rig = rig_from_chain(chain)
    sensors = _random_sensors(100, 11)
    model = KinematicModel(Layout.from_rig(rig), np.zeros(Layout.from_rig(rig).size))
    np.testing.assert_allclose(model.predict(sensors), chain.poses(*sensors.T), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 7), st.integers(1, 40))
def test_the_batched_chain_is_the_chain_of_each_parameter_vector(
    config: RodfeedConfig, seed: int, batch: int, poses: int
) -> None:
    # One evaluation for a whole Jacobian: the same chain, vector by vector.
    layout = Layout.from_rig(config.rig)
    rng = np.random.default_rng(seed)
    values = rng.normal(0.0, 1.0, (batch, layout.size)) * layout.prior_sigma()
    sensors = _random_sensors(poses, seed)
    position, rotation = forward_batch(layout, values, sensors)
    assert position.shape == (batch, poses, 3)
    assert rotation.shape == (batch, poses, 3, 3)
    for b in range(batch):
        one_position, one_rotation = forward(layout, values[b], sensors)
        np.testing.assert_allclose(position[b], one_position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(rotation[b], one_rotation, rtol=0, atol=1e-12)
    # Zero corrections are the configured rig.
    nominal, _ = forward(layout, np.zeros(layout.size), sensors)
    np.testing.assert_allclose(
        nominal, Chain.from_config(config.rig).poses(*sensors.T)[:, :3], atol=1e-9
    )


def test_central_differences_in_batches_are_the_derivative() -> None:
    # A known function, cut into batches of one row (rows beyond BATCH_POSES).
    def f(x: np.ndarray) -> np.ndarray:
        return np.stack([np.sin(x[:, 0]) * x[:, 1], x[:, 1] ** 3, np.exp(x[:, 0])], axis=1)

    x = np.array([0.3, -1.2])
    for rows in (1, 10**9):
        jac = central_differences(f, x, np.array([1e-6, 1e-6]), rows)
        exact = np.array([[np.cos(0.3) * -1.2, np.sin(0.3)], [0.0, 3 * 1.2**2], [np.exp(0.3), 0.0]])
        np.testing.assert_allclose(jac, exact, rtol=1e-8, atol=1e-9)
