"""gateway.service.refit: the running gateway's refit, in a process of its own."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from compensation.errors import CompensationError
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.teaching import format_teaching_csv
from config import RodfeedConfig
from gateway.service.refit import fit_apart
from gateway.shared import fitting
from tests.support.rig import make_teaching, rigid_error


def test_the_child_fits_and_writes_the_model(
    tmp_path: Path, config: RodfeedConfig, chain: Chain, grid: SectorGrid
) -> None:
    teach, model = tmp_path / "teach.csv", tmp_path / "model.json"
    teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
    summary = fit_apart(config, teach, model, "paper")
    assert summary["model"] == str(model)
    assert summary["lines"] == summary["lines_possible"]
    assert json.loads(model.read_text())["method"] == "paper"
    # The model the child wrote is the one this process fits.
    here = tmp_path / "here.json"
    fitting.fit(config, teach, here, "paper")
    assert json.loads(here.read_text())["parameters"] == json.loads(model.read_text())["parameters"]


def test_a_fit_error_crosses_with_its_message(tmp_path: Path, config: RodfeedConfig) -> None:
    teach = tmp_path / "teach.csv"
    teach.write_text("height_mm,translation_mm\n1,2\n")
    with pytest.raises(CompensationError, match=r"teach\.csv"):
        fit_apart(config, teach, tmp_path / "model.json", "paper")
    assert not (tmp_path / "model.json").exists()
