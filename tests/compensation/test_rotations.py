"""Z-Y-Z Euler angles on the circle, branches and the singularity."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from compensation.rotations import (
    angle_diff_deg,
    canonical_zyz_deg,
    matrix_from_zyz_deg,
    nearest_equivalent_zyz_deg,
    rotation_angle_deg,
    wrap_deg,
    zyz_deg_from_matrix,
)

angles = st.floats(-720, 720, allow_nan=False)
euler = st.tuples(st.floats(-180, 179.999), st.floats(0.01, 179.99), st.floats(-180, 179.999))


def test_matrices_follow_the_robot_convention() -> None:
    e = np.array([[30.0, 40.0, -70.0], [-170.0, 120.0, 15.0]])
    expected = Rotation.from_euler("ZYZ", e, degrees=True).as_matrix()
    np.testing.assert_allclose(matrix_from_zyz_deg(e), expected, atol=1e-12)


@given(euler)
def test_canonical_triplets_round_trip(e: tuple[float, float, float]) -> None:
    back = zyz_deg_from_matrix(matrix_from_zyz_deg(np.array(e)))
    np.testing.assert_allclose(angle_diff_deg(back, np.array(e)), 0.0, atol=1e-7)


@given(angles)
def test_wrap_is_in_range_and_keeps_the_angle(a: float) -> None:
    w = float(wrap_deg(a))
    assert -180.0 <= w < 180.0
    assert np.cos(np.radians(w - a)) == pytest.approx(1.0)


def test_differences_across_180_are_small() -> None:
    assert float(angle_diff_deg(179.8, -180.0)) == pytest.approx(-0.2)
    assert float(angle_diff_deg(-179.9, 179.9)) == pytest.approx(0.2)
    assert float(wrap_deg(180.0)) == -180.0
    assert float(wrap_deg(180.0 - 1e-12)) == -180.0


@given(euler, st.tuples(*[st.floats(-2, 2)] * 3))
def test_nearest_equivalent_is_the_same_rotation_and_near(
    e: tuple[float, float, float], small: tuple[float, float, float]
) -> None:
    ref = np.array(e)
    target = matrix_from_zyz_deg(ref) @ Rotation.from_euler("xyz", small, degrees=True).as_matrix()
    # Any representation of the target, e.g. the other branch, must come back near ref.
    canon = zyz_deg_from_matrix(target)
    other = canon + np.array([180.0, 0.0, 180.0])
    other[1] = -canon[1]
    for representation in (canon, other):
        near = nearest_equivalent_zyz_deg(representation, ref)
        assert rotation_angle_deg(matrix_from_zyz_deg(near), target) < 1e-6


def test_branch_through_180_is_continuous() -> None:
    # The rig at θ = −20°: canonical (−180, 160, 90); in the chart of (0, 180, −90): (0, 200, −90).
    chart = nearest_equivalent_zyz_deg(
        np.array([-180.0, 160.0, 90.0]), np.array([0.0, 180.0, -90.0])
    )
    np.testing.assert_allclose(chart, [0.0, 200.0, -90.0], atol=1e-9)
    np.testing.assert_allclose(canonical_zyz_deg(chart), [-180.0, 160.0, 90.0], atol=1e-9)


def test_singularity_split_follows_the_reference() -> None:
    m = matrix_from_zyz_deg(np.array([-90.0, 180.0, 0.0]))  # the paper's θ = 0 case, c0 = +90
    np.testing.assert_allclose(
        zyz_deg_from_matrix(m, np.array([0.0, 180.0, 90.0])), [0.0, 180.0, 90.0], atol=1e-9
    )
    np.testing.assert_allclose(zyz_deg_from_matrix(m), [0.0, 180.0, 90.0], atol=1e-9)
    up = matrix_from_zyz_deg(np.array([10.0, 0.0, 20.0]))
    np.testing.assert_allclose(
        zyz_deg_from_matrix(up, np.array([15.0, 0.0, 0.0])), [22.5, 0.0, 7.5], atol=1e-9
    )


def test_rotation_angle() -> None:
    a = matrix_from_zyz_deg(np.array([0.0, 160.0, -90.0]))
    b = matrix_from_zyz_deg(np.array([0.0, 161.0, -90.0]))
    assert float(rotation_angle_deg(a, b)) == pytest.approx(1.0)
