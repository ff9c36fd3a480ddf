"""The paper's prediction for one query on floats (`compensation.scalar`), and
`PaperPredictor`, the predictor a paper model compiles into.

A feed asks for one pose, on which the vectorised path would spend most of its time
in numpy's fixed cost per call. `PaperPredictor.predict` comes here for a single query
and gets the same `PaperPrediction` as the vectorised path of
`paper.PaperBatchPredictor` (to round-off), or None for what this path does not
repeat: a refused query (out of range, an untaught sector), a sector taken from a
neighbour across an edge, and the singular weights of `paper.weights` (on a vertex,
at the centre, on the segment to a vertex). The vectorised path defines those. This
module builds on `compensation.paper`, never the reverse.
"""

from __future__ import annotations

import functools
import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from compensation import paper
from compensation.kinematics import Chain
from compensation.scalar import (
    ScalarChain,
    fold,
    in_working_range,
    mat,
    matvec,
    nearest_branch,
    wrap,
)
from config.schema import PaperWeights, WorkingRangeConfig

_DK, _DJ = (0, 0, 1, 1), (1, 0, 0, 1)  # paper._VERTEX_DK, _VERTEX_DJ: P1…P4


@dataclass(frozen=True)
class Tables:
    """A compiled paper model's tables as Python floats, made once per predictor."""

    chain: ScalarChain
    heights: list[float]
    angles: list[float]
    taught: list[list[bool]]
    delta_at_0: list[list[list[float]]]  # (K, J, 6)
    delta_per_mm: list[list[list[float]]]  # (K, J, 3)
    on_line_height_mm: float
    on_line_angle_deg: float

    @classmethod
    def of(cls, predictor: paper.PaperBatchPredictor) -> Tables:
        grid = predictor.model.grid
        return cls(
            ScalarChain.from_chain(predictor.chain),
            grid.height_nodes_mm.tolist(),
            grid.angle_nodes_deg.tolist(),
            predictor.taught.tolist(),
            predictor.delta_at_0.tolist(),
            predictor.delta_xyz_per_mm.tolist(),
            grid.on_line_height_mm,
            grid.on_line_angle_deg,
        )

    def complete(self, k: int, j: int) -> bool:
        t = self.taught
        return t[k][j] and t[k + 1][j] and t[k][j + 1] and t[k + 1][j + 1]


def _nearest(nodes: list[float], value: float) -> int:
    upper = min(max(bisect_left(nodes, value), 1), len(nodes) - 1)
    return upper if abs(nodes[upper] - value) < abs(value - nodes[upper - 1]) else upper - 1


def _containing(nodes: list[float], value: float) -> int:
    return min(max(bisect_right(nodes, value) - 1, 0), len(nodes) - 2)


def _normalised_power(values: list[float], omega: float) -> list[float]:
    top = max(values)
    scaled = [(v / top) ** omega for v in values]
    total = sum(scaled)
    return [v / total for v in scaled]


def predict_one(
    predictor: paper.PaperBatchPredictor,
    tables: Tables,
    query: tuple[float, float, float],
    params: PaperWeights,
) -> paper.PaperPrediction | None:
    h, l_mm, t = query
    if not in_working_range(query, predictor.working):
        return None
    canon = tables.chain.pose(h, l_mm, t)
    chart = canon[:3] + list(nearest_branch(canon[3:], tables.chain.chart_reference_deg))
    hn, an = tables.heights, tables.angles
    k0, j0 = _containing(hn, h), _containing(an, t)
    sector = [hn[k0], hn[k0 + 1], an[j0], an[j0 + 1]]
    nan4 = [math.nan] * 4
    kn, jn = _nearest(hn, h), _nearest(an, t)
    near = (
        abs(h - hn[kn]) <= tables.on_line_height_mm and abs(t - an[jn]) <= tables.on_line_angle_deg
    )
    if near and tables.taught[kn][jn]:
        xyz = matvec(mat(predictor.rot_p[kn, jn]), chart[:3])
        abc = matvec(mat(predictor.rot_a[kn, jn]), chart[3:])
        tp, ta = predictor.tr_p[kn, jn].tolist(), predictor.tr_a[kn, jn].tolist()
        corrected = [xyz[i] + tp[i] for i in range(3)] + [abc[i] + ta[i] for i in range(3)]
        return _prediction(
            canon,
            corrected,
            sector,
            on_line=[hn[kn], an[jn]],
            nodes=None,
            weights=(nan4, nan4, nan4, nan4),
            deltas=None,
        )
    if not tables.complete(k0, j0):
        return None  # a neighbour across an edge, or refused: the vectorised path says
    radius = abs(l_mm)
    px, py = radius * math.radians(t), h
    cx = radius * math.radians((an[j0] + an[j0 + 1]) / 2.0) - px
    cy = (hn[k0] + hn[k0 + 1]) / 2.0 - py
    d0 = math.sqrt(cx * cx + cy * cy)
    if d0 <= paper.DISTANCE_EPS_MM:
        return None
    nodes, d, cos_beta = [], [], []
    for dk, dj in zip(_DK, _DJ, strict=True):
        vh, vt = hn[k0 + dk], an[j0 + dj]
        nodes.append([vh, vt])
        vx, vy = radius * math.radians(vt) - px, vh - py
        di = math.sqrt(vx * vx + vy * vy)
        if di <= paper.DISTANCE_EPS_MM:
            return None
        d.append(di)
        cos_beta.append(min(max((vx * cx + vy * cy) / (di * d0), -1.0), 1.0))
    denominator = [params.tau + c for c in cos_beta]
    if min(denominator) <= paper.DIRECTION_EPS:
        return None
    lam = _normalised_power([1.0 / di for di in d], params.omega)
    gamma = _normalised_power([1.0 / x for x in denominator], params.omega)
    sigma = [params.eta1 * a + params.eta2 * b for a, b in zip(lam, gamma, strict=True)]
    deltas = []
    for dk, dj in zip(_DK, _DJ, strict=True):
        at_0, per_mm = tables.delta_at_0[k0 + dk][j0 + dj], tables.delta_per_mm[k0 + dk][j0 + dj]
        deltas.append([at_0[i] + l_mm * per_mm[i] for i in range(3)] + at_0[3:])
    corrected = [chart[c] + sum(sigma[v] * deltas[v][c] for v in range(4)) for c in range(6)]
    # As paper._to_query_chart: on the other Z-Y-Z branch a change of B is the opposite.
    same = abs(wrap(canon[4] - chart[4])) < 1e-6
    if not same and abs(wrap(canon[4] + chart[4])) < 1e-6:
        for delta in deltas:
            delta[4] = -delta[4]
    return _prediction(
        canon,
        corrected,
        sector,
        on_line=None,
        nodes=nodes,
        weights=(d, lam, gamma, sigma),
        deltas=deltas,
    )


def _prediction(
    canon: list[float],
    corrected_chart: list[float],
    sector: list[float],
    *,
    on_line: list[float] | None,
    nodes: list[list[float]] | None,
    weights: tuple[list[float], list[float], list[float], list[float]],
    deltas: list[list[float]] | None,
) -> paper.PaperPrediction:
    corrected = corrected_chart[:3] + list(fold(corrected_chart[3:]))
    return paper.PaperPrediction(
        np.array([canon]),
        np.array([corrected]),
        np.zeros(1, dtype=np.int64),
        [None],
        np.array([sector]),
        np.array([on_line if on_line is not None else [math.nan, math.nan]]),
        np.array([nodes]) if nodes is not None else np.full((1, 4, 2), math.nan),
        paper.Weights(*(np.array([w]) for w in weights)),
        np.array([deltas]) if deltas is not None else np.full((1, 4, 6), math.nan),
    )


class PaperPredictor(paper.PaperBatchPredictor):
    """The compiled model of the paper's method: one query on floats where
    `predict_one` answers it, else (a batch, a refusal, a rare case) the vectorised
    path."""

    @functools.cached_property
    def scalar_tables(self) -> Tables:
        """The tables of the one-query path, made once."""
        return Tables.of(self)

    def predict(self, sensors: NDArray[np.float64], params: PaperWeights) -> paper.PaperPrediction:
        """Compensated poses for queries (N, 3) of corrected h, l, θ."""
        q = np.atleast_2d(np.asarray(sensors, dtype=np.float64))
        if q.shape == (1, 3):  # a feed: on floats
            h, tr, t = q[0].tolist()
            one = predict_one(self, self.scalar_tables, (h, tr, t), params)
            if one is not None:
                return one
        return super().predict(q, params)


def predict(
    model: paper.PaperModel,
    chain: Chain,
    working: WorkingRangeConfig,
    params: PaperWeights,
    sensors: NDArray[np.float64],
) -> paper.PaperPrediction:
    """Compensated poses for queries (N, 3); compiles the model first (see `PaperPredictor`)."""
    return PaperPredictor.build(model, chain, working).predict(sensors, params)
