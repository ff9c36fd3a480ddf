"""The paper's compensation method (method §5–6): boundary-line fits and the
anisotropic spatial difference inside a sector.

Fit: taught poses are assigned to the nearest boundary line (node (H_k, θ_j)
within the on-line tolerance); each line with enough points gets two Kabsch
fits, one of positions and one of Euler triplets treated as points.

Euler triplets are taken in the rig's *chart*: the Z-Y-Z representation of
each rotation nearest to the chain's orientation with every joint at zero
(for the ZDY4500LK, (0°, 180°, c0), so B runs through 180° without folding
as θ crosses 0). A taught triplet is expressed nearest to its theoretical one,
so every difference is small and taken on the circle. Output poses are
canonical again (B in [0°, 180°]).

Predict: a query on a taught line (within tolerance of its node) gets its
line's fit applied to its own theoretical pose. Any other query takes its
sector, evaluates the four lines at its translation (vertices P1…P4) and
blends their errors with the weights of Eq. 26–34, computed on the unrolled
cylinder slice of radius |L|. The singular cases are defined in `weights`.

`PaperBatchPredictor` predicts vectorised over a batch of queries. The predictor a
model compiles into is `compensation.paper_scalar.PaperPredictor`, which answers a
single query on floats and comes here for the rest; it builds on this module, never
the reverse.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Self

import numpy as np
from numpy.typing import NDArray

from compensation.errors import InputError, Reason
from compensation.grid import SectorGrid, out_of_range
from compensation.kabsch import RigidFit, as_printed, kabsch
from compensation.kinematics import POSE_KEYS, Chain
from compensation.rotations import angle_diff_deg, fold_zyz_deg, nearest_equivalent_zyz_deg
from compensation.teaching import TeachingSet
from config.base import LineFitName
from config.schema import PaperWeights, WorkingRangeConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

METHOD = "paper"
VERTEX_NAMES = ("P1", "P2", "P3", "P4")
# Height and angle index offsets of P1…P4 from the sector's lower node.
_VERTEX_DK = np.array([0, 0, 1, 1])
_VERTEX_DJ = np.array([1, 0, 0, 1])
# Distances (mm on the unrolled slice) below this are a coincidence.
DISTANCE_EPS_MM = 1e-9
# τ + cos β below this is the singular direction of Eq. 32 (P on the segment P0–Pi).
DIRECTION_EPS = 1e-12
# Spreads of a line's theoretical points below these (RMS) determine no rotation:
# positions a few mm off the line (the node tolerance) cannot fix the rotation about
# it, and Euler triplets that differ by the angle jitter only are one point (method §5).
POSITION_MIN_SPREAD_MM = 5.0
ORIENTATION_MIN_SPREAD_DEG = 1.0


@dataclass(frozen=True)
class LineFit:
    """The two fits of one boundary line."""

    height_index: int
    angle_index: int
    points: int
    translation_range_mm: tuple[float, float]
    position: RigidFit
    orientation: RigidFit
    position_rms_mm: float
    orientation_rms_deg: float


@dataclass(frozen=True)
class PaperModel:
    """Per-line fits on a sector grid: what the model file holds."""

    grid: SectorGrid
    lines: dict[tuple[int, int], LineFit]
    unassigned_rows: tuple[int, ...] = ()
    undersized_lines: tuple[tuple[int, int], ...] = ()
    line_fit: LineFitName = "regularized"  # how its lines were fitted (interfaces §13)

    @property
    def taught(self) -> NDArray[np.bool_]:
        """(heights, angles): which boundary lines have a fit."""
        taught = np.zeros(self.grid.shape, dtype=bool)
        for key in self.lines:
            taught[key] = True
        return taught


def chart_poses(
    chain: Chain, height: FloatArray, translation: FloatArray, angle: FloatArray
) -> FloatArray:
    """Theoretical poses (…, 6) with the orientation in the rig's chart."""
    return chain.poses_and_chart(height, translation, angle)[1]


def fit(
    teaching: TeachingSet,
    chain: Chain,
    grid: SectorGrid,
    min_points_per_line: int = 2,
    line_fit: LineFitName = "regularized",
) -> PaperModel:
    """Boundary-line fits of the paper (method §5) for a teaching set.

    `line_fit` "regularized": `kabsch` with the minimum spreads above, a proper rotation;
    "as-printed": the paper's SVD as printed, reflections and noise rotations included,
    which reproduces its tables (interfaces §13)."""
    h, tr, t = teaching.sensors.T
    k, j, near = grid.nearest_node(h, t)
    theoretical = chart_poses(chain, h, tr, t)
    taught = teaching.poses.copy()
    taught[:, 3:] = nearest_equivalent_zyz_deg(taught[:, 3:], theoretical[:, 3:])
    lines: dict[tuple[int, int], LineFit] = {}
    undersized: list[tuple[int, int]] = []
    for key in sorted({(int(a), int(b)) for a, b in zip(k[near], j[near], strict=True)}):
        rows = np.flatnonzero(near & (k == key[0]) & (j == key[1]))
        if len(rows) < min_points_per_line:
            undersized.append(key)
            continue
        if line_fit == "as-printed":
            position = as_printed(theoretical[rows, :3], taught[rows, :3])
            orientation = as_printed(theoretical[rows, 3:], taught[rows, 3:])
        else:
            position = kabsch(theoretical[rows, :3], taught[rows, :3], POSITION_MIN_SPREAD_MM)
            orientation = kabsch(
                theoretical[rows, 3:], taught[rows, 3:], ORIENTATION_MIN_SPREAD_DEG
            )
        res_p = position.apply(theoretical[rows, :3]) - taught[rows, :3]
        res_a = orientation.apply(theoretical[rows, 3:]) - taught[rows, 3:]
        lines[key] = LineFit(
            key[0],
            key[1],
            len(rows),
            (float(tr[rows].min()), float(tr[rows].max())),
            position,
            orientation,
            float(np.sqrt(np.mean(np.sum(res_p**2, axis=1)))),
            float(np.sqrt(np.mean(np.sum(res_a**2, axis=1)))),
        )
    unassigned = tuple(teaching.source_lines[i] for i in np.flatnonzero(~near))
    return PaperModel(grid, lines, unassigned, tuple(undersized), line_fit)


@dataclass(frozen=True)
class Weights:
    distance: FloatArray  # (N, 4) |P Pi| on the unrolled slice, mm
    distance_weight: FloatArray  # λ normalised
    direction_weight: FloatArray  # γ normalised
    weight: FloatArray  # σ


def _normalised_power(values: FloatArray, omega: float) -> FloatArray:
    # Scaled by the row maximum first, so that large ω cannot overflow.
    top = values.max(axis=-1, keepdims=True)
    scaled = (values / top) ** omega
    return np.asarray(scaled / scaled.sum(axis=-1, keepdims=True), dtype=np.float64)


def _share(mask: NDArray[np.bool_]) -> FloatArray:
    # Rows without any flagged entry get zeros; callers select them away.
    return np.asarray(mask / np.maximum(mask.sum(axis=-1, keepdims=True), 1), dtype=np.float64)


def weights(
    point: FloatArray, vertices: FloatArray, centre: FloatArray, params: PaperWeights
) -> Weights:
    """σ of Eq. 26–32 for points (N, 2), vertices (N, 4, 2), sector centres (N, 2).

    Singular cases, each the limit of the regular formula where one exists:

    * P on a vertex (d_i = 0): that vertex takes all of both weights (shared
      equally when the slice collapses several vertices onto P).
    * P at the centre P0 (β undefined): the direction weights are uniform.
    * τ + cos β_i = 0 (P on the segment from P0 to P_i, τ = 1): the direction
      weight goes to the vertices in that direction, shared equally.
    """
    to_vertex = vertices - point[:, None, :]
    to_centre = centre - point
    d = np.sqrt(np.einsum("nij,nij->ni", to_vertex, to_vertex))
    d0 = np.sqrt(np.einsum("nj,nj->n", to_centre, to_centre))
    on_vertex = d <= DISTANCE_EPS_MM
    # The singular cases are rare: their masks are applied only where they occur.
    vertex_rows = on_vertex.any(axis=-1)
    any_vertex = bool(vertex_rows.any())

    safe_d = np.where(on_vertex, 1.0, d) if any_vertex else d
    lam = _normalised_power(1.0 / safe_d, params.omega)

    centre_rows = d0 <= DISTANCE_EPS_MM
    safe_d0 = np.where(centre_rows, 1.0, d0)
    cos_beta = np.einsum("nij,nj->ni", to_vertex, to_centre) / (safe_d * safe_d0[:, None])
    np.clip(cos_beta, -1.0, 1.0, out=cos_beta)
    denominator = params.tau + cos_beta
    singular_direction = denominator <= DIRECTION_EPS
    direction_rows = singular_direction.any(axis=-1)
    if direction_rows.any():
        denominator = np.where(singular_direction, 1.0, denominator)
    gamma = _normalised_power(1.0 / denominator, params.omega)
    if direction_rows.any():
        gamma[direction_rows] = _share(singular_direction[direction_rows])
    if centre_rows.any():
        gamma[centre_rows] = 0.25
    if any_vertex:
        shared = _share(on_vertex[vertex_rows])
        lam[vertex_rows] = shared
        gamma[vertex_rows] = shared

    sigma = params.eta1 * lam + params.eta2 * gamma
    return Weights(d, lam, gamma, sigma)


@dataclass(frozen=True)
class PaperPrediction:
    """A batch of N answers of the paper's method. Refused queries have reason > 0 and
    NaN poses."""

    theoretical: FloatArray  # (N, 6) canonical
    corrected: FloatArray  # (N, 6) canonical
    reason: NDArray[np.int64]  # 0 answered, else a Reason code
    message: list[str | None]
    sector: FloatArray  # (N, 4) height lower, upper, angle lower, upper (NaN: none)
    on_line: FloatArray  # (N, 2) node height, angle (NaN: not on a line)
    vertex_nodes: FloatArray  # (N, 4, 2) height, angle of P1…P4 (NaN: on line)
    weights: Weights  # (N, 4) each (NaN where unused)
    vertex_error: FloatArray  # (N, 4, 6) Δ_i, angles in the query's canonical chart

    @property
    def answered(self) -> NDArray[np.bool_]:
        return np.asarray(self.reason == 0)

    def detail(self, i: int, number: Callable[[float], float]) -> dict[str, object]:
        """How answer `i` came about, JSON-ready: its sector and either the line it is on
        or the four vertices with their weights and errors. `number` rounds the computed
        values (node coordinates are the grid's own)."""
        sector = self.sector[i]
        detail: dict[str, object] = {
            "sector": {
                "height_mm": [float(sector[0]), float(sector[1])],
                "angle_deg": [float(sector[2]), float(sector[3])],
            },
            "on_line": None,
        }
        if not np.isnan(self.on_line[i, 0]):
            detail["on_line"] = {
                "height_mm": float(self.on_line[i, 0]),
                "angle_deg": float(self.on_line[i, 1]),
            }
            return detail
        w = self.weights
        detail["vertices"] = [
            {
                "name": name,
                "height_mm": float(self.vertex_nodes[i, v, 0]),
                "angle_deg": float(self.vertex_nodes[i, v, 1]),
                "distance": number(w.distance[i, v]),
                "distance_weight": number(w.distance_weight[i, v]),
                "direction_weight": number(w.direction_weight[i, v]),
                "weight": number(w.weight[i, v]),
                "error": dict(
                    zip(POSE_KEYS, (number(e) for e in self.vertex_error[i, v]), strict=True)
                ),
            }
            for v, name in enumerate(VERTEX_NAMES)
        ]
        return detail


@dataclass(frozen=True)
class PaperBatchPredictor:
    """A model compiled against its chain, for fast repeated prediction of batches.

    A vertex lies on a grid node at the query's translation. Orientation does not
    depend on a prismatic joint and position is affine in one, so each line's
    error at its node is tabulated once: Δxyz(L) = a + L·b, Δabc constant.
    """

    model: PaperModel
    chain: Chain
    working: WorkingRangeConfig
    taught: NDArray[np.bool_]
    rot_p: FloatArray  # (K, J, 3, 3) position fits per line
    tr_p: FloatArray
    rot_a: FloatArray  # orientation fits per line
    tr_a: FloatArray
    delta_at_0: FloatArray  # (K, J, 6): a, then Δabc
    delta_xyz_per_mm: FloatArray  # (K, J, 3) b

    @classmethod
    def build(cls, model: PaperModel, chain: Chain, working: WorkingRangeConfig) -> Self:
        nk, nj = model.grid.shape
        rot_p = np.broadcast_to(np.eye(3), (nk, nj, 3, 3)).copy()
        tr_p = np.zeros((nk, nj, 3))
        rot_a = rot_p.copy()
        tr_a = np.zeros((nk, nj, 3))
        for (k, j), line in model.lines.items():
            rot_p[k, j], tr_p[k, j] = line.position.rotation, line.position.translation
            rot_a[k, j], tr_a[k, j] = line.orientation.rotation, line.orientation.translation
        h, t = np.meshgrid(model.grid.height_nodes_mm, model.grid.angle_nodes_deg, indexing="ij")
        at_0 = chart_poses(chain, h, np.zeros_like(h), t)
        at_1 = chart_poses(chain, h, np.ones_like(h), t)
        minus_i = rot_p - np.eye(3)
        a = np.einsum("kjab,kjb->kja", minus_i, at_0[..., :3]) + tr_p
        b = np.einsum("kjab,kjb->kja", minus_i, at_1[..., :3] - at_0[..., :3])
        abc = np.einsum("kjab,kjb->kja", rot_a - np.eye(3), at_0[..., 3:]) + tr_a
        at_zero = np.concatenate([a, abc], axis=-1)
        return cls(model, chain, working, model.taught, rot_p, tr_p, rot_a, tr_a, at_zero, b)

    @property
    def method(self) -> str:
        return METHOD

    def _complete(self, k: IntArray, j: IntArray) -> NDArray[np.bool_]:
        """Whether all four boundary lines of sectors (k, j) are taught."""
        t = self.taught
        return np.asarray(t[k, j] & t[k + 1, j] & t[k, j + 1] & t[k + 1, j + 1])

    def _on_line(self, k: IntArray, j: IntArray, chart: FloatArray) -> FloatArray:
        xyz = np.einsum("nab,nb->na", self.rot_p[k, j], chart[:, :3]) + self.tr_p[k, j]
        abc = np.einsum("nab,nb->na", self.rot_a[k, j], chart[:, 3:]) + self.tr_a[k, j]
        return np.concatenate([xyz, abc], axis=-1)

    def predict(self, sensors: FloatArray, params: PaperWeights) -> PaperPrediction:
        """Compensated poses for queries (N, 3) of corrected h, l, θ."""
        q = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != 3:
            raise InputError(f"queries must be (N, 3) height, translation, angle; got {q.shape}")
        n = len(q)
        grid, taught = self.model.grid, self.taught
        hn, an = grid.height_nodes_mm, grid.angle_nodes_deg
        bad, messages = out_of_range(q, self.working)
        reason = np.where(bad, int(Reason.OUT_OF_RANGE), 0).astype(np.int64)
        ok = ~bad
        # Refused queries are evaluated at a harmless stand-in and masked out after.
        hs, ls, ts = (np.where(ok[:, None], q, 0.0) if bad.any() else q).T

        theo_canon, theo = self.chain.poses_and_chart(hs, ls, ts)
        corrected_chart = np.full((n, 6), np.nan)

        # On a taught line: the line's own fit on the query's theoretical pose.
        kn, jn, near = grid.nearest_node(hs, ts)
        on_line = ok & near & taught[kn, jn]
        if on_line.any():
            corrected_chart[on_line] = self._on_line(kn[on_line], jn[on_line], theo[on_line])

        # Inside a sector: prefer the containing one, then neighbours across an edge.
        interior = ok & ~on_line
        k0, j0 = grid.containing_sector(hs, ts)
        sec_k = np.where(interior & self._complete(k0, j0), k0, -1)
        sec_j = j0.copy()
        if (interior & (sec_k < 0)).any():
            for ck, cj in grid.neighbour_sectors(hs, ts, k0, j0):
                take = interior & (sec_k < 0) & self._complete(ck, cj)
                sec_k[take], sec_j[take] = ck[take], cj[take]
        untaught = interior & (sec_k < 0)
        for i in np.flatnonzero(untaught):
            messages[i] = (
                f"no compensation for height {q[i, 0]:g} mm, angle {q[i, 2]:g}°: the sector "
                f"H {hn[k0[i]]:g}…{hn[k0[i] + 1]:g} mm, θ {an[j0[i]]:g}…{an[j0[i] + 1]:g}° "
                "has boundary lines that were never taught"
            )
        reason[untaught] = int(Reason.NO_COMPENSATION)
        inside = interior & ~untaught

        sector = np.full((n, 4), np.nan)
        sector[on_line] = np.column_stack([hn[k0], hn[k0 + 1], an[j0], an[j0 + 1]])[on_line]
        vertex_nodes = np.full((n, 4, 2), np.nan)
        vertex_error = np.full((n, 4, 6), np.nan)
        w_all = Weights(*(np.full((n, 4), np.nan) for _ in range(4)))
        all_inside = bool(inside.all())

        if inside.any():
            # All inside is the common case; a slice spares the gathers and scatters.
            idx: slice | IntArray = slice(None) if all_inside else np.flatnonzero(inside)
            k, j = sec_k[idx], sec_j[idx]
            vk = k[:, None] + _VERTEX_DK  # (m, 4)
            vj = j[:, None] + _VERTEX_DJ
            v_h, v_t = hn[vk], an[vj]
            l_m = ls[idx]
            delta = self.delta_at_0[vk, vj]  # (m, 4, 6), a fresh array
            delta[..., :3] += l_m[:, None, None] * self.delta_xyz_per_mm[vk, vj]
            radius = np.abs(l_m)
            point = np.column_stack([radius * np.radians(ts[idx]), hs[idx]])
            verts = np.stack([radius[:, None] * np.radians(v_t), v_h], axis=-1)
            centre = np.column_stack(
                [radius * np.radians((an[j] + an[j + 1]) / 2.0), (hn[k] + hn[k + 1]) / 2.0]
            )
            w = weights(point, verts, centre, params)
            corrected_chart[idx] = theo[idx] + np.einsum("ni,nij->nj", w.weight, delta)

            sector[idx] = np.column_stack([hn[k], hn[k + 1], an[j], an[j + 1]])
            if all_inside:
                vertex_nodes = np.stack([v_h, v_t], axis=-1)
                vertex_error = _to_query_chart(delta, theo_canon, theo)
                w_all = w
            else:
                vertex_nodes[idx] = np.stack([v_h, v_t], axis=-1)
                vertex_error[idx] = _to_query_chart(delta, theo_canon[idx], theo[idx])
                for name in ("distance", "distance_weight", "direction_weight", "weight"):
                    getattr(w_all, name)[idx] = getattr(w, name)

        answered = reason == 0
        corrected = np.full((n, 6), np.nan)
        corrected[answered, :3] = corrected_chart[answered, :3]
        corrected[answered, 3:] = fold_zyz_deg(corrected_chart[answered, 3:])
        theoretical = np.where(ok[:, None], theo_canon, np.nan)
        on_line_nodes = np.full((n, 2), np.nan)
        on_line_nodes[on_line] = np.column_stack([hn[kn[on_line]], an[jn[on_line]]])
        return PaperPrediction(
            theoretical,
            corrected,
            reason,
            messages,
            sector,
            on_line_nodes,
            vertex_nodes,
            w_all,
            vertex_error,
        )


def _to_query_chart(delta: FloatArray, canonical: FloatArray, chart: FloatArray) -> FloatArray:
    """Vertex errors (m, 4, 6) re-expressed for a reader of the query's canonical pose.

    Where the canonical triplet is the other Z-Y-Z branch of the chart triplet
    (A + 180°, −B, C + 180°), a change of B changes canonical B the other way.
    """
    same = np.abs(angle_diff_deg(canonical[:, 4], chart[:, 4])) < 1e-6
    flipped = ~same & (np.abs(angle_diff_deg(canonical[:, 4], -chart[:, 4])) < 1e-6)
    out = delta.copy()
    out[flipped, :, 4] = -out[flipped, :, 4]
    return out
