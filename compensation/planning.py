"""Which poses to teach: a plan that conditions the identification and covers the range.

Candidates are a scrambled Sobol set over the working range box, without the
excluded boxes. The plan is built greedily: each step adds the candidate with the
best sum of

* its D-optimal gain, log det(M + JᵢᵀJᵢ) − log det(M), with Jᵢ the identification
  Jacobian rows (6 per pose) at the nominal rig over the parameters that the data
  can separate, and M the information of the poses chosen so far (plus a small
  ridge, so that the first steps are defined), normalised by the best gain; and
* a maximin coverage term: its distance to the nearest chosen pose, in steps of the
  support scale (the unit in which the validity refuses, `compensation.validity`),
  normalised by the largest such distance; while some candidate is still farther
  than `COVER_MARGIN` of the support distance from every chosen pose, it weighs
  `COVER_FIRST` times more,

weighted by `coverage_weight`. D-optimality alone piles poses on the corners, where
the lever arms are longest; the coverage term keeps the residual model fed.
Deterministic for a seed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from compensation.errors import InputError
from compensation.grid import out_of_range
from compensation.kinematics import Chain, rig_from_chain
from compensation.uncertainty import jacobian_for_planning
from compensation.validity import SHIPPED_SUPPORT_SCALE
from config.schema import (
    IDENTIFICATION_MM_PER_DEG,
    CompensationConfig,
    RigConfig,
    WorkingRangeConfig,
)

FloatArray = NDArray[np.float64]

CANDIDATES_LOG2 = 11  # 2048 Sobol candidates
RIDGE = 1e-6  # relative to the mean diagonal of the full candidate information
COVERAGE_WEIGHT = 1.0
DEFAULT_MAX_SUPPORT = CompensationConfig().max_support_distance
# Until every candidate is within this share of the support distance of a chosen pose,
# coverage weighs this many times more: first a plan the validity answers everywhere,
# then conditioning (12 poses: 92 % of the range answered without it, 99.9 % with).
COVER_MARGIN = 0.9
COVER_FIRST = 3.0


def _bounds(working: WorkingRangeConfig) -> tuple[FloatArray, FloatArray]:
    boxes = (working.height_mm, working.translation_mm, working.angle_deg)
    return np.array([b.min for b in boxes]), np.array([b.max for b in boxes])


def plan_poses(
    budget: int,
    chain: Chain | RigConfig,
    working: WorkingRangeConfig,
    seed: int = 0,
    *,
    coverage_weight: float = COVERAGE_WEIGHT,
    mm_per_deg: float = IDENTIFICATION_MM_PER_DEG,
    support_scale: FloatArray | None = None,
    max_support_distance: float | None = None,
    step: Callable[[str], None] | None = None,
) -> FloatArray:
    """`budget` sensor positions (N, 3) height mm, translation mm, angle degrees to teach.

    `chain`: the nominal chain (or the rig configuration it comes from); `mm_per_deg`:
    the identification's weight of orientation (`[compensation]
    identification_mm_per_deg`; the shipped value when a caller has no configuration);
    `support_scale`, `max_support_distance`: one step (3,) of the support distance and
    where the validity refuses (`[compensation] support_scale`, `max_support_distance`;
    the shipped ones when None). Coverage is measured in those steps, so
    that a plan spreads where the validity would refuse: in the unit cube a 180° range of
    θ counted like 400 mm of H, and 12 poses left 22 % of the range unanswered."""
    rig = chain if isinstance(chain, RigConfig) else rig_from_chain(chain)
    if budget < 1:
        raise InputError(f"a plan needs a budget of at least 1 pose, got {budget}")
    low, high = _bounds(working)
    # scipy.stats takes 0.4-0.8 s to import (every distribution): only when planning.
    from scipy.stats import qmc  # noqa: PLC0415

    sample = qmc.Sobol(d=3, scramble=True, seed=seed).random_base2(CANDIDATES_LOG2)
    # The box's corners and edge midpoints belong to the candidates: the lever arms.
    corners = (
        np.array(np.meshgrid([0.0, 0.5, 1.0], [0.0, 0.5, 1.0], [0.0, 0.5, 1.0])).reshape(3, -1).T
    )
    unit = np.vstack([corners, sample])
    candidates = low + unit * (high - low)
    bad, _ = out_of_range(candidates, working)
    candidates = candidates[~bad]
    if len(candidates) < budget:
        raise InputError("the working range leaves too few reachable candidate poses")
    jac, _ = jacobian_for_planning(rig, candidates, mm_per_deg=mm_per_deg)
    p = jac.shape[1]
    blocks = jac.reshape(len(candidates), 6, p)
    blocks_t = np.ascontiguousarray(blocks.transpose(0, 2, 1))
    full = np.einsum("cri,crj->ij", blocks, blocks)
    info = np.eye(p) * RIDGE * float(np.trace(full)) / p
    scale = np.asarray(SHIPPED_SUPPORT_SCALE if support_scale is None else support_scale)
    if scale.shape != (3,) or not np.all(scale > 0):
        raise InputError("the support scale must be three positive steps (H, L, θ)")
    steps = candidates / scale
    limit = DEFAULT_MAX_SUPPORT if max_support_distance is None else max_support_distance
    if not limit > 0:
        raise InputError("the support distance of a plan must be positive")
    reach = COVER_MARGIN * limit
    chosen: list[int] = []
    nearest = np.full(len(candidates), np.inf)
    available = np.ones(len(candidates), dtype=bool)
    for k in range(budget):
        if step is not None:
            step(f"pose {k + 1} of {budget}")
        inv = np.linalg.inv(info)
        a = (blocks @ inv) @ blocks_t
        _, logdet = np.linalg.slogdet(np.eye(6) + a)
        gain = logdet - logdet[available].min()
        score = gain / max(float(gain[available].max()), 1e-300)
        if chosen:
            farthest = max(float(nearest[available].max()), 1e-300)
            weight = coverage_weight * (COVER_FIRST if farthest > reach else 1.0)
            score = score + weight * nearest / farthest
        score = np.where(available, score, -np.inf)
        best = int(np.argmax(score))
        chosen.append(best)
        available[best] = False
        info = info + blocks[best].T @ blocks[best]
        nearest = np.minimum(nearest, np.linalg.norm(steps - steps[best], axis=1))
    return np.asarray(candidates[chosen], dtype=np.float64)
