"""`kinematic+local`, few poses in one sector; `auto` chooses it there."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compensation import registry, sector
from compensation.errors import ModelFileError, Reason
from compensation.kinematics import Chain
from compensation.methods import RigScales
from compensation.model_file import Provenance, model_to_text, parse_model_text
from compensation.planning import plan_poses
from compensation.registry import fit_method
from compensation.teaching import TeachingSet, parse_teaching_csv
from config import RodfeedConfig
from drivers.sim.truth import GroundTruth
from tests.support import paths
from tests.support.rig import (
    PAPER_TEACH_L_MM,
    paper_sector_sensors,
    taught_sensors,
    within_working_range,
)

FIXTURES = paths.FIXTURES
PROVENANCE = Provenance(
    teaching_file="teach.csv", sha256="0" * 64, rows=16, rows_used=16, created_at="2026-01-01"
)


def _sector_teaching(config: RodfeedConfig, seed: int) -> TeachingSet:
    truth = dataclasses.replace(
        GroundTruth.from_seed(config.rig, seed, structure="compliant"),
        teaching_noise_mm=0.7,
        teaching_noise_deg=0.1,
    )
    rng = np.random.default_rng(seed)
    s = paper_sector_sensors(rng)
    return TeachingSet(s, truth.teach(s, rng))


def _fit(name: str, teaching: TeachingSet, config: RodfeedConfig, chain: Chain):  # type: ignore[no-untyped-def]
    return fit_method(
        name,
        teaching,
        chain,
        config.rig,
        config.sensors,
        config.working_range,
        scales=RigScales.from_config(config.compensation),
    )


@pytest.fixture(scope="module")
def local_fit(config: RodfeedConfig) -> registry.FittedModel:
    return registry.fit(
        "kinematic+local", _sector_teaching(config, 3), registry.MethodSetup.from_config(config)
    )


def test_model_file_round_trip_predicts_the_same(
    local_fit: registry.FittedModel, config: RodfeedConfig
) -> None:
    setup = registry.MethodSetup.from_config(config)
    text = model_to_text(
        local_fit.method,
        local_fit.to_parameters(),
        config.rig,
        provenance=PROVENANCE,
        created_at="2026-01-01",
        requested_method="kinematic+local",
    )
    loaded = registry.load(parse_model_text(text), setup)
    assert loaded.method == "kinematic+local"
    q = np.array([[150.0, 100.0, 15.0], [120.0, -50.0, 11.0], [190.0, 400.0, 19.5]])
    weights = config.compensation.paper
    before = local_fit.compile(setup).predict(q, weights)
    after = loaded.compile(setup).predict(q, weights)
    assert before.answered.all()
    np.testing.assert_allclose(after.corrected, before.corrected, atol=1e-9)


def test_damaged_parameters_are_refused(
    local_fit: registry.FittedModel, config: RodfeedConfig
) -> None:
    params = json.loads(json.dumps(local_fit.to_parameters()))
    params["position"]["coefficients"] = [[1.0, 2.0]]
    text = model_to_text(
        "kinematic+local",
        params,
        config.rig,
        provenance=PROVENANCE,
        created_at="2026-01-01",
        requested_method="kinematic+local",
    )
    with pytest.raises(ModelFileError, match="coefficients"):
        registry.load(parse_model_text(text), registry.MethodSetup.from_config(config))


def test_it_refuses_outside_the_region_it_was_taught_on(
    local_fit: registry.FittedModel, config: RodfeedConfig
) -> None:
    setup = registry.MethodSetup.from_config(config)
    # Inside the sector; then one step beyond it in H, in θ, and at a translation far
    # beyond the taught −110…440 mm.
    q = np.array(
        [[150.0, 200.0, 15.0], [320.0, 200.0, 15.0], [150.0, 200.0, 45.0], [150.0, -400.0, 15.0]]
    )
    answer = local_fit.compile(setup).predict(q, config.compensation.paper)
    assert answer.reason.tolist() == [0] + [int(Reason.NO_COMPENSATION)] * 3
    assert all("outside the region" in str(m) for m in answer.message[1:])
    assert np.isnan(answer.corrected[1:]).all()


def test_auto_picks_it_on_one_sector_and_says_why(config: RodfeedConfig, chain: Chain) -> None:
    auto = _fit("auto", _sector_teaching(config, 3), config, chain)
    assert auto.method == "kinematic+local"
    assert auto.choice["picked"] == "kinematic+local"
    assert "leave-one-line-out" in str(auto.choice["reason"])
    cv = auto.choice["local_cross_validation"]
    assert isinstance(cv, dict)
    assert cv["position_local_mm"] < 0.95 * cv["position_kinematic_mm"] or (
        cv["orientation_local_deg"] < 0.95 * cv["orientation_kinematic_deg"]
    )


def test_auto_does_not_consider_it_over_the_full_range(
    config: RodfeedConfig, chain: Chain, grid
) -> None:  # type: ignore[no-untyped-def]
    scale = np.array(config.compensation.support_scale.as_tuple())
    full = within_working_range(taught_sensors(grid, np.random.default_rng(0)))
    assert not sector.region_candidate(full, scale)
    plan = plan_poses(20, chain, config.working_range, seed=1)
    truth = GroundTruth.from_seed(config.rig, 1)
    auto = _fit(
        "auto", TeachingSet(plan, truth.teach(plan, np.random.default_rng(1))), config, chain
    )
    assert auto.method == "kinematic"
    assert "local_reason" not in auto.choice


def test_the_papers_taught_poses_fit_and_answer_at_every_one(
    config: RodfeedConfig, chain: Chain
) -> None:
    teaching = parse_teaching_csv((FIXTURES / "paper-table4-taught.csv").read_text())
    model = _fit("kinematic+local", teaching, config, chain)
    assert model.choice["folds"] == 4
    answer = sector.LocalPredictor(
        model, chain, config.working_range, config.compensation.max_support_distance
    ).predict(teaching.sensors)
    assert answer.answered.all()
    # Within the teaching repeatability of the paper's poses (about 1 mm, Table 4 misprint
    # row 11 aside, which sits 13 mm off the chain; see the data README).
    pos = np.linalg.norm(answer.corrected[:, :3] - teaching.poses[:, :3], axis=1)
    assert np.median(pos) < 2.0


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_lines_are_found_and_every_taught_pose_is_inside_the_region(seed: int) -> None:
    rng = np.random.default_rng(seed)
    s = paper_sector_sensors(rng)[rng.permutation(16)]
    scale = np.array([100.0, 100.0, 10.0])
    groups = sector.line_groups(s, scale)
    assert len(np.unique(groups)) == 4
    for g in np.unique(groups):  # each group is one node's four translations
        assert sorted(s[groups == g, 1]) == sorted(PAPER_TEACH_L_MM)
    assert sector.region_candidate(s, scale)
