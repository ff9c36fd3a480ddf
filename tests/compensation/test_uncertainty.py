"""`kinematic+gp` refuses (0x84) where its own predictive std exceeds
`[compensation] max_std_mm` / `max_std_deg`, beside the support distance; `predict`
reports the std per query; the gateway's feed path applies the same rule over CAN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation.errors import Reason
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.kinematics import Chain
from compensation.methods import (
    KinematicGPModel,
    MethodPrediction,
    RigScales,
    validity_reasons,
)
from compensation.registry import fit_method
from compensation.teaching import TeachingSet, format_teaching_csv
from config import RodfeedConfig
from gateway.shared import fitting
from tests.support.cli import at, lines, rodfeed
from tests.support.gateway_harness import running_system
from tests.support.rig import WORKING_HIGH, WORKING_LOW

# Taught in one corner of the range (H 0…200 mm, θ −90…0°), every L.
TAUGHT_H_MM = (0.0, 70.0, 140.0, 200.0)
TAUGHT_T_DEG = tuple(np.linspace(-90.0, 0.0, 5))
FAR = (380.0, 400.0, 80.0)  # far from every taught pose
TAUGHT = (140.0, 0.0, -45.0)  # a taught pose


def corner_teaching(chain: Chain) -> TeachingSet:
    """A rig whose error the kinematic model cannot explain (a ripple over H and θ, a
    sag along L): what the GP learns, and does not know far from the taught corner."""
    h, l_mm, t = np.meshgrid(TAUGHT_H_MM, np.linspace(-440, 440, 5), TAUGHT_T_DEG, indexing="ij")
    s = np.column_stack([h.ravel(), l_mm.ravel(), t.ravel()])
    poses = chain.poses(*s.T)
    rng = np.random.default_rng(0)
    ripple = np.sin(np.pi * s[:, 0] / 100) * np.sin(np.pi * s[:, 2] / 45)
    poses[:, 0] += 3.0 * ripple + rng.normal(0.0, 0.05, len(s))
    poses[:, 2] += 2.0 * np.cos(np.pi * s[:, 1] / 440) * np.sin(np.pi * s[:, 0] / 100)
    poses[:, 4] += 0.3 * ripple
    return TeachingSet(s, poses)


@pytest.fixture(scope="module")
def fitted(config: RodfeedConfig, chain: Chain) -> KinematicGPModel:
    return fit_method(
        "kinematic+gp",
        corner_teaching(chain),
        chain,
        config.rig,
        scales=RigScales.from_config(config.compensation),
    )


def predictor(
    fitted: KinematicGPModel, chain: Chain, config: RodfeedConfig
) -> KinematicGPPredictor:
    """The shipped std bounds, and a support distance too large to refuse anything: only
    the std rule acts."""
    c = config.compensation
    return KinematicGPPredictor(
        fitted, chain, config.working_range, 1e3, c.max_std_mm, c.max_std_deg
    )


def test_refused_where_the_support_is_thin_not_at_taught_poses(
    fitted: KinematicGPModel, chain: Chain, config: RodfeedConfig
) -> None:
    taught = fitted.support
    result = predictor(fitted, chain, config).predict(np.vstack([taught, [FAR]]))
    assert result.uncertainty_mm is not None
    assert np.all(result.reason[:-1] == 0)
    assert np.all(result.uncertainty_mm[:-1] <= config.compensation.max_std_mm)
    assert result.reason[-1] == Reason.NO_COMPENSATION
    assert result.uncertainty_mm[-1] > config.compensation.max_std_mm
    message = result.message[-1] or ""
    assert "predictive std" in message
    assert "max_std_mm" in message
    assert f"{config.compensation.max_std_mm:g} mm" in message
    assert np.all(np.isnan(result.corrected[-1]))


def test_the_orientation_bound_refuses_on_its_own(
    fitted: KinematicGPModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = fitted.predict(np.array([FAR, TAUGHT]))
    assert result.uncertainty_deg is not None
    bound = float(np.mean(result.uncertainty_deg))  # between the two
    assert list(validity_reasons(result, 1e3, np.inf, bound)) == [0x84, 0]
    assert list(validity_reasons(result, 1e3)) == [0, 0]  # no bound, no refusal


def test_an_unmodelled_std_refuses_nothing() -> None:
    # No orientation GP: its std is NaN, which is no evidence of anything.
    prediction = MethodPrediction(
        np.zeros((2, 6)), np.array([0.2, 3.0]), np.zeros(2), np.array([np.nan, np.nan])
    )
    assert list(validity_reasons(prediction, 5.0, 1.0, 0.5)) == [0, 0x84]
    kinematic_only = MethodPrediction(np.zeros((1, 6)), None, np.zeros(1))
    assert list(validity_reasons(kinematic_only, 5.0, 1e-9, 1e-9)) == [0]


def test_the_detail_reports_one_std(
    fitted: KinematicGPModel, chain: Chain, config: RodfeedConfig
) -> None:
    result = predictor(fitted, chain, config).predict(np.array([TAUGHT]))
    detail = result.detail(0, lambda v: round(v, 9))
    assert result.uncertainty_mm is not None
    assert result.uncertainty_deg is not None
    assert detail["std_mm"] == pytest.approx(result.uncertainty_mm[0], abs=1e-9)
    assert detail["std_deg"] == pytest.approx(result.uncertainty_deg[0], abs=1e-9)
    assert detail["max_std_mm"] == config.compensation.max_std_mm
    assert detail["max_std_deg"] == config.compensation.max_std_deg


working = st.tuples(*(st.floats(lo, hi) for lo, hi in zip(WORKING_LOW, WORKING_HIGH, strict=True)))


@settings(max_examples=200, deadline=None)
@given(st.lists(working, min_size=1, max_size=8))
def test_std_is_finite_and_not_negative_over_the_working_range(
    fitted: KinematicGPModel, queries: list[tuple[float, float, float]]
) -> None:
    result = fitted.predict(np.array(queries))
    for std in (result.uncertainty_mm, result.uncertainty_deg):
        assert std is not None
        assert np.all(np.isfinite(std))
        assert np.all(std >= 0)


def test_predict_prints_the_std(tmp_path: Path, chain: Chain) -> None:
    teach, model = tmp_path / "teach.csv", tmp_path / "model.json"
    teach.write_text(format_teaching_csv(corner_teaching(chain)))
    rodfeed("fit", teach, "--out", model, "--method", "kinematic+gp")
    detail = lines(rodfeed("predict", model, *at(*map(str, TAUGHT))))[0]["detail"]
    assert 0 <= detail["std_mm"] <= 1.0
    assert detail["std_deg"] >= 0
    far = rodfeed("predict", model, *at(*map(str, FAR)), check=False)
    assert far.returncode == 2  # refused: beyond the support (and the std)
    assert "0x84" in far.stderr


async def test_a_refused_region_is_0x84_over_can(
    tmp_path: Path, config: RodfeedConfig, chain: Chain
) -> None:
    teach, model = tmp_path / "teach.csv", tmp_path / "model.json"
    teach.write_text(format_teaching_csv(corner_teaching(chain)))
    fitting.fit(config, teach, model, "kinematic+gp")
    # Only the std rule refuses: the support distance is set out of the way.
    extra = "max_support_distance = 1000.0"

    async def body(where: tuple[float, float, float]) -> tuple[list[int], str]:
        async with running_system(
            tmp_path, model=model, at=where, compensation_extra=extra
        ) as system:
            answers = await system.feed()
            return answers, system.gateway.history[-1].message

    answers, message = await body(FAR)
    assert answers == [0x84]
    assert "predictive std" in message
    answers, _ = await body(TAUGHT)
    assert answers == [0x00, 0x01, 0x02]
