"""Interfaces §13: the paper's boundary-line fit as printed (`--line-fit as-printed`).

Pinned against the printed equations written out here (method §3 closed form for
the theoretical poses and Euler angles, method §5 steps 1–6 for the SVD, method §6
Eq. 26–34 for the interior blend), on the paper's own 16 taught poses (Table 4,
tests/fixtures/paper-table4-taught.csv).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from compensation import paper, paper_scalar
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.model_file import (
    Provenance,
    content_checksum,
    paper_model_from_file,
    paper_model_to_text,
    parse_model_text,
)
from compensation.teaching import TeachingSet, parse_teaching_csv
from config import RodfeedConfig
from tests.support.cli import lines, rodfeed
from tests.support.paths import PAPER_TABLE4

TABLE4 = PAPER_TABLE4
# The nodes (H mm, θ °) of the lines of Table 4.
NODES = {"L1": (100.0, 20.0), "L2": (100.0, 10.0), "L3": (200.0, 10.0), "L4": (200.0, 20.0)}
WORKED_EXAMPLE = (183.03, 280.51, 17.05)  # H, L, θ of the paper's interior example


def printed_pose(h: float, l_mm: float, theta: float) -> np.ndarray:
    """Method §3, Eq. 6 with 204 and Eq. 7 (θ > 0, gripper mounting c0 = −90°)."""
    j = math.radians(-theta)
    x = 260 * math.sin(j) + (204 + l_mm) * math.cos(j)
    z = 260 * math.cos(j) + 540 + h - (204 + l_mm) * math.sin(j)
    return np.array([x, 1345.0, z, 0.0, 180.0 - abs(theta), -90.0])


def printed_kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Method §5 steps 1–5, exactly as printed: no reflection correction."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u = (a - ca).T @ (b - cb)
    ux, _, uyt = np.linalg.svd(u)  # U = Ux · diag(S) · Uyᵀ
    r = uyt.T @ ux.T
    return r, cb - r @ ca


def spanned(a: np.ndarray) -> np.ndarray:
    """Unit vectors (k, 3) along which the points `a` spread: only there is R determined
    (method §5: off the line, and for Euler triplets off the B axis, the SVD's singular
    vectors are round-off, as printed)."""
    _, s, vt = np.linalg.svd(a - a.mean(axis=0))
    return np.asarray(vt[s > 1e-9 * s[0]])


@pytest.fixture(scope="module")
def table4(config: RodfeedConfig) -> TeachingSet:
    return parse_teaching_csv(TABLE4.read_text(), str(TABLE4), config.sensors)


@pytest.fixture(scope="module")
def printed(table4: TeachingSet) -> dict[str, tuple[np.ndarray, ...]]:
    """Per line: (R, t) of positions and (R, t) of Euler triplets, from the equations."""
    line = np.array([row[table4.extra_columns.index("line")] for row in table4.extra_values])
    theory = np.array([printed_pose(*s) for s in table4.sensors])
    out = {}
    for name in NODES:
        rows = line == name
        rp, tp = printed_kabsch(theory[rows, :3], table4.poses[rows, :3])
        ra, ta = printed_kabsch(theory[rows, 3:], table4.poses[rows, 3:])
        out[name] = (rp, tp, ra, ta)
    return out


@pytest.fixture(scope="module")
def as_printed(table4: TeachingSet, chain: Chain, grid: SectorGrid) -> paper.PaperModel:
    return paper.fit(table4, chain, grid, line_fit="as-printed")


def key(grid: SectorGrid, node: tuple[float, float]) -> tuple[int, int]:
    k = int(np.flatnonzero(grid.height_nodes_mm == node[0])[0])
    j = int(np.flatnonzero(grid.angle_nodes_deg == node[1])[0])
    return k, j


def test_each_line_is_the_printed_svd(
    as_printed: paper.PaperModel,
    printed: dict[str, tuple[np.ndarray, ...]],
    grid: SectorGrid,
    table4: TeachingSet,
) -> None:
    assert as_printed.line_fit == "as-printed"
    assert len(as_printed.lines) == 4
    line = np.array([row[table4.extra_columns.index("line")] for row in table4.extra_values])
    theory = np.array([printed_pose(*s) for s in table4.sensors])
    for name, node in NODES.items():
        fit = as_printed.lines[key(grid, node)]
        rp, tp, ra, ta = printed[name]
        a = theory[line == name]
        for got, r, t, points in (
            (fit.position, rp, tp, a[:, :3]),
            (fit.orientation, ra, ta, a[:, 3:]),
        ):
            # The same map where the data determine it: on the spread and at the centroid.
            along = spanned(points)
            np.testing.assert_allclose(along @ got.rotation.T, along @ r.T, atol=1e-9)
            centre = points.mean(axis=0)
            np.testing.assert_allclose(got.apply(centre[None])[0], r @ centre + t, atol=1e-9)
            np.testing.assert_allclose(got.apply(points), points @ r.T + t, atol=1e-9)


def test_regularized_is_the_default_and_differs(
    table4: TeachingSet,
    chain: Chain,
    grid: SectorGrid,
    as_printed: paper.PaperModel,
    config: RodfeedConfig,
) -> None:
    regular = paper.fit(table4, chain, grid)
    assert regular.line_fit == "regularized"
    for fit in regular.lines.values():
        assert np.linalg.det(fit.position.rotation) > 0
    # The two fits differ inside the sector by a fraction of a millimetre.
    query = np.array([WORKED_EXAMPLE])
    a, b = (
        paper_scalar.predict(m, chain, config.working_range, config.compensation.paper, query)
        for m in (as_printed, regular)
    )
    assert 0.1 < np.linalg.norm(a.corrected[0, :3] - b.corrected[0, :3]) < 2.0


def test_on_line_queries_get_the_printed_correction(
    as_printed: paper.PaperModel,
    printed: dict[str, tuple[np.ndarray, ...]],
    chain: Chain,
    config: RodfeedConfig,
) -> None:
    for name, (h, t) in NODES.items():
        rp, tp, ra, ta = printed[name]
        for l_mm in (-110.0, 0.0, 220.0, 440.0):
            a = printed_pose(h, l_mm, t)
            expected = np.concatenate([rp @ a[:3] + tp, ra @ a[3:] + ta])
            result = paper_scalar.predict(
                as_printed, chain, config.working_range, config.compensation.paper,
                np.array([[h, l_mm, t]]),
            )  # fmt: skip
            assert result.on_line[0].tolist() == [h, t]
            np.testing.assert_allclose(result.corrected[0], expected, atol=1e-9)


def test_worked_example_is_the_printed_blend(
    as_printed: paper.PaperModel,
    printed: dict[str, tuple[np.ndarray, ...]],
    chain: Chain,
    config: RodfeedConfig,
) -> None:
    h, l_mm, t = WORKED_EXAMPLE
    result = paper_scalar.predict(
        as_printed, chain, config.working_range, config.compensation.paper, np.array([[h, l_mm, t]])
    )
    # The paper's distances to P1…P4 on the unrolled slice (method §6).
    np.testing.assert_allclose(result.weights.distance[0], [84.3, 89.9, 38.4, 22.3], atol=0.07)

    # Eq. 26–34 written out: P1 (100, 20°), P2 (100, 10°), P3 (200, 10°), P4 (200, 20°).
    order = ("L1", "L2", "L3", "L4")
    r = abs(l_mm)
    p = np.array([r * math.radians(t), h])
    p0 = np.array([r * math.radians(15.0), 150.0])
    vertices = np.array([[r * math.radians(NODES[n][1]), NODES[n][0]] for n in order])
    d = np.linalg.norm(vertices - p, axis=1)
    d0 = np.linalg.norm(p0 - p)
    cos_beta = (d**2 + d0**2 - np.linalg.norm(vertices - p0, axis=1) ** 2) / (2 * d * d0)
    lam, gamma = 1 / d, 1 / (1 + cos_beta)
    sigma = 0.5 * lam / lam.sum() + 0.5 * gamma / gamma.sum()
    delta = []
    for name in order:
        rp, tp, ra, ta = printed[name]
        a = printed_pose(NODES[name][0], l_mm, NODES[name][1])
        delta.append(np.concatenate([rp @ a[:3] + tp, ra @ a[3:] + ta]) - a)
    expected = printed_pose(h, l_mm, t) + sigma @ np.array(delta)
    np.testing.assert_allclose(result.weights.weight[0], sigma, atol=1e-12)
    np.testing.assert_allclose(result.corrected[0], expected, atol=1e-9)


def test_the_model_file_records_the_line_fit(
    as_printed: paper.PaperModel, config: RodfeedConfig
) -> None:
    provenance = Provenance(
        teaching_file="t.csv", sha256="0", rows=16, rows_used=16, created_at="2024-01-01"
    )
    text = paper_model_to_text(as_printed, config.rig, provenance, "2024-01-01")
    assert json.loads(text)["parameters"]["line_fit"] == "as-printed"
    loaded = paper_model_from_file(parse_model_text(text), config.rig, config.sectors)
    assert loaded.line_fit == "as-printed"
    for k, fit in as_printed.lines.items():  # the reflections are read back, not refused
        np.testing.assert_array_equal(loaded.lines[k].position.rotation, fit.position.rotation)


def test_an_older_model_file_without_line_fit_reads_as_regularized(
    table4: TeachingSet, chain: Chain, grid: SectorGrid, config: RodfeedConfig
) -> None:
    provenance = Provenance(
        teaching_file="t.csv", sha256="0", rows=16, rows_used=16, created_at="2024-01-01"
    )
    model = paper.fit(table4, chain, grid)
    data = json.loads(paper_model_to_text(model, config.rig, provenance, "2024-01-01"))
    del data["parameters"]["line_fit"]
    data["content_sha256"] = content_checksum(data)
    loaded = paper_model_from_file(parse_model_text(json.dumps(data)), config.rig, config.sectors)
    assert loaded.line_fit == "regularized"


def test_an_as_printed_reflection_is_refused_in_a_regularized_file(
    as_printed: paper.PaperModel, config: RodfeedConfig
) -> None:
    provenance = Provenance(
        teaching_file="t.csv", sha256="0", rows=16, rows_used=16, created_at="2024-01-01"
    )
    data = json.loads(paper_model_to_text(as_printed, config.rig, provenance, "2024-01-01"))
    data["parameters"]["line_fit"] = "regularized"
    data["content_sha256"] = content_checksum(data)
    with pytest.raises(Exception, match="proper rotation"):
        paper_model_from_file(parse_model_text(json.dumps(data)), config.rig, config.sectors)


def test_cli_fit_line_fit(tmp_path: Path) -> None:
    out = tmp_path / "model.json"
    fitted = lines(rodfeed("fit", TABLE4, "--out", out, "--line-fit", "as-printed"))
    assert fitted[0]["line_fit"] == "as-printed"
    assert json.loads(out.read_text())["parameters"]["line_fit"] == "as-printed"
    default = lines(rodfeed("fit", TABLE4, "--out", tmp_path / "regular.json"))
    assert default[0]["line_fit"] == "regularized"
    refused = rodfeed(
        "fit", TABLE4, "--out", tmp_path / "k.json", "--method", "kinematic",
        "--line-fit", "as-printed", check=False,
    )  # fmt: skip
    assert refused.returncode == 2
    assert "--line-fit" in refused.stderr
