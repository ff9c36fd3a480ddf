"""Shared fixtures: the shipped configuration, its chain and grid, and synthetic teaching."""

from __future__ import annotations

import os

# One BLAS thread: on two cores, threaded BLAS in small fits thrashes (3x slower), and
# the tests start many such fits. Set before numpy is imported; subprocesses inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import functools
import time
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.rotations import matrix_from_zyz_deg, zyz_deg_from_matrix
from compensation.teaching import TeachingSet, format_query_csv, format_teaching_csv
from config import RodfeedConfig, load_config
from drivers.sim.truth import TEACHING_JITTER
from gateway.commissioning.plan import PAPER_TEACH_L_MM

# The paper's own layout (Table 4): four boundary lines of one sector, L1…L4 as (H mm,
# θ °) nodes, each taught at the four translations.
PAPER_SECTOR_NODES = ((100.0, 20.0), (100.0, 10.0), (200.0, 10.0), (200.0, 20.0))


def paper_sector_sensors(rng: np.random.Generator | None = None) -> np.ndarray:
    """The 16 sensor positions (16, 3) of the paper's one sector: at the nodes, or with
    `rng` where an operator stops near them (within the teaching jitter)."""
    rows = []
    for h, t in PAPER_SECTOR_NODES:
        for translation in PAPER_TEACH_L_MM:
            if rng is None:
                rows.append((h, translation, t))
            else:
                dh = rng.uniform(-TEACHING_JITTER.height_mm, TEACHING_JITTER.height_mm)
                dt = rng.uniform(-TEACHING_JITTER.angle_deg, TEACHING_JITTER.angle_deg)
                rows.append((h + dh, translation, t + dt))
    return np.array(rows, dtype=np.float64)


def paper_sector_csv() -> str:
    """The sector's nodes as a query CSV for `rodfeed simulate`, by H, then θ, then L
    (the order the refusal figure and its test were made in: `simulate` draws the
    teaching noise row by row)."""
    nodes = paper_sector_sensors()
    return format_query_csv(nodes[np.lexsort((nodes[:, 1], nodes[:, 2], nodes[:, 0]))])


# --- the envelope suites (tests/envelope.py): --long, and example counts ------------------

_examples: dict[str, int] = {}
_rounds: dict[str, int] = {}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--long",
        action="store_true",
        help="run every envelope suite again and again until --long-seconds are spent",
    )
    parser.addoption(
        "--long-seconds",
        type=float,
        default=3600.0,
        help="the whole time of a --long run, shared by the envelope suites (default 3600)",
    )


def _counting(name: str, inner: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(inner)
    def counted(*args: Any, **kwargs: Any) -> Any:
        _examples[name] = _examples.get(name, 0) + 1
        return inner(*args, **kwargs)

    return counted


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    wrapped: set[int] = set()
    for item in items:
        function = getattr(item, "obj", None)
        handle = getattr(function, "hypothesis", None)
        if item.get_closest_marker("envelope") is None or handle is None:
            continue
        if id(function) not in wrapped:
            wrapped.add(id(function))
            handle.inner_test = _counting(item.nodeid.split("[")[0], handle.inner_test)
    config.stash[_ENVELOPE_ITEMS] = sum(
        1 for item in items if item.get_closest_marker("envelope") is not None
    )
    if config.getoption("--long"):
        # A --long item runs round after round for its share of the time: the per-test
        # timeout (pytest-timeout, the whole call) must cover its share and a last
        # round (found by the long run: two suites ended as "Timeout (>120.0s)").
        share_s = config.getoption("--long-seconds") / max(1, config.stash[_ENVELOPE_ITEMS])
        for item in items:
            if item.get_closest_marker("envelope") is not None:
                item.add_marker(pytest.mark.timeout(share_s + LONG_ROUND_MARGIN_S))


_ENVELOPE_ITEMS = pytest.StashKey[int]()
# The longest one round of an envelope suite may take beyond its share in a --long run.
LONG_ROUND_MARGIN_S = 600.0


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    result = yield
    config = item.config
    if item.get_closest_marker("envelope") is None:
        return result
    name = item.nodeid.split("[")[0]
    _rounds[name] = _rounds.get(name, 0) + 1
    if config.getoption("--long"):
        share_s = config.getoption("--long-seconds") / max(1, config.stash[_ENVELOPE_ITEMS])
        deadline = time.monotonic() + share_s
        while time.monotonic() < deadline:
            item.runtest()
            _rounds[name] += 1
    return result


def pytest_sessionfinish(session: pytest.Session) -> None:
    # Under pytest-xdist each worker counts its own: hand the counts to the controller.
    output = getattr(session.config, "workeroutput", None)
    if output is not None:
        output["envelope_examples"] = dict(_examples)
        output["envelope_rounds"] = dict(_rounds)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: object) -> None:
    """pytest-xdist's controller: add up what a worker counted."""
    output = getattr(node, "workeroutput", {})
    for counts, theirs in ((_examples, "envelope_examples"), (_rounds, "envelope_rounds")):
        for name, n in output.get(theirs, {}).items():
            counts[name] = counts.get(name, 0) + n


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if not _examples:
        return
    terminalreporter.section("safety envelope: generated examples per suite")
    for name in sorted(_examples):
        terminalreporter.write_line(
            f"{_examples[name]:>9} examples  {_rounds.get(name, 0):>5} rounds  {name}"
        )
    terminalreporter.write_line(f"{sum(_examples.values()):>9} examples in all")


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

    (tests/test_paper.py has its own `model`, the PaperModel object.)"""
    from gateway.shared.fitting import fit  # noqa: PLC0415 - only the tests that ask for it

    root = tmp_path_factory.mktemp("paper-model")
    teach = root / "teach.csv"
    teach.write_text(format_teaching_csv(make_teaching(chain, grid, rigid_error())))
    path = root / "model.json"
    fit(config, teach, path, "paper")
    return path


PoseError = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rigid_error(
    rotation_deg: tuple[float, float, float] = (0.3, -0.2, 0.4),
    translation_mm: tuple[float, float, float] = (6.0, 13.0, -4.0),
    tool_tilt_deg: tuple[float, float, float] = (0.0, 0.6, 0.0),
) -> PoseError:
    """A fixed rigid error of the whole rig, as a real misassembly would be."""
    rot = Rotation.from_euler("xyz", rotation_deg, degrees=True).as_matrix()
    tilt = Rotation.from_euler("xyz", tool_tilt_deg, degrees=True).as_matrix()

    def apply(sensors: np.ndarray, poses: np.ndarray) -> np.ndarray:
        out = poses.copy()
        out[:, :3] = poses[:, :3] @ rot.T + np.asarray(translation_mm)
        matrices = rot @ matrix_from_zyz_deg(poses[:, 3:]) @ tilt
        out[:, 3:] = zyz_deg_from_matrix(matrices, poses[:, 3:])
        return out

    return apply


def make_teaching(
    chain: Chain,
    grid: SectorGrid,
    error: PoseError,
    *,
    translations_mm: tuple[float, ...] = PAPER_TEACH_L_MM,
    jitter: tuple[float, float] = TEACHING_JITTER,
    seed: int = 0,
    skip: set[tuple[float, float]] | None = None,
) -> TeachingSet:
    """Teaching points on every boundary line, near each node as in the paper."""
    sensors = taught_sensors(
        grid, np.random.default_rng(seed), translations_mm=translations_mm, jitter=jitter, skip=skip
    )
    theoretical = chain.poses(*sensors.T)
    return TeachingSet(sensors, error(sensors, theoretical))


def taught_sensors(
    grid: SectorGrid,
    rng: np.random.Generator,
    *,
    translations_mm: tuple[float, ...] = PAPER_TEACH_L_MM,
    jitter: tuple[float, float] = TEACHING_JITTER,
    skip: set[tuple[float, float]] | None = None,
) -> np.ndarray:
    """Where the operator stops to teach every boundary line (N, 3): near each node of
    the grid (H and θ within ±`jitter`), at each translation; node by node, H before θ,
    one H and one θ drawn a row. `skip` leaves out the lines at these (H, θ) nodes."""
    rows = []
    for h in grid.height_nodes_mm:
        for t in grid.angle_nodes_deg:
            if skip and (float(h), float(t)) in skip:
                continue
            for translation in translations_mm:
                rows.append(
                    (
                        h + rng.uniform(-jitter[0], jitter[0]),
                        translation,
                        t + rng.uniform(-jitter[1], jitter[1]),
                    )
                )
    return np.array(rows)


# The shipped working range (config/default.toml): H mm, L mm, θ deg.
WORKING_LOW = (0.0, -440.0, -90.0)
WORKING_HIGH = (400.0, 440.0, 90.0)


def within_working_range(sensors: np.ndarray) -> np.ndarray:
    """`sensors` (N, 3) clipped into the shipped working range."""
    clipped: np.ndarray = np.clip(sensors, WORKING_LOW, WORKING_HIGH)
    return clipped


def random_sensors(n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` sensor positions (n, 3) uniform over the shipped working range: the n heights
    drawn first, then the n translations, then the n angles."""
    return np.column_stack(
        [rng.uniform(low, high, n) for low, high in zip(WORKING_LOW, WORKING_HIGH, strict=True)]
    )


def shipped_rig() -> tuple[RodfeedConfig, Chain, SectorGrid]:
    """The shipped configuration, its chain and its grid, as the fixtures `config`,
    `chain` and `grid` give them: for the scripts (the benchmarks), which have no fixtures."""
    config = load_config(environ={})
    chain = Chain.from_config(config.rig)
    return config, chain, SectorGrid.from_config(config.sectors, config.working_range)
