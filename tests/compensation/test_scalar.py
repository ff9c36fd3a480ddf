"""The one-query path on floats (compensation.scalar, paper_scalar,
fitted_scalar) gives what the vectorised path gives, to 1e-9, for every method."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation import paper, paper_scalar
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.fitted_scalar import predict_one as fitted_one
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.methods import KinematicGPModel, RigScales
from compensation.paper_scalar import predict_one as paper_one
from compensation.planning import plan_poses
from compensation.registry import fit_method
from compensation.scalar import ScalarChain
from compensation.teaching import TeachingSet
from config import RodfeedConfig
from config.schema import PaperWeights
from drivers.sim.truth import GroundTruth
from tests.support.rig import WORKING_HIGH, WORKING_LOW, make_teaching, rigid_error

TOL = 1e-9
PAPER_FIELDS = ("theoretical", "corrected", "sector", "on_line", "vertex_nodes", "vertex_error")
WEIGHT_FIELDS = ("distance", "distance_weight", "direction_weight", "weight")
FITTED_FIELDS = (
    "theoretical",
    "corrected",
    "support_distance",
    "uncertainty_mm",
    "uncertainty_deg",
)


def axis(low: float, high: float, nodes: tuple[float, ...]) -> st.SearchStrategy[float]:
    """Anywhere in [low, high], and often exactly on a grid node or a range end, where
    the singular and edge cases are (θ = 0 is the Euler singularity)."""
    return st.one_of(st.floats(low, high), st.sampled_from((low, high, *nodes)))


query = st.tuples(
    axis(WORKING_LOW[0], WORKING_HIGH[0], (100.0, 200.0, 300.0)),
    axis(WORKING_LOW[1], WORKING_HIGH[1], (0.0, -110.0, 220.0)),
    axis(WORKING_LOW[2], WORKING_HIGH[2], (0.0, 10.0, -20.0, 45.0)),
)
queries = st.lists(query, min_size=2, max_size=6)


def assert_same(one: object, batch: object, i: int, fields: tuple[str, ...]) -> None:
    for name in fields:
        a, b = getattr(one, name), getattr(batch, name)
        if a is None or b is None:
            assert a is None, name
            assert b is None, name
            continue
        np.testing.assert_allclose(a[0], b[i], rtol=0, atol=TOL, err_msg=name)


@pytest.fixture(scope="module")
def paper_predictor(
    chain: Chain, grid: SectorGrid, config: RodfeedConfig
) -> paper_scalar.PaperPredictor:
    model = paper.fit(make_teaching(chain, grid, rigid_error()), chain, grid)
    return paper_scalar.PaperPredictor.build(model, chain, config.working_range)


@settings(max_examples=300, deadline=None)
@given(queries, st.floats(0.0, 1.0))
def test_paper_one_query_equals_the_batch(
    paper_predictor: paper_scalar.PaperPredictor, q: list[tuple[float, float, float]], eta1: float
) -> None:
    params = PaperWeights(eta1=eta1, eta2=1.0 - eta1)
    batch = paper_predictor.predict(np.array(q), params)
    for i, row in enumerate(q):
        one = paper_predictor.predict(np.array([row]), params)
        assert one.reason[0] == batch.reason[i]
        assert one.message[0] == batch.message[i]
        assert_same(one, batch, i, PAPER_FIELDS)
        assert_same(one.weights, batch.weights, i, WEIGHT_FIELDS)


def test_paper_one_query_takes_the_scalar_path(
    paper_predictor: paper_scalar.PaperPredictor, config: RodfeedConfig
) -> None:
    # Not a vacuous comparison: the common cases (interior, on a line, θ = 0) are done
    # on floats; only the rare ones fall back.
    tables, weights = paper_predictor.scalar_tables, config.compensation.paper
    for q in ((183.03, 280.51, 17.05), (200.0, 100.0, 20.0), (150.0, -300.0, 0.0)):
        assert paper_one(paper_predictor, tables, q, weights) is not None
    assert paper_one(paper_predictor, tables, (405.0, 0.0, 0.0), weights) is None  # refused


def fitted_for(method: str, config: RodfeedConfig, chain: Chain) -> KinematicGPPredictor:
    truth = GroundTruth.from_seed(config.rig, 1, structure="compliant")
    sensors = plan_poses(48, chain, config.working_range, seed=1)
    teaching = TeachingSet(sensors, truth.teach(sensors, np.random.default_rng(0)))
    scales = RigScales.from_config(config.compensation)
    fitted = fit_method(method, teaching, chain, config.rig, scales=scales)
    c = config.compensation
    return KinematicGPPredictor(
        fitted, chain, config.working_range, c.max_support_distance, c.max_std_mm, c.max_std_deg
    )


@pytest.fixture(scope="module", params=["kinematic", "kinematic+gp", "auto"])
def fitted_predictor(
    request: pytest.FixtureRequest, config: RodfeedConfig, chain: Chain
) -> KinematicGPPredictor:
    return fitted_for(request.param, config, chain)


@settings(max_examples=150, deadline=None)
@given(queries)
def test_fitted_one_query_equals_the_batch(
    fitted_predictor: KinematicGPPredictor, q: list[tuple[float, float, float]]
) -> None:
    batch = fitted_predictor.predict(np.array(q))
    for i, row in enumerate(q):
        one = fitted_predictor.predict(np.array([row]))
        assert one.reason[0] == batch.reason[i]
        assert one.message[0] == batch.message[i]
        if not one.reason[0]:
            assert_same(one, batch, i, FITTED_FIELDS)


def test_fitted_one_query_takes_the_scalar_path(fitted_predictor: KinematicGPPredictor) -> None:
    tables = fitted_predictor.scalar_tables
    assert fitted_one(fitted_predictor, tables, (150.0, 120.0, 25.0)) is not None
    assert fitted_one(fitted_predictor, tables, (150.0, 120.0, 95.0)) is None  # refused


def test_a_residual_without_its_orientation_group(config: RodfeedConfig, chain: Chain) -> None:
    """No orientation GP (NaN std, as `auto` may keep it): on floats as in the batch."""
    fitted = fitted_for("kinematic+gp", config, chain).fitted
    assert fitted.residual is not None
    residual = type(fitted.residual)(
        fitted.residual.sensors, fitted.residual.input_scale, fitted.residual.position, None
    )
    stripped = KinematicGPModel(
        fitted.method, fitted.kinematic, residual, fitted.support, fitted.support_scale
    )
    predictor = KinematicGPPredictor(stripped, chain, config.working_range, 5.0, 1.0, 0.5)
    q = np.array([[150.0, 120.0, 25.0], [50.0, -300.0, 0.0]])
    batch = predictor.predict(q)
    for i in range(2):
        one = predictor.predict(q[i : i + 1])
        assert one.uncertainty_deg is not None
        assert np.isnan(one.uncertainty_deg[0])
        assert_same(one, batch, i, FITTED_FIELDS[:4])


@settings(max_examples=200, deadline=None)
@given(query)
def test_scalar_chain_equals_the_chain(chain: Chain, q: tuple[float, float, float]) -> None:
    np.testing.assert_allclose(
        ScalarChain.from_chain(chain).pose(*q), chain.poses(*q), rtol=0, atol=TOL
    )
