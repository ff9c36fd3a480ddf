"""Commissioning commands: `rodfeed plan`, `rodfeed simulate`, `rodfeed evaluate`.

`plan` proposes sensor positions to teach; `simulate` lets the simulated rig
"teach" them (its truth plus teaching noise) or give the true poses of a
held-out set; `evaluate` fits each method on a teaching set, predicts a
held-out set and prints its errors, and with `--report DIR` writes the page a
commissioning engineer reads (Markdown with PNG plots). All file writes are
atomic; the numbers come from `compensation.evaluation`.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compensation import methods
from compensation.evaluation import point_errors, pose_errors
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.planning import plan_poses
from compensation.teaching import (
    SENSOR_COLUMNS,
    QuerySet,
    TeachingSet,
    check_sensor_value,
    format_query_csv,
    parse_query_csv,
    parse_teaching_csv,
)
from config.schema import METHOD_NAMES, RodfeedConfig
from drivers.files import FileStoreError, write_atomic
from drivers.sim.sensors import SensorTruth
from drivers.sim.truth import GroundTruth, Structure, teach_positions
from gateway import offline
from gateway.offline import BadInputError, number

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PAPER_TEACH_L_MM = (-110.0, 0.0, 220.0, 440.0)
DEFAULT_METHODS = METHOD_NAMES


# --- plan -----------------------------------------------------------------------------


# Random held-out positions stay this far inside the working range, so that the
# encoders' small errors do not read a true edge position as just outside it.
RANDOM_MARGIN = (1.0, 1.0, 0.2)


def plan(
    config: RodfeedConfig, budget: int | None, seed: int, grid: bool, random: int | None = None
) -> np.ndarray:
    """Sensor positions to teach: a plan of `budget` poses, the paper's full grid, or
    `random` uniformly drawn positions (a held-out set)."""
    if random is not None:
        if random < 1:
            raise BadInputError("plan: --random needs at least 1 pose")
        working = config.working_range
        rng = np.random.default_rng(seed)
        boxes = (working.height_mm, working.translation_mm, working.angle_deg)
        drawn = np.empty((0, 3))
        from compensation.grid import out_of_range  # noqa: PLC0415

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
    queries = parse_query_csv(offline.read_input(queries_path), str(queries_path))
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


@dataclass(frozen=True)
class ReportData:
    """What the report plots: both sets, and each method's predicted held-out poses."""

    heldout: TeachingSet
    teaching: TeachingSet
    predicted: dict[str, np.ndarray]


def evaluate(
    config: RodfeedConfig, teach_path: Path, heldout_path: Path, method_names: list[str]
) -> tuple[list[dict[str, Any]], ReportData]:
    """One JSON-ready line per method, and the data the report plots."""
    teaching = parse_teaching_csv(offline.read_input(teach_path), str(teach_path), config.sensors)
    heldout = parse_teaching_csv(
        offline.read_input(heldout_path), str(heldout_path), config.sensors
    )
    chain = Chain.from_config(config.rig)
    theoretical = chain.poses(*heldout.sensors.T)
    lines: list[dict[str, Any]] = [
        _line("theoretical", theoretical, heldout.poses, {"taught_poses": 0})
    ]
    predicted: dict[str, np.ndarray] = {"theoretical": theoretical}
    for name in method_names:
        if name not in offline.METHODS:
            raise BadInputError(
                f"--method: unknown method {name!r} (known: {', '.join(offline.METHODS)})"
            )
    for name in method_names:
        started = time.perf_counter()
        # In memory, with the checks a model file gets on load (interfaces §14).
        try:
            fitted = offline.fit_model(config, teaching, name, str(teach_path))
        except BadInputError as exc:
            lines.append({"method": name, "error": str(exc)})
            continue
        predictor = offline.checked_predictor(config, fitted, f"the {name} model of {teach_path}")
        fit_s = time.perf_counter() - started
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
        lines.append(_line(name, result.corrected, heldout.poses, extra))
    return lines, ReportData(heldout, teaching, predicted)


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


# --- report ---------------------------------------------------------------------------


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.3f}"


def _save(fig: Figure, path: Path) -> None:
    import matplotlib.pyplot as plt  # noqa: PLC0415

    try:
        fig.savefig(path, dpi=90)
    except OSError as exc:
        raise FileStoreError(f"cannot write {path}: {exc.strerror or exc}") from exc
    finally:
        plt.close(fig)


def write_report(
    config: RodfeedConfig,
    directory: Path,
    lines: list[dict[str, Any]],
    data: ReportData,
    sources: tuple[Path, Path],
) -> Path:
    """A Markdown page with PNG plots: error maps over θ and H at a few L, per method,
    and error against distance to the nearest taught pose."""
    import matplotlib  # noqa: PLC0415 - only the report needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FileStoreError(f"cannot write {directory}: {exc.strerror or exc}") from exc
    heldout, teaching, predicted = data.heldout, data.teaching, data.predicted
    truth = heldout.poses
    sensors = heldout.sensors
    working = config.working_range
    bands = np.linspace(working.translation_mm.min, working.translation_mm.max, 4)
    images: list[tuple[str, str]] = []

    for label, poses in predicted.items():
        position, _ = point_errors(poses, truth)
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.6), sharey=True, constrained_layout=True)
        vmax = float(np.nanpercentile(position, 98)) if np.isfinite(position).any() else 1.0
        for ax, lo, hi in zip(axes, bands[:-1], bands[1:], strict=True):
            sel = (sensors[:, 1] >= lo) & (sensors[:, 1] <= hi)
            scatter = ax.scatter(
                sensors[sel, 2],
                sensors[sel, 0],
                c=position[sel],
                s=9,
                cmap="viridis",
                vmin=0.0,
                vmax=max(vmax, 1e-6),
            )
            taught = (teaching.sensors[:, 1] >= lo) & (teaching.sensors[:, 1] <= hi)
            ax.scatter(
                teaching.sensors[taught, 2],
                teaching.sensors[taught, 0],
                marker="x",
                c="red",
                s=14,
                linewidths=0.8,
                label="taught",
            )
            ax.set_title(f"L {lo:.0f}…{hi:.0f} mm")
            ax.set_xlabel("θ (°)")
        axes[0].set_ylabel("H (mm)")
        fig.colorbar(scatter, ax=axes, label="position error (mm)")
        fig.suptitle(f"{label}: position error over θ and H")
        name = f"map-{label.replace(' ', '').replace('(', '-').replace(')', '')}.png"
        name = name.replace("+", "_")
        _save(fig, directory / name)
        images.append((label, name))

    scale = config.compensation.support_scale
    if len(teaching):
        distance = methods.support_distance(teaching.sensors, sensors, np.array(scale.as_tuple()))
    else:
        distance = np.zeros(len(sensors))
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for label, poses in predicted.items():
        if label == "theoretical":
            continue
        position, _ = point_errors(poses, truth)
        ax.scatter(distance, position, s=5, alpha=0.5, label=label)
    ax.set_xlabel(
        "distance to the nearest taught pose (grid steps of "
        f"{scale.height_mm:g} mm, {scale.translation_mm:g} mm, {scale.angle_deg:g}°)"
    )
    ax.set_ylabel("position error (mm)")
    if len(predicted) > 1:  # no method answered: no legend (matplotlib would warn)
        ax.legend()
    _save(fig, directory / "error-vs-distance.png")

    rows = []
    for line in lines:
        if "error" in line and isinstance(line["error"], str):
            rows.append(f"| {line['method']} | — | — | — | — | — | {line['error']} |")
            continue
        pos, ori = line["position_mm"], line["orientation_deg"]
        note = f"picked {line['picked']}" if "picked" in line else ""
        if line.get("refused"):
            note += f" {line['refused']} refused"
        cells = [
            _fmt(pos["rms"]),
            _fmt(pos["p95"]),
            _fmt(pos["max"]),
            f"{_fmt(ori['rms'])} / {_fmt(ori['max'])}",
        ]
        rows.append(
            f"| {line['method']} | {line.get('taught_poses', '')} | {' | '.join(cells)} | {note} |"
        )
    page = [
        "# rodfeed compensation report",
        "",
        f"Generated {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')} by `rodfeed evaluate`.",
        f"Teaching set `{sources[0]}` ({len(teaching)} poses), held-out set `{sources[1]}` "
        f"({len(heldout)} poses; their reported poses are the truth).",
        "",
        "| method | taught | position RMS mm | 95 % mm | max mm | orientation RMS / max ° | note |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "Position error is the norm of the difference; orientation error is the angle of",
        "the rotation between predicted and true orientation.",
        "",
        "## Error maps",
        "",
        *(f"### {label}\n\n![{label}]({name})\n" for label, name in images),
        "## Error against distance to the nearest taught pose",
        "",
        "![error vs distance](error-vs-distance.png)",
        "",
    ]
    path = directory / "report.md"
    write_atomic(path, "\n".join(page))
    return path
