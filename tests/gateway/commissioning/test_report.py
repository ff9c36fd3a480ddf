"""The evaluation report's arithmetic (gateway.report): the shared colour scale and the
binned statistics the distance plot draws."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from gateway.commissioning.report import (
    MAX_BINS,
    MIN_PER_BIN,
    TOLERANCE_MM,
    binned,
    colour_scale_mm,
)

errors = arrays(
    np.float64,
    st.integers(0, 400),
    elements=st.one_of(st.floats(0, 1e3), st.just(np.nan)),
)


@given(st.lists(errors, max_size=4))
def test_one_colour_scale_covers_every_method_and_the_tolerance(
    each: list[np.ndarray],
) -> None:
    top = colour_scale_mm(each)
    assert top >= 2 * TOLERANCE_MM
    finite = np.concatenate([e[np.isfinite(e)] for e in each]) if each else np.empty(0)
    if len(finite):
        # One scale for all: no method's map saturates below the common 98th percentile.
        assert top >= np.percentile(finite, 98)
        assert top == max(float(np.percentile(finite, 98)), 2 * TOLERANCE_MM)


@given(errors, st.integers(0, 2**32 - 1))
def test_bins_hold_equal_counts_and_order_median_below_p95(error: np.ndarray, seed: int) -> None:
    distance = np.random.default_rng(seed).uniform(0, 5, len(error))
    centre, median, p95 = binned(distance, error)
    answered = int(np.isfinite(error).sum())
    assert len(centre) == min(MAX_BINS, answered // MIN_PER_BIN)
    assert np.all(np.diff(centre) >= 0)  # left to right
    assert np.all(median <= p95 + 1e-12)
    if len(centre):
        ok = np.isfinite(error)
        assert median.min() >= error[ok].min()
        assert p95.max() <= error[ok].max()


def test_refused_poses_are_left_out_of_the_bins_not_counted_as_zero() -> None:
    distance = np.linspace(0, 4, 60)
    error = np.full(60, 1.5)
    error[::2] = np.nan  # half refused
    _, median, p95 = binned(distance, error)
    assert np.allclose(median, 1.5)
    assert np.allclose(p95, 1.5)
