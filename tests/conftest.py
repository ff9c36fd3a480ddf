"""Shared fixtures: the shipped configuration, its chain and grid, and a model fitted on it."""

from __future__ import annotations

import os

# One BLAS thread: on two cores, threaded BLAS in small fits thrashes (3x slower), and
# the tests start many such fits. Set before numpy is imported; subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path

import pytest

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.teaching import format_teaching_csv
from config import RodfeedConfig, load_config
from tests.support.rig import make_teaching, rigid_error

# Fixtures and hooks of their own modules: the brokers (`broker`, `broker_factory`), the
# browser (`chromium`), every test's markers, and the envelope suites' --long and their
# count of examples.
pytest_plugins = [
    "tests.support.broker",
    "tests.support.dashboard_browser",
    "tests.support.markers",
    "tests.envelope.plugin",
]


@pytest.fixture(scope="session")
def config() -> RodfeedConfig:
    return load_config(environ={})


@pytest.fixture(scope="session")
def chain(config: RodfeedConfig) -> Chain:
    return Chain.from_config(config.rig)


@pytest.fixture(scope="session")
def grid(config: RodfeedConfig) -> SectorGrid:
    return SectorGrid.from_config(config.sectors, config.working_range)


@pytest.fixture(scope="session")
def model(
    tmp_path_factory: pytest.TempPathFactory, config: RodfeedConfig, chain: Chain, grid: SectorGrid
) -> Path:
    """A paper model file for the end-to-end tests: every line taught, a rigid rig error.

    (tests/compensation/test_paper.py has its own `model`, the PaperModel object.)"""
    from gateway.shared.fitting import fit  # noqa: PLC0415 - only the tests that ask for it

    root = tmp_path_factory.mktemp("paper-model")
    teach = root / "teach.csv"
    teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
    path = root / "model.json"
    fit(config, teach, path, "paper")
    return path
