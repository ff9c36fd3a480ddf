"""The method registry: kinematic, kinematic+gp, auto against the paper; validity."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from compensation import paper, paper_scalar
from compensation.auto import AUTO_MIN_POSES
from compensation.errors import InputError, Reason
from compensation.evaluation import evaluate, point_errors, pose_errors
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.methods import (
    FitCache,
    KinematicGPModel,
    RigScales,
    support_distance,
    validity_reasons,
)
from compensation.planning import plan_poses
from compensation.registry import describe_methods, fit_method, fit_steps
from compensation.rotations import matrix_from_zyz_deg, rotation_angle_deg, zyz_deg_from_matrix
from compensation.teaching import TeachingSet
from config import RodfeedConfig
from drivers.sim.truth import GroundTruth
from tests.support.rig import random_sensors, taught_sensors, within_working_range


def _scales(config: RodfeedConfig) -> RigScales:
    """The rig's units of sensor space, from the configuration as the gateway takes them."""
    return RigScales.from_config(config.compensation)


def _held_out(n: int, seed: int) -> np.ndarray:
    return random_sensors(n, np.random.default_rng(seed))


def _grid_sensors(grid: SectorGrid, seed: int) -> np.ndarray:
    """Every node of the sector grid at the paper's four translations, near the node."""
    return within_working_range(taught_sensors(grid, np.random.default_rng(seed)))


def test_describe_lists_every_method() -> None:
    names = [m["name"] for m in describe_methods()]
    assert names == ["paper", "kinematic", "kinematic+gp", "kinematic+local", "auto"]
    assert all(m["summary"] for m in describe_methods())


@pytest.mark.parametrize(
    ("name", "match"),
    [("paper", r"compensation\.paper"), ("magic", "unknown method")],
    ids=["paper", "unknown"],
)
def test_paper_and_unknown_names_are_refused(
    config: RodfeedConfig, chain: Chain, name: str, match: str
) -> None:
    teaching = TeachingSet(np.zeros((3, 3)), np.zeros((3, 6)))
    with pytest.raises(InputError, match=match):
        fit_method(
            name,
            teaching,
            chain,
            config.rig,
            config.sensors,
            config.working_range,
            scales=_scales(config),
        )


def test_gp_beats_kinematic_on_the_compliant_rig(config: RodfeedConfig, chain: Chain) -> None:
    truth = GroundTruth.from_seed(config.rig, 1, structure="compliant")
    plan = plan_poses(48, chain, config.working_range, seed=0)
    teaching = TeachingSet(plan, truth.teach(plan, np.random.default_rng(3)))
    held = _held_out(1000, 11)
    true_poses = truth.pose(held)
    errors = {}
    for name in ("kinematic", "kinematic+gp"):
        fitted = fit_method(
            name, teaching, chain, config.rig, scales=_scales(config), restarts=1, gp_max_points=100
        )
        assert fitted.method == name
        prediction = fitted.predict(held)
        errors[name] = pose_errors(prediction.corrected, true_poses)["position_mm"]["rms"]  # type: ignore[index]
        if name == "kinematic+gp":
            assert prediction.uncertainty_mm is not None
            assert prediction.uncertainty_mm.shape == (1000,)
        else:
            assert prediction.uncertainty_mm is None
    assert errors["kinematic+gp"] < 0.8 * errors["kinematic"]


def test_auto_with_few_poses_picks_kinematic_and_says_why(
    config: RodfeedConfig, chain: Chain
) -> None:
    truth = GroundTruth.from_seed(config.rig, 2, structure="compliant")
    plan = plan_poses(12, chain, config.working_range, seed=0)
    fitted = fit_method(
        "auto",
        TeachingSet(plan, truth.teach(plan, np.random.default_rng(0))),
        chain,
        config.rig,
        scales=_scales(config),
    )
    assert fitted.method == "kinematic"
    assert fitted.choice["picked"] == "kinematic"
    assert str(AUTO_MIN_POSES) in str(fitted.choice["reason"])


@pytest.mark.parametrize("structure", ["geometric", "compliant"])
def test_auto_never_worse_than_paper_on_the_full_grid(
    config: RodfeedConfig, chain: Chain, grid: SectorGrid, structure: str
) -> None:
    truth = GroundTruth.from_seed(config.rig, 1, structure=structure)  # type: ignore[arg-type]
    sensors = _grid_sensors(grid, 0)
    teaching = TeachingSet(sensors, truth.teach(sensors, np.random.default_rng(2)))
    held = _held_out(1500, 21)
    true_poses = truth.pose(held)
    predictor = paper_scalar.PaperPredictor.build(
        paper.fit(teaching, chain, grid), chain, config.working_range
    )
    auto = fit_method(
        "auto", teaching, chain, config.rig, scales=_scales(config), restarts=1, gp_max_points=60
    )
    assert auto.choice["picked"] == auto.method
    results = evaluate(
        {
            "paper": lambda s: predictor.predict(s, config.compensation.paper).corrected,
            "auto": lambda s: auto.predict(s).corrected,
        },
        held,
        true_poses,
    )
    for key in ("rms", "max"):
        assert results["auto"]["position_mm"][key] <= results["paper"]["position_mm"][key]  # type: ignore[index]
        assert results["auto"]["orientation_deg"][key] <= results["paper"]["orientation_deg"][key]  # type: ignore[index]


def test_support_distance_and_refusal(config: RodfeedConfig, chain: Chain) -> None:
    taught = np.array([[100.0, 0.0, 10.0], [300.0, 200.0, -40.0], [0.0, -440.0, 90.0]])
    queries = np.array(
        [
            [100.0, 0.0, 10.0],  # on a taught pose
            [100.0, 300.0, 10.0],  # 3 grid steps of translation away
            [100.0, 0.0, 50.0],  # 4 grid steps of angle away
            [400.0, 440.0, 90.0],
        ]
    )
    distance = support_distance(taught, queries, _scales(config).support)
    np.testing.assert_allclose(distance[:3], [0.0, 3.0, 4.0])
    truth = GroundTruth.from_seed(config.rig, 0, structure="geometric")
    fitted = fit_method(
        "kinematic",
        TeachingSet(taught, truth.pose(taught)),
        chain,
        config.rig,
        scales=_scales(config),
    )
    prediction = fitted.predict(queries)
    np.testing.assert_allclose(prediction.support_distance, distance)
    np.testing.assert_allclose(fitted.support_distance(queries), distance)
    reasons = validity_reasons(prediction, max_support_distance=3.5)
    # Within 3.5 grid steps: answered; 4 steps (and the far corner) away: refused with 0x84.
    assert list(reasons) == [0, 0, 0x84, 0x84]
    assert Reason.NO_COMPENSATION == 0x84
    # The corrected pose is still computed: refusing is the caller's decision.
    assert np.all(np.isfinite(prediction.corrected))


@pytest.mark.parametrize("method", ["kinematic", "kinematic+gp"])
def test_round_trip_predictions_equal(config: RodfeedConfig, chain: Chain, method: str) -> None:
    truth = GroundTruth.from_seed(config.rig, 3, structure="compliant")
    sensors = _held_out(40, 5)
    teaching = TeachingSet(sensors, truth.teach(sensors, np.random.default_rng(1)))
    fitted = fit_method(
        method, teaching, chain, config.rig, scales=_scales(config), restarts=1, gp_max_points=100
    )
    again = KinematicGPModel.from_parameters(
        json.loads(json.dumps(fitted.to_parameters())), config.rig, _scales(config).support
    )
    queries = _held_out(300, 6)
    a, b = fitted.predict(queries), again.predict(queries)
    np.testing.assert_array_equal(a.corrected, b.corrected)
    np.testing.assert_array_equal(a.support_distance, b.support_distance)
    assert again.method == method


def test_orientation_is_continuous_through_zero_angle(config: RodfeedConfig, chain: Chain) -> None:
    truth = GroundTruth.from_seed(config.rig, 0, structure="compliant")
    sensors = _held_out(40, 9)
    teaching = TeachingSet(sensors, truth.teach(sensors, np.random.default_rng(0)))
    fitted = fit_method(
        "kinematic+gp",
        teaching,
        chain,
        config.rig,
        scales=_scales(config),
        restarts=1,
        gp_max_points=100,
    )
    queries = np.array([[200.0, 100.0, -1e-7], [200.0, 100.0, 0.0], [200.0, 100.0, 1e-7]])
    matrices = matrix_from_zyz_deg(fitted.predict(queries).corrected[:, 3:])
    assert rotation_angle_deg(matrices[0], matrices[2]) < 1e-5
    assert rotation_angle_deg(matrices[0], matrices[1]) < 1e-5


def test_pose_errors_on_known_differences(chain: Chain) -> None:
    sensors = _held_out(4, 3)
    truth = chain.poses(*sensors.T)
    predicted = truth.copy()
    predicted[:, 0] += np.array([1.0, -1.0, 2.0, 0.0])
    # Turn the last pose by 0.5° about world z, on the rotation group.
    turned = Rotation.from_euler("z", 0.5, degrees=True).as_matrix() @ matrix_from_zyz_deg(
        truth[3, 3:]
    )
    predicted[3, 3:] = zyz_deg_from_matrix(turned)
    errors = pose_errors(predicted, truth)
    position, orientation = errors["position_mm"], errors["orientation_deg"]
    assert isinstance(position, dict)
    assert isinstance(orientation, dict)
    assert position["max"] == pytest.approx(2.0)
    assert position["rms"] == pytest.approx(np.sqrt(6.0 / 4.0))
    assert position["axis"]["y"]["max_abs"] == pytest.approx(0.0, abs=1e-9)
    assert orientation["max"] == pytest.approx(0.5, abs=1e-9)
    predicted[0] = np.nan
    assert pose_errors(predicted, truth)["refused"] == 1


def test_point_errors_per_pose_with_refusals() -> None:
    truth = np.array([[0.0, 0, 0, 0, 90, 0], [10.0, 0, 0, 0, 90, 0]])
    predicted = truth.copy()
    predicted[0, :3] += [3.0, 4.0, 0.0]
    predicted[0, 4] += 2.0
    predicted[1] = np.nan
    position, angle = point_errors(predicted, truth)
    assert position[0] == pytest.approx(5.0)
    assert angle[0] == pytest.approx(2.0)
    assert np.isnan(position[1])
    assert np.isnan(angle[1])


def test_a_shared_fit_cache_changes_no_number(config: RodfeedConfig, chain: Chain) -> None:
    # `rodfeed evaluate` fits every method to one set with one identification and GP.
    truth = GroundTruth.from_seed(config.rig, 1, structure="compliant")
    plan = plan_poses(40, chain, config.working_range, seed=2)
    teaching = TeachingSet(plan, truth.teach(plan, np.random.default_rng(4)))
    cache = FitCache(teaching)
    steps: dict[str, list[str]] = {}
    for name in ("kinematic", "kinematic+gp", "kinematic+local", "auto"):
        alone = fit_method(name, teaching, chain, config.rig, scales=_scales(config), restarts=1)
        told: list[str] = []
        shared = fit_method(
            name,
            teaching,
            chain,
            config.rig,
            scales=_scales(config),
            restarts=1,
            cache=cache,
            step=told.append,
        )
        assert json.dumps(shared.to_parameters()) == json.dumps(alone.to_parameters())
        steps[name] = told
    assert cache.kinematic is not None
    assert len(cache.residuals) == 1
    # A progress bar still gets every step it was promised.
    assert [len(steps[n]) for n in ("kinematic", "kinematic+gp")] == [
        fit_steps(n, len(teaching)) for n in ("kinematic", "kinematic+gp")
    ]
    other = TeachingSet(plan.copy(), teaching.poses.copy())
    with pytest.raises(InputError, match="fit cache"):
        fit_method("kinematic", other, chain, config.rig, scales=_scales(config), cache=cache)
