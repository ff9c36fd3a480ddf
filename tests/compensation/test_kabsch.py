"""Method §5: the Kabsch fit and its degenerate cases."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from compensation.kabsch import kabsch, paper_kabsch

rotations = st.tuples(*[st.floats(-20, 20)] * 3)
offsets = st.tuples(*[st.floats(-50, 50)] * 3)


@settings(max_examples=50)
@given(rotations, offsets, st.integers(0, 2**32 - 1))
def test_general_rigid_motion_is_recovered(
    rot: tuple[float, float, float], t: tuple[float, float, float], seed: int
) -> None:
    a = np.random.default_rng(seed).uniform(-500, 500, (6, 3))
    r = Rotation.from_euler("xyz", rot, degrees=True).as_matrix()
    fit = kabsch(a, a @ r.T + np.array(t))
    assert fit.rank == 3
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    np.testing.assert_allclose(fit.translation, t, atol=1e-7)


@given(rotations, offsets, st.floats(-440, 440))
def test_collinear_points_are_mapped_exactly_along_the_line(
    rot: tuple[float, float, float], t: tuple[float, float, float], along: float
) -> None:
    direction = np.array([0.94, 0.0, -0.34])
    a = np.array([100.0, 1345.0, 900.0]) + np.outer([-110, 0, 220, 440], direction)
    r = Rotation.from_euler("xyz", rot, degrees=True).as_matrix()
    fit = kabsch(a, a @ r.T + np.array(t))
    assert fit.rank == 1
    assert np.linalg.det(fit.rotation) > 0
    point = np.array([100.0, 1345.0, 900.0]) + along * direction
    np.testing.assert_allclose(fit.apply(point[None]), (point @ r.T + t)[None], atol=1e-8)


def test_reflection_case_is_corrected_and_agrees_on_the_line() -> None:
    # Planar points with a mirrored copy: the plain Kabsch of the paper returns det R = −1.
    a = np.array([[0.0, 0, 0], [100, 0, 0], [0, 50, 0], [100, 50, 0]])
    b = a * np.array([1.0, -1.0, 1.0]) + np.array([5.0, 7.0, 0.0])
    r_paper, t_paper = paper_kabsch(a, b)
    assert np.linalg.det(r_paper) < 0
    fit = kabsch(a, b)
    assert np.linalg.det(fit.rotation) > 0
    # Collinear: the uncorrected and corrected fits map every point of the line alike.
    line = np.outer(np.linspace(-1, 1, 5), [300.0, 0.0, -100.0]) + np.array([10.0, 1345, 900])
    moved = line + np.array([0.0, 0.0, 1.0]) * np.linspace(0, 1, 5)[:, None]
    r_paper, t_paper = paper_kabsch(line, moved)
    fit = kabsch(line, moved)
    probe = line[[0, 2, 4]]
    np.testing.assert_allclose(fit.apply(probe), probe @ r_paper.T + t_paper, atol=1e-9)


def test_reflection_of_the_paper_kabsch_on_a_line_is_harmless() -> None:
    # Collinear points whose uncorrected Kabsch comes out improper.
    rng = np.random.default_rng(3)
    found = False
    for _ in range(200):
        d = rng.normal(size=3)
        line = np.outer(np.linspace(-200, 200, 4), d / np.linalg.norm(d)) + rng.normal(size=3)
        moved = line + rng.normal(scale=1.0, size=3)
        r_paper, t_paper = paper_kabsch(line, moved)
        if np.linalg.det(r_paper) < 0:
            found = True
            fit = kabsch(line, moved)
            assert np.linalg.det(fit.rotation) > 0
            np.testing.assert_allclose(fit.apply(line), line @ r_paper.T + t_paper, atol=1e-9)
    assert found


def test_single_point_and_equal_points_give_a_translation() -> None:
    fit = kabsch(np.array([[1.0, 2, 3]]), np.array([[2.0, 2, 5]]))
    np.testing.assert_array_equal(fit.rotation, np.eye(3))
    np.testing.assert_allclose(fit.translation, [1.0, 0.0, 2.0])
    triplets = np.tile([0.0, 160.0, -90.0], (4, 1))
    taught = triplets + np.array(
        [[0.1, 0.5, -0.1], [0.0, 0.7, 0.1], [0.1, 0.6, 0.0], [0.0, 0.6, 0.0]]
    )
    fit = kabsch(triplets, taught)
    assert fit.rank == 0
    np.testing.assert_allclose(fit.translation, [0.05, 0.6, 0.0], atol=1e-12)
