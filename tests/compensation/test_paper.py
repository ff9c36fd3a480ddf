"""Method §5–6: the paper's compensation, its properties and its singular cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation import paper, paper_scalar
from compensation.errors import Reason
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.rotations import angle_diff_deg, matrix_from_zyz_deg, rotation_angle_deg
from compensation.teaching import TeachingSet
from config import RodfeedConfig
from config.schema import Exclusion, Interval, PaperWeights
from tests.support.rig import PoseError, make_teaching, random_sensors, rigid_error

DEFAULT = PaperWeights()


@pytest.fixture(scope="module")
def truth():  # type: ignore[no-untyped-def]
    return rigid_error()


@pytest.fixture(scope="module")
def exact_model(chain: Chain, grid: SectorGrid, truth) -> paper.PaperModel:  # type: ignore[no-untyped-def]
    """Teaching exactly on the nodes: every line is a pure rigid motion."""
    return paper.fit(make_teaching(chain, grid, truth, jitter=(0.0, 0.0)), chain, grid)


@pytest.fixture(scope="module")
def model(chain: Chain, grid: SectorGrid, truth) -> paper.PaperModel:  # type: ignore[no-untyped-def]
    return paper.fit(make_teaching(chain, grid, truth), chain, grid)


def run(
    model: paper.PaperModel,
    chain: Chain,
    config: RodfeedConfig,
    queries: list[list[float]],
    params: PaperWeights = DEFAULT,
) -> paper.PaperPrediction:
    return paper_scalar.predict(model, chain, config.working_range, params, np.array(queries))


def fit_untaught_at(
    chain: Chain, grid: SectorGrid, truth: PoseError, node: tuple[float, float]
) -> paper.PaperModel:
    """A model of teaching on every line but the one at `node` (H, θ)."""
    return paper.fit(make_teaching(chain, grid, truth, skip={node}), chain, grid)


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    position = float(np.linalg.norm(a[:3] - b[:3]))
    angle = float(rotation_angle_deg(matrix_from_zyz_deg(a[3:]), matrix_from_zyz_deg(b[3:])))
    return position, angle


def test_every_line_is_fitted(model: paper.PaperModel) -> None:
    assert len(model.lines) == 95
    assert all(fit.points == 4 for fit in model.lines.values())


@settings(max_examples=40, deadline=None)
@given(k=st.integers(0, 4), j=st.integers(0, 18), translation=st.floats(-440, 440))
def test_rigid_motion_is_recovered_exactly_on_its_line(
    exact_model: paper.PaperModel,
    chain: Chain,
    config: RodfeedConfig,
    truth,  # type: ignore[no-untyped-def]
    k: int,
    j: int,
    translation: float,
) -> None:
    h, t = 100.0 * k, -90.0 + 10.0 * j
    result = run(exact_model, chain, config, [[h, translation, t]])
    expected = truth(np.array([[h, translation, t]]), chain.poses(h, translation, t)[None])[0]
    assert result.on_line[0, 0] == h
    np.testing.assert_allclose(result.corrected[0, :3], expected[:3], atol=1e-8)
    np.testing.assert_allclose(
        angle_diff_deg(result.corrected[0, 3:], expected[3:]), 0.0, atol=1e-8
    )


def test_near_a_node_the_line_fit_applies_to_the_own_pose(
    model: paper.PaperModel,
    chain: Chain,
    config: RodfeedConfig,
    truth,  # type: ignore[no-untyped-def]
) -> None:
    q = [[201.2, 150.0, 29.7]]
    result = run(model, chain, config, q)
    assert result.on_line[0].tolist() == [200.0, 30.0]
    expected = truth(np.array(q), chain.poses(*q[0])[None])[0]
    position, angle = pose_error(result.corrected[0], expected)
    assert position < 0.05
    assert angle < 0.05


def test_paper_worked_example_distances(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = run(model, chain, config, [[183.03, 280.51, 17.05]])
    np.testing.assert_allclose(result.weights.distance[0], [84.3, 89.9, 38.4, 22.3], atol=0.07)
    assert result.vertex_nodes[0].tolist() == [[100, 20], [100, 10], [200, 10], [200, 20]]
    np.testing.assert_allclose(result.sector[0], [100, 200, 10, 20])


def test_constant_error_is_reproduced_everywhere(
    chain: Chain, grid: SectorGrid, config: RodfeedConfig
) -> None:
    shift = np.array([5.0, 12.0, -3.0, 0.2, 0.5, -0.3])

    def constant(sensors: np.ndarray, poses: np.ndarray) -> np.ndarray:
        return poses + shift

    model = paper.fit(make_teaching(chain, grid, constant, jitter=(0.0, 0.0)), chain, grid)
    q = random_sensors(300, np.random.default_rng(5))
    result = paper_scalar.predict(model, chain, config.working_range, DEFAULT, q)
    assert result.answered.all()
    np.testing.assert_allclose(
        result.corrected[:, :3] - result.theoretical[:, :3], np.tile(shift[:3], (300, 1)), atol=1e-8
    )


@settings(max_examples=60, deadline=None)
@given(
    h=st.floats(0.5, 399.5),
    translation=st.floats(-440, 440),
    t=st.floats(-89.5, 89.5),
    eta1=st.floats(0, 1),
    omega=st.floats(0.2, 4),
    tau=st.floats(1, 3),
)
def test_weights_are_a_partition_of_unity(
    model: paper.PaperModel,
    chain: Chain,
    config: RodfeedConfig,
    h: float,
    translation: float,
    t: float,
    eta1: float,
    omega: float,
    tau: float,
) -> None:
    params = PaperWeights(eta1=eta1, eta2=1 - eta1, omega=omega, tau=tau)
    result = run(model, chain, config, [[h, translation, t]], params)
    assert result.answered[0]
    if not np.isnan(result.on_line[0, 0]):
        return
    w = result.weights
    for name in ("distance_weight", "direction_weight", "weight"):
        values = getattr(w, name)[0]
        assert np.all(values >= 0), name
        assert np.all(values <= 1), name
        assert values.sum() == pytest.approx(1.0), name


def test_eta_one_zero_is_inverse_distance_weighting(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = run(model, chain, config, [[183.03, 280.51, 17.05]], PaperWeights(eta1=1.0, eta2=0.0))
    d = result.weights.distance[0]
    np.testing.assert_allclose(result.weights.weight[0], (1 / d) / np.sum(1 / d), atol=1e-12)
    delta = np.einsum("i,ij->j", result.weights.weight[0], result.vertex_error[0])
    np.testing.assert_allclose(
        result.corrected[0, :3] - result.theoretical[0, :3], delta[:3], atol=1e-9
    )


def test_direction_weights_follow_eq_26_and_32(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    h, translation, t = 183.03, 280.51, 17.05
    result = run(model, chain, config, [[h, translation, t]], PaperWeights(eta1=0.0, eta2=1.0))
    r = abs(translation)
    p = np.array([r * np.radians(t), h])
    p0 = np.array([r * np.radians(15.0), 150.0])
    vertices = [(100, 20), (100, 10), (200, 10), (200, 20)]
    gammas = []
    for vh, vt in vertices:
        pi = np.array([r * np.radians(vt), vh])
        a, b, c = np.linalg.norm(p - pi), np.linalg.norm(p - p0), np.linalg.norm(p0 - pi)
        cos_beta = (a**2 + b**2 - c**2) / (2 * a * b)
        gammas.append(1 / (1 + cos_beta))
    g = np.array(gammas)
    np.testing.assert_allclose(result.weights.weight[0], g / g.sum(), atol=1e-12)


def test_batch_equals_single(model: paper.PaperModel, chain: Chain, config: RodfeedConfig) -> None:
    rng = np.random.default_rng(11)
    q = np.column_stack(
        [rng.uniform(-20, 420, 200), rng.uniform(-460, 460, 200), rng.uniform(-95, 95, 200)]
    )
    q[:20, 0] = np.repeat(np.arange(0, 401, 100), 4)  # some on lines
    q[:20, 2] = 10.0
    batch = paper_scalar.predict(model, chain, config.working_range, DEFAULT, q)
    assert (batch.reason == Reason.OUT_OF_RANGE).any()
    assert batch.answered.any()
    for i, row in enumerate(q):
        single = paper_scalar.predict(model, chain, config.working_range, DEFAULT, row[None])
        assert single.reason[0] == batch.reason[i]
        # A single query takes the scalar path (compensation.paper_scalar): the same
        # formulas in another order of rounding, equal to 1e-9 (tests/compensation/test_scalar.py).
        np.testing.assert_allclose(single.corrected[0], batch.corrected[i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            single.weights.weight[0], batch.weights.weight[i], rtol=0, atol=1e-9
        )


def test_angles_near_180_do_not_wrap(chain: Chain, grid: SectorGrid, config: RodfeedConfig) -> None:
    """For θ < 0, A is near ±180°; taught values on either side must average to a small error."""

    def robot_writes_a_both_ways(sensors: np.ndarray, poses: np.ndarray) -> np.ndarray:
        out = poses.copy()
        out[:, 4] += 0.4
        negative = sensors[:, 2] < -0.5
        # The robot reports A as +179.9 or −179.9 alternately: both 0.1° from 180°.
        sign = np.where(np.arange(len(out)) % 2 == 0, 1.0, -1.0)
        out[negative, 3] = sign[negative] * 179.9
        return out

    model = paper.fit(make_teaching(chain, grid, robot_writes_a_both_ways), chain, grid)
    result = run(model, chain, config, [[150.0, 200.0, -45.0], [100.0, 220.0, -30.0]])
    assert result.answered.all()
    for i in range(2):
        assert abs(float(angle_diff_deg(result.corrected[i, 3], 180.0))) < 0.11
        assert result.corrected[i, 3] <= -179.0 or result.corrected[i, 3] >= 179.0
        # The Euler-point fit of a jittered line is not exact; a wrap would be off by 360°.
        assert float(
            angle_diff_deg(result.corrected[i, 4], result.theoretical[i, 4])
        ) == pytest.approx(0.4, abs=0.05)
    assert np.abs(result.vertex_error[0, :, 3]).max() < 0.11


def test_corrections_are_continuous_across_theta_zero(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig, truth
) -> None:  # type: ignore[no-untyped-def]
    q = np.column_stack([np.full(61, 150.0), np.full(61, 200.0), np.linspace(-3, 3, 61)])
    result = paper_scalar.predict(model, chain, config.working_range, DEFAULT, q)
    expected = truth(q, chain.poses(*q.T))
    np.testing.assert_array_less(
        np.linalg.norm(result.corrected[:, :3] - expected[:, :3], axis=1), 0.4
    )
    rotations = matrix_from_zyz_deg(result.corrected[:, 3:])
    # θ moves 0.1° per step; the corrected orientation must follow without jumps, even
    # where Z-Y-Z is singular (B = 180° at θ = 0).
    np.testing.assert_array_less(rotation_angle_deg(rotations[1:], rotations[:-1]), 0.13)


def test_orientation_is_accurate_away_from_the_singularity(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig, truth
) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(2)
    q = np.column_stack(
        [
            rng.uniform(0, 400, 200),
            rng.uniform(-440, 440, 200),
            rng.choice([-1, 1], 200) * rng.uniform(15, 85, 200),
        ]
    )
    result = paper_scalar.predict(model, chain, config.working_range, DEFAULT, q)
    expected = truth(q, chain.poses(*q.T))
    for got, want in zip(result.corrected, expected, strict=True):
        position, angle = pose_error(got, want)
        assert position < 0.6
        assert angle < 0.1


# --- singular cases (method §6) ---------------------------------------------------------


def test_weights_on_a_vertex() -> None:
    point = np.array([[10.0, 100.0]])
    vertices = np.array([[[10.0, 100.0], [0.0, 100.0], [0.0, 200.0], [10.0, 200.0]]])
    w = paper.weights(point, vertices, np.array([[5.0, 150.0]]), DEFAULT)
    np.testing.assert_array_equal(w.weight[0], [1.0, 0.0, 0.0, 0.0])


def test_query_on_a_vertex_gets_that_vertex_error(
    config: RodfeedConfig, chain: Chain, truth
) -> None:  # type: ignore[no-untyped-def]
    sectors = config.sectors.model_copy(update={"on_line_height_mm": 0.0, "on_line_angle_deg": 0.0})
    grid = SectorGrid.from_config(sectors, config.working_range)
    model = paper.fit(make_teaching(chain, grid, truth, jitter=(0.0, 0.0)), chain, grid)
    vertex = run(model, chain, config, [[200.0, 300.0, 20.0]])
    assert vertex.on_line[0].tolist() == [200.0, 20.0]
    expected = truth(np.array([[200.0, 300.0, 20.0]]), chain.poses(200.0, 300.0, 20.0)[None])[0]
    np.testing.assert_allclose(vertex.corrected[0, :3], expected[:3], atol=1e-8)
    # Approaching it from inside a sector, the distance weight goes to the vertex; the
    # paper's direction weight has no limit there, so η = (1, 0) shows the continuity.
    near = run(
        model, chain, config, [[200.0 + 1e-7, 300.0, 20.0 + 1e-7]], PaperWeights(eta1=1.0, eta2=0.0)
    )
    assert np.isnan(near.on_line[0, 0])
    assert near.weights.weight[0].max() > 0.999999
    np.testing.assert_allclose(near.corrected[0, :3], vertex.corrected[0, :3], atol=1e-4)


def test_query_at_the_centre_has_uniform_direction_weights(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = run(model, chain, config, [[150.0, 300.0, 15.0]])
    np.testing.assert_allclose(result.weights.direction_weight[0], 0.25)
    np.testing.assert_allclose(result.weights.weight[0], 0.25)


def test_query_on_the_segment_to_a_vertex(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    """τ + cos β = 0: on the segment P0–P4 the direction weight goes to P4 (its limit)."""
    r = 300.0
    u0, v0 = r * np.radians(15.0), 150.0
    u4, v4 = r * np.radians(20.0), 200.0
    s = 0.4
    u, v = u0 + s * (u4 - u0), v0 + s * (v4 - v0)
    result = run(model, chain, config, [[v, r, np.degrees(u / r)]])
    np.testing.assert_allclose(result.weights.direction_weight[0], [0, 0, 0, 1], atol=1e-9)
    slightly_off = run(model, chain, config, [[v + 1e-4, r, np.degrees(u / r)]])
    assert slightly_off.weights.direction_weight[0, 3] > 0.99


def test_zero_slice_radius(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig, truth
) -> None:  # type: ignore[no-untyped-def]
    result = run(model, chain, config, [[130.0, 0.0, 13.0], [150.0, 0.0, 17.0]])
    assert result.answered.all()
    for i in range(2):
        w = result.weights.weight[i]
        assert w.sum() == pytest.approx(1.0)
        # The θ direction collapsed: vertices at the same height weigh the same.
        assert w[0] == pytest.approx(w[1])
        assert w[2] == pytest.approx(w[3])
    np.testing.assert_allclose(result.weights.weight[1], 0.25)
    expected = truth(np.array([[130.0, 0.0, 13.0]]), chain.poses(130.0, 0.0, 13.0)[None])[0]
    assert pose_error(result.corrected[0], expected)[0] < 1.0


def test_outer_edges_and_corners_are_answered(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = run(
        model,
        chain,
        config,
        [[400.0, 440.0, 90.0], [0.0, -440.0, -90.0], [400.0, 100.0, 45.0], [250.0, 100.0, 90.0]],
    )
    assert result.answered.all()
    np.testing.assert_allclose(result.sector[2], [300, 400, 40, 50])
    np.testing.assert_allclose(result.sector[3], [200, 300, 80, 90])


def test_sector_with_an_untaught_line_is_refused(
    chain: Chain, grid: SectorGrid, config: RodfeedConfig, truth
) -> None:  # type: ignore[no-untyped-def]
    model = fit_untaught_at(chain, grid, truth, (200.0, 20.0))
    result = run(
        model,
        chain,
        config,
        [
            [150.0, 100.0, 15.0],  # sector 100–200, 10–20: P4 missing
            [250.0, 100.0, 25.0],  # sector 200–300, 20–30: P2 missing
            [200.0, 100.0, 20.0],  # on the untaught node itself
            [150.0, 100.0, 5.0],  # an untouched sector
            [200.5, 100.0, 15.0],  # on the edge H = 200: both sides miss (200, 20)
            [100.0, 100.0, 25.0],  # on the edge H = 100 between two complete sectors? no: (200,20)
        ],
    )
    assert result.reason[:5].tolist() == [Reason.NO_COMPENSATION] * 3 + [0, Reason.NO_COMPENSATION]
    assert "never taught" in (result.message[0] or "")
    assert np.isnan(result.corrected[0]).all()


def test_edge_query_prefers_the_taught_side(
    chain: Chain, grid: SectorGrid, config: RodfeedConfig, truth
) -> None:  # type: ignore[no-untyped-def]
    # Remove a line of the upper sector only: (300, 10). A query on H = 200 edge with θ = 15
    # belongs to the lower sector (100–200) or the upper (200–300); the upper misses (300, 10).
    model = fit_untaught_at(chain, grid, truth, (300.0, 10.0))
    result = run(
        model, chain, config, [[200.0, 100.0, 15.0], [201.0, 100.0, 15.0], [199.0, 100.0, 15.0]]
    )
    assert result.answered.all()
    for i in range(3):
        np.testing.assert_allclose(result.sector[i], [100, 200, 10, 20])


def test_out_of_range_and_exclusions_are_refused(
    model: paper.PaperModel, chain: Chain, config: RodfeedConfig
) -> None:
    working = config.working_range.model_copy(
        update={
            "exclusions": (
                Exclusion(
                    name="hoses",
                    height_mm=Interval(min=0, max=50),
                    angle_deg=Interval(min=-90, max=-80),
                ),
            )
        }
    )
    q = np.array([[401.0, 0, 0], [0, -441.0, 0], [0, 0, 90.5], [np.nan, 0, 0], [20, 0, -85]])
    result = paper_scalar.predict(model, chain, working, DEFAULT, q)
    assert result.reason.tolist() == [Reason.OUT_OF_RANGE] * 5
    assert "hoses" in (result.message[4] or "")
    assert np.isnan(result.corrected).all()


def test_teaching_set_shape_is_checked() -> None:
    with pytest.raises(ValueError, match="must be"):
        TeachingSet(np.zeros((3, 3)), np.zeros((2, 6)))
