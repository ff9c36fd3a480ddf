"""Method §3: the chain from the parameter table, the paper's numbers, the orientation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from compensation.kinematics import Chain
from compensation.rotations import angle_diff_deg, matrix_from_zyz_deg, rotation_angle_deg
from config import RodfeedConfig

heights = st.floats(0, 400)
translations = st.floats(-440, 440)
thetas = st.floats(-90, 90)


@pytest.mark.parametrize(
    ("h", "tr", "t", "x", "z"),
    [(100.02, -110.7, 20.04, -1.445, 916.25), (199.82, 439.9, 19.84, 517.44, 1202.9)],
)
def test_paper_table_4_positions(
    chain: Chain, h: float, tr: float, t: float, x: float, z: float
) -> None:
    pose = chain.poses(h, tr, t)
    assert pose[0] == pytest.approx(x, abs=2e-3)
    assert pose[1] == pytest.approx(1345.0)
    assert pose[2] == pytest.approx(z, abs=0.06)


@given(heights, translations, thetas)
def test_chain_equals_the_corrected_closed_form(
    chain: Chain, h: float, tr: float, t: float
) -> None:
    j = np.radians(-t)
    x = 260 * np.sin(j) + (204 + tr) * np.cos(j)
    z = 260 * np.cos(j) + 540 + h - (204 + tr) * np.sin(j)
    np.testing.assert_allclose(chain.poses(h, tr, t)[:3], [x, 1345.0, z], atol=1e-9)


def test_orientation_cases_of_eq_7_to_9_with_measured_mounting(chain: Chain) -> None:
    np.testing.assert_allclose(
        chain.poses(100.02, -110.7, 20.04)[3:], [0.0, 159.96, -90.0], atol=1e-9
    )
    np.testing.assert_allclose(chain.poses(100, 0, -35.0)[3:], [-180.0, 145.0, 90.0], atol=1e-9)
    np.testing.assert_allclose(chain.poses(100, 0, 0.0)[3:], [0.0, 180.0, -90.0], atol=1e-9)


def test_paper_cases_with_c0_plus_90(config: RodfeedConfig) -> None:
    rig = config.rig.model_copy(update={"gripper_c0_deg": 90.0})
    chain = Chain.from_config(rig)
    np.testing.assert_allclose(chain.poses(0, 0, 30.0)[3:], [0.0, 150.0, 90.0], atol=1e-9)
    np.testing.assert_allclose(chain.poses(0, 0, -30.0)[3:], [-180.0, 150.0, -90.0], atol=1e-9)
    # θ = 0: the paper writes (−90, 180, 0); the same rotation, split continuously.
    at_zero = chain.poses(0, 0, 0.0)[3:]
    paper = np.array([-90.0, 180.0, 0.0])
    assert float(
        rotation_angle_deg(matrix_from_zyz_deg(at_zero), matrix_from_zyz_deg(paper))
    ) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(at_zero, [0.0, 180.0, 90.0], atol=1e-9)


@given(thetas)
def test_orientation_is_one_rotation(chain: Chain, t: float) -> None:
    expected = (
        Rotation.from_euler("y", -t, degrees=True)
        * Rotation.from_euler("y", 180, degrees=True)
        * Rotation.from_euler("z", -90, degrees=True)
    ).as_matrix()
    got = matrix_from_zyz_deg(chain.poses(0, 0, t)[3:])
    assert float(rotation_angle_deg(got, expected)) < 1e-9


def test_orientation_continuous_through_zero(chain: Chain) -> None:
    thetas_deg = np.linspace(-1, 1, 2001)
    rotations = matrix_from_zyz_deg(chain.poses(0 * thetas_deg, 0 * thetas_deg, thetas_deg)[:, 3:])
    steps = rotation_angle_deg(rotations[:-1], rotations[1:])
    np.testing.assert_allclose(steps, 0.001, atol=1e-9)
    # θ = 0 belongs to the θ > 0 branch: A and C do not jump between 0 and +0.001°.
    at_zero, just_above = chain.poses(0, 0, 0.0)[3:], chain.poses(0, 0, 0.001)[3:]
    assert np.abs(angle_diff_deg(at_zero, just_above)).max() < 0.01


def test_chain_comes_from_the_table_not_a_closed_form(config: RodfeedConfig) -> None:
    links = list(config.rig.links)
    links[2] = links[2].model_copy(update={"offset_mm": (-1097.0, 0.0, -178.0)})
    moved = Chain.from_config(config.rig.model_copy(update={"links": tuple(links)}))
    base = Chain.from_config(config.rig)
    # 3 mm more along the feed frame's x, which is rotated by j = −θ.
    delta = moved.poses(100, 50, 30.0)[:3] - base.poses(100, 50, 30.0)[:3]
    j = np.radians(-30.0)
    np.testing.assert_allclose(delta, [3 * np.cos(j), 0.0, -3 * np.sin(j)], atol=1e-9)
    feed = Chain.from_config(config.rig.model_copy(update={"feed_point_mm": (407.0, 5.0, 260.0)}))
    assert feed.poses(0, 0, 10.0)[1] == pytest.approx(1350.0)


@given(st.lists(st.tuples(heights, translations, thetas), min_size=1, max_size=20))
def test_batch_equals_single(chain: Chain, queries: list[tuple[float, float, float]]) -> None:
    q = np.array(queries)
    batch = chain.poses(q[:, 0], q[:, 1], q[:, 2])
    for row, expected in zip(q, batch, strict=True):
        np.testing.assert_array_equal(chain.poses(*row), expected)
