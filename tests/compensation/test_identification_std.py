"""What the taught poses leave uncertain in the identified rig
(`compensation.uncertainty`): its std grows where the model extrapolates, scales with
the teaching noise, is tabulated conservatively, is the same on the one-query path, is
kept in the model file, and refuses (0x84) where the support is thin."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation.errors import InputError, Reason
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.identification import KinematicModel, identify
from compensation.kinematics import Chain
from compensation.methods import KinematicGPModel, RigScales
from compensation.registry import fit_method
from compensation.teaching import TeachingSet
from compensation.uncertainty import StdLattice, position_std_mm
from config import RodfeedConfig
from drivers.sim.truth import GroundTruth
from tests.support.rig import WORKING_HIGH, WORKING_LOW, paper_sector_sensors

# The paper's layout: one sector, 16 poses (H 100/200 mm, θ 10/20°, four L).
SECTOR = paper_sector_sensors()
INSIDE = (150.0, 165.0, 15.0)
FAR = (400.0, -440.0, -90.0)
NOISE_MM = 0.3  # per axis, on positions only


def noisy_sector(config: RodfeedConfig, sigma_mm: float, seed: int = 0) -> TeachingSet:
    truth = GroundTruth.from_seed(config.rig, 1, structure="geometric")
    poses = truth.pose(SECTOR)
    poses[:, :3] += np.random.default_rng(seed).normal(0.0, sigma_mm, (len(SECTOR), 3))
    return TeachingSet(SECTOR, poses)


@pytest.fixture(scope="module")
def sector_model(config: RodfeedConfig) -> KinematicModel:
    c = config.compensation
    return identify(
        noisy_sector(config, NOISE_MM), config.rig, mm_per_deg=c.identification_mm_per_deg
    )


@pytest.fixture(scope="module")
def sector_lattice(config: RodfeedConfig, sector_model: KinematicModel) -> StdLattice:
    scale = np.array(config.compensation.support_scale.as_tuple())
    lattice = StdLattice.build(sector_model, config.working_range, scale)
    assert lattice is not None
    return lattice


def test_the_std_is_small_among_the_taught_poses_and_grows_away(
    sector_model: KinematicModel,
) -> None:
    std = position_std_mm(sector_model, np.array([INSIDE, FAR]))
    assert std is not None
    assert std[0] < NOISE_MM * np.sqrt(3)  # averaged over 16 poses: below one pose's noise
    assert std[1] > 10 * std[0]
    # Leaving the sector along θ, step by step: ever more uncertain.
    line = np.array([(150.0, 165.0, t) for t in (15.0, 30.0, 50.0, 70.0, 90.0)])
    along = position_std_mm(sector_model, line)
    assert along is not None
    assert np.all(np.diff(along) > 0)


def test_the_std_scales_with_the_teaching_noise(config: RodfeedConfig) -> None:
    c = config.compensation
    q = np.array([INSIDE, FAR, (250.0, 300.0, 40.0)])
    stds = []
    for sigma in (0.2, 0.4):
        kin = identify(
            noisy_sector(config, sigma, seed=3), config.rig, mm_per_deg=c.identification_mm_per_deg
        )
        std = position_std_mm(kin, q)
        assert std is not None
        stds.append(std)
    ratio = stds[1] / stds[0]
    assert np.all((ratio > 1.5) & (ratio < 2.5))  # twice the noise, about twice the std


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(
        *(
            st.floats(lo, hi, allow_nan=False)
            for lo, hi in zip(WORKING_LOW, WORKING_HIGH, strict=True)
        )
    )
)
def test_the_lattice_is_conservative_and_the_same_on_floats(
    sector_model: KinematicModel, sector_lattice: StdLattice, q: tuple[float, float, float]
) -> None:
    pointwise = position_std_mm(sector_model, np.array([q]))
    assert pointwise is not None
    tabulated = sector_lattice.std_mm(np.array([q]))[0]
    assert tabulated >= 0.98 * pointwise[0]  # the cell's corners bound it (smooth std)
    assert sector_lattice.std_one_mm(*q) == tabulated


def test_a_bad_variance_share_is_refused(
    config: RodfeedConfig, sector_model: KinematicModel
) -> None:
    scale = np.array(config.compensation.support_scale.as_tuple())
    for share in (-0.1, 1.5, float("nan")):
        with pytest.raises(InputError):
            StdLattice.build(sector_model, config.working_range, scale, variance_share=share)


def sector_predictor(
    config: RodfeedConfig, chain: Chain, fitted: KinematicGPModel
) -> KinematicGPPredictor:
    c = config.compensation
    return KinematicGPPredictor(
        fitted, chain, config.working_range, c.max_support_distance, c.max_std_mm, c.max_std_deg
    )


@pytest.fixture(scope="module")
def sector_fitted(config: RodfeedConfig, chain: Chain) -> KinematicGPModel:
    fitted = fit_method(
        "kinematic",
        noisy_sector(config, 0.7),
        chain,
        config.rig,
        scales=RigScales.from_config(config.compensation),
    )
    assert isinstance(fitted, KinematicGPModel)
    return fitted


def test_refused_where_the_support_is_thin(
    config: RodfeedConfig, chain: Chain, sector_fitted: KinematicGPModel
) -> None:
    predictor = sector_predictor(config, chain, sector_fitted)
    # Three support steps from the sector: the support distance allows it, the std not.
    near, beyond = (150.0, 165.0, 15.0), (150.0, 165.0, 50.0)
    answer = predictor.predict(np.array([near, beyond]))
    assert answer.reason.tolist() == [0, int(Reason.NO_COMPENSATION)]
    assert answer.support_distance[1] <= config.compensation.max_support_distance
    assert "predictive std" in str(answer.message[1])
    assert answer.uncertainty_mm is not None
    assert answer.uncertainty_mm[0] <= config.compensation.max_std_mm < answer.uncertainty_mm[1]
    # The feed's one-query path refuses the same way.
    one = predictor.predict(np.array([beyond]))
    assert one.reason[0] == Reason.NO_COMPENSATION
    assert one.message[0] == answer.message[1]
    detail = predictor.predict(np.array([near])).detail(0, float)
    assert detail["std_mm"] == pytest.approx(answer.uncertainty_mm[0], rel=1e-12)


def test_the_covariance_survives_the_model_file(
    config: RodfeedConfig, chain: Chain, sector_fitted: KinematicGPModel
) -> None:
    scale = np.array(config.compensation.support_scale.as_tuple())
    document = json.loads(json.dumps(sector_fitted.to_parameters()))
    again = KinematicGPModel.from_parameters(document, config.rig, scale)
    assert again.kinematic.covariance is not None
    assert sector_fitted.kinematic.covariance is not None
    np.testing.assert_array_equal(again.kinematic.covariance, sector_fitted.kinematic.covariance)
    q = np.array([INSIDE, FAR, (150.0, 165.0, 35.0)])
    first = sector_predictor(config, chain, sector_fitted).predict(q)
    second = sector_predictor(config, chain, again).predict(q)
    assert first.reason.tolist() == second.reason.tolist()
    assert first.uncertainty_mm is not None
    assert second.uncertainty_mm is not None
    np.testing.assert_array_equal(first.uncertainty_mm, second.uncertainty_mm)


def test_a_model_without_a_covariance_is_refused_for_want_of_a_std(
    config: RodfeedConfig, chain: Chain, sector_fitted: KinematicGPModel
) -> None:
    # Parameters of before the identification had a covariance: no std, so nothing bounds
    # the error: refused everywhere (the model file reader refuses such a file on load).
    scale = np.array(config.compensation.support_scale.as_tuple())
    document = json.loads(json.dumps(sector_fitted.to_parameters()))
    del document["kinematic"]["covariance"]
    old = KinematicGPModel.from_parameters(document, config.rig, scale)
    predictor = sector_predictor(config, chain, old)
    assert predictor.identification_std is None
    for queries in (np.array([INSIDE]), np.array([INSIDE, (150.0, 165.0, 35.0)])):
        answer = predictor.predict(queries)  # the one-query path and the batch
        assert set(answer.reason.tolist()) == {Reason.NO_COMPENSATION}
        assert "std of the correction is not known" in str(answer.message[0])


def damaged(covariance: list[list[float]], how: str) -> object:
    c = np.array(covariance)
    if how == "asymmetric":
        c[0, 1] += 1.0
        return c.tolist()
    if how == "negative":
        return (-c).tolist()
    if how == "shape":
        return c[:-1].tolist()
    if how == "nan":
        c[0, 0] = np.nan
        return c.tolist()
    if how == "huge":
        return (c * 1e12 + 1e12).tolist()
    return "not a matrix"


@pytest.mark.parametrize("how", ["asymmetric", "negative", "shape", "nan", "huge", "text"])
def test_a_damaged_covariance_is_refused_on_load(
    config: RodfeedConfig, sector_fitted: KinematicGPModel, how: str
) -> None:
    scale = np.array(config.compensation.support_scale.as_tuple())
    document = json.loads(json.dumps(sector_fitted.to_parameters()))
    document["kinematic"]["covariance"] = damaged(document["kinematic"]["covariance"], how)
    with pytest.raises(InputError, match="covariance"):
        KinematicGPModel.from_parameters(document, config.rig, scale)
