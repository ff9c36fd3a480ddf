"""Commissioning commands: `rodfeed plan`, `rodfeed simulate`, `rodfeed evaluate`.

`plan` proposes sensor positions to teach; `simulate` lets the simulated rig
"teach" them (its truth plus teaching noise) or give the true poses of a
held-out set; `evaluate` fits each method on a teaching set, predicts a
held-out set and prints its errors (the page a commissioning engineer reads,
with `--report DIR`, is `gateway.commissioning.report`'s). All file writes are atomic; the
numbers come from `compensation.evaluation`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compensation import registry
from compensation.errors import Reason
from compensation.evaluation import point_errors, pose_errors
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.grid import SectorGrid, out_of_range
from compensation.kinematics import Chain
from compensation.methods import FitCache, FittedPrediction, Step
from compensation.planning import plan_poses
from compensation.teaching import (
    MAX_QUERY_BYTES,
    MAX_TEACHING_BYTES,
    SENSOR_COLUMNS,
    QuerySet,
    TeachingSet,
    check_sensor_value,
    format_query_csv,
    parse_query_csv,
    parse_teaching_csv,
)
from config.base import METHOD_NAMES
from config.schema import RodfeedConfig
from drivers.files import write_atomic
from drivers.sim.sensors import SensorTruth
from drivers.sim.truth import GroundTruth, Structure, teach_positions
from gateway.commissioning.report import Refusals, ReportData
from gateway.shared import fitting, inputs, models
from gateway.shared.inputs import BadInputError
from gateway.shared.poses import number

if TYPE_CHECKING:
    pass

PAPER_TEACH_L_MM = (-110.0, 0.0, 220.0, 440.0)
DEFAULT_METHODS = METHOD_NAMES


# --- plan -----------------------------------------------------------------------------


# Random held-out positions stay this far inside the working range, so that the
# encoders' small errors do not read a true edge position as just outside it.
RANDOM_MARGIN = (1.0, 1.0, 0.2)


def plan(
    config: RodfeedConfig,
    budget: int | None,
    seed: int,
    grid: bool,
    random: int | None = None,
    *,
    progress: Callable[[int], Step] | None = None,
) -> np.ndarray:
    """Sensor positions to teach: a plan of `budget` poses, the paper's full grid, or
    `random` uniformly drawn positions (a held-out set). `progress` (given the number of
    steps, the planned poses) is told each pose as it is chosen."""
    if random is not None:
        if random < 1:
            raise BadInputError("plan: --random needs at least 1 pose")
        working = config.working_range
        rng = np.random.default_rng(seed)
        boxes = (working.height_mm, working.translation_mm, working.angle_deg)
        drawn = np.empty((0, 3))
        while len(drawn) < random:
            batch = np.column_stack(
                [
                    rng.uniform(b.min + m, b.max - m, 2 * random)
                    for b, m in zip(boxes, RANDOM_MARGIN, strict=True)
                ]
            )
            bad, _ = out_of_range(batch, working)
            drawn = np.vstack([drawn, batch[~bad]])
        return drawn[:random]
    if grid:
        nodes = SectorGrid.from_config(config.sectors, config.working_range)
        h, t, length = np.meshgrid(
            nodes.height_nodes_mm, nodes.angle_nodes_deg, PAPER_TEACH_L_MM, indexing="ij"
        )
        return np.column_stack([h.ravel(), length.ravel(), t.ravel()])
    if budget is None:
        raise BadInputError("plan: give --budget N (or --grid for the paper's full grid)")
    return plan_poses(
        budget,
        Chain.from_config(config.rig),
        config.working_range,
        seed,
        mm_per_deg=config.compensation.identification_mm_per_deg,
        support_scale=np.array(config.compensation.support_scale.as_tuple()),
        max_support_distance=config.compensation.max_support_distance,
        step=None if progress is None else progress(budget),
    )


def write_plan(sensors: np.ndarray, out: Path | None) -> str | None:
    text = format_query_csv(sensors)
    if out is None:
        return text
    write_atomic(out, text)
    return None


# --- simulate -------------------------------------------------------------------------


def simulate(
    config: RodfeedConfig, queries_path: Path, *, seed: int, structure: Structure, exact: bool
) -> TeachingSet:
    """What the simulated rig's operator would record at these true sensor positions.

    The sensor columns are what the gateway reads (the encoders' true coefficient and
    zero errors, corrected with the configured calibration); the poses are the truth,
    plus teaching noise unless `exact` (then it is a held-out set: its poses ARE truth).
    """
    queries = parse_query_csv(inputs.read_input(queries_path, MAX_QUERY_BYTES), str(queries_path))
    _check_reachable(queries, config, str(queries_path))
    true_values = queries.sensors
    truth = GroundTruth.from_seed(config.rig, seed, structure)
    sensors = SensorTruth.from_config(config.sensors, seed)
    rng = np.random.default_rng(seed + 1)
    return teach_positions(true_values, truth, sensors, config.sensors, rng, exact=exact)


def _check_reachable(queries: QuerySet, config: RodfeedConfig, source: str) -> None:
    """The simulated rig goes only where its encoders can read: a position beyond a
    sensor's plausible range has no count (and would make a teaching file that no
    command reads back)."""
    for values, line in zip(queries.sensors, queries.source_lines, strict=True):
        for value, column in zip(values, SENSOR_COLUMNS, strict=True):
            check_sensor_value(float(value), column, config.sensors, line, source)


# --- evaluate -------------------------------------------------------------------------


# Longer than a screen: read, fit every method, judge each on the held-out poses: one pass
# whose steps share the parsed files.
def evaluate(
    config: RodfeedConfig,
    teach_path: Path,
    heldout_path: Path,
    method_names: list[str],
    progress: Callable[[int], Step] | None = None,
) -> tuple[list[dict[str, Any]], ReportData]:
    """One JSON-ready line per method, and the data the report plots. `progress`, given
    the number of steps (each method's fit steps and its prediction), is told each."""
    teaching = parse_teaching_csv(
        inputs.read_input(teach_path, MAX_TEACHING_BYTES), str(teach_path), config.sensors
    )
    heldout = parse_teaching_csv(
        inputs.read_input(heldout_path, MAX_TEACHING_BYTES), str(heldout_path), config.sensors
    )
    chain = Chain.from_config(config.rig)
    theoretical = chain.poses(*heldout.sensors.T)
    lines: list[dict[str, Any]] = [
        _line("theoretical", theoretical, heldout.poses, {"taught_poses": 0})
    ]
    predicted: dict[str, np.ndarray] = {"theoretical": theoretical}
    refusals: dict[str, Refusals] = {}
    for name in method_names:
        if name not in fitting.METHODS:
            raise BadInputError(
                f"--method: unknown method {name!r} (known: {', '.join(fitting.METHODS)})"
            )
    total = sum(registry.fit_steps(name, len(teaching)) + 1 for name in method_names)
    step = None if progress is None else progress(total)
    cache = FitCache(teaching)  # one identification, one GP, for every method
    for name in method_names:
        started = time.perf_counter()
        # In memory, with the checks a model file gets on load (interfaces §14).
        try:
            fitted = fitting.fit_model(
                config,
                teaching,
                name,
                str(teach_path),
                None if step is None else _labelled(step, name),
                cache=cache,
            )
        except BadInputError as exc:
            lines.append({"method": name, "error": str(exc)})
            continue
        predictor = models.checked_predictor(config, fitted, f"the {name} model of {teach_path}")
        fit_s = time.perf_counter() - started
        if step is not None:
            step(f"{name}: predicting {len(heldout)} held-out poses")
        result = predictor.predict(heldout.sensors, config.compensation.paper)
        picked = fitted.method
        label = name if picked == name else f"{name} ({picked})"
        predicted[label] = result.corrected
        extra: dict[str, Any] = {"taught_poses": len(teaching), "fit_s": round(fit_s, 2)}
        if picked != name:  # `auto`: which model it picked, and why
            extra["picked"] = picked
            extra["choice"] = fitted.summary(name, len(teaching), number).get("choice")
        refused = {int(r): int(np.sum(result.reason == r)) for r in np.unique(result.reason) if r}
        if refused:
            extra["refused_by_reason"] = refused
        if isinstance(predictor, KinematicGPPredictor) and isinstance(result, FittedPrediction):
            refusals[label] = _refusals(predictor, heldout, result)
        lines.append(_line(name, result.corrected, heldout.poses, extra))
    return lines, ReportData(heldout, teaching, predicted, refusals)


def _refusals(
    predictor: KinematicGPPredictor, heldout: TeachingSet, result: FittedPrediction
) -> Refusals:
    """What a fitted method would have answered where its validity refused (0x84): the
    evidence that it refuses where it would have been wrong. Never for a feed. Only the
    refused poses are predicted again, unchecked; out-of-range ones (0x82) stay out."""
    refused = np.asarray(result.reason == int(Reason.NO_COMPENSATION))
    corrected = result.corrected.copy()
    if refused.any():
        corrected[refused] = predictor.unchecked(heldout.sensors[refused]).corrected
    position_mm, _ = point_errors(corrected, heldout.poses)
    return Refusals(
        position_mm,
        refused,
        result.support_distance,
        result.uncertainty_mm,
        predictor.max_support_distance,
        predictor.max_std_mm,
    )


def _labelled(step: Step, name: str) -> Step:
    return lambda what: step(f"{name}: {what}")


def _line(
    method: str, predicted: np.ndarray, truth: np.ndarray, extra: dict[str, Any]
) -> dict[str, Any]:
    metrics = pose_errors(predicted, truth)
    return {"method": method, **extra, **_rounded(metrics)}


def _rounded(metrics: Mapping[str, object]) -> dict[str, object]:
    return {k: _rounded_value(v) for k, v in metrics.items()}


def _rounded_value(value: object) -> object:
    if isinstance(value, dict):
        return _rounded(value)
    if isinstance(value, float):
        return None if not np.isfinite(value) else number(value)
    return value
