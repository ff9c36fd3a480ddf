"""The shipped rig and synthetic teaching on it, for the tests and the benchmarks.

The fixtures `config`, `chain` and `grid` (tests/conftest.py) are the shipped
configuration, its chain and its grid; `shipped_rig()` gives the same three to the
scripts that have no fixtures. `make_teaching` teaches every boundary line of a grid
near its nodes on a rig with an `error` (`rigid_error()`: a fixed misassembly), as an
operator would; the paper's one sector of Table 4 and the shipped working range are
here too.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.rotations import matrix_from_zyz_deg, zyz_deg_from_matrix
from compensation.teaching import TeachingSet, format_query_csv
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
