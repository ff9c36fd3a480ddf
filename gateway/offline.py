"""The offline commands: pose, calibrate, fit, predict (interfaces §2).

Each returns JSON-ready objects and raises `compensation` or `config` errors
for bad input; `gateway.cli` turns those into exit status 2 and one line.
File access goes through `drivers.files`.
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from compensation import methods, paper
from compensation.errors import InputError, ModelFileError, Reason
from compensation.grid import SectorGrid, out_of_range
from compensation.kinematics import Chain
from compensation.limits import TargetLimits, refuse_beyond_limits
from compensation.methods import FittedMethod
from compensation.model_file import (
    FittedModelFile,
    Provenance,
    fitted_from_file,
    fitted_model_to_text,
    paper_model_from_file,
    paper_model_to_text,
    parse_model_text,
)
from compensation.sensors import corrected_value, factory_error_percent, two_point_calibration
from compensation.teaching import parse_query_csv, parse_teaching_csv
from config.schema import PaperWeights, RodfeedConfig
from drivers.files import FileStoreError, read_text, write_atomic

POSE_KEYS = ("x", "y", "z", "a", "b", "c")
METHODS = {m["name"]: m["summary"] for m in methods.describe_methods()}
SENSOR_ALIASES = {"lift": "lift", "height": "lift", "translation": "translation", "angle": "angle"}
# JSON carries 9 decimals: far below a micrometre or a micro-degree, and free of
# round-off noise such as 179.99999999999997 for −180.
DECIMALS = 9


class BadInputError(InputError):
    """Bad command-line input that the core did not see (files, arguments)."""


def number(value: float) -> float:
    rounded = round(float(value), DECIMALS)
    return 0.0 if rounded == 0.0 else rounded


def pose_json(pose: Sequence[float] | np.ndarray) -> dict[str, float]:
    values = [number(v) for v in pose]
    for i in (3, 5):
        # Rounding can push −179.9999999999 to 180; the contract range is [−180, 180).
        if values[i] >= 180.0:
            values[i] -= 360.0
    return dict(zip(POSE_KEYS, values, strict=True))


def read_input(path: Path) -> str:
    """A file the user named, as text; unreadable is bad input (exit 2)."""
    try:
        return read_text(path)
    except FileStoreError as exc:
        raise BadInputError(str(exc)) from exc


# --- pose -------------------------------------------------------------------


def pose(
    config: RodfeedConfig, height_mm: float, translation_mm: float, angle_deg: float
) -> dict[str, float]:
    query = np.array([[height_mm, translation_mm, angle_deg]])
    problem = out_of_range(query, config.working_range)[1][0]
    if problem is not None:
        raise BadInputError(f"{problem} (reason 0x{Reason.OUT_OF_RANGE:02x})")
    chain = Chain.from_config(config.rig)
    return pose_json(chain.poses(height_mm, translation_mm, angle_deg))


# --- calibrate --------------------------------------------------------------


def calibrate(
    config: RodfeedConfig,
    count_1: int,
    count_2: int,
    span: float,
    *,
    sensor: str | None = None,
    readings: Sequence[int] = (),
) -> dict[str, Any]:
    cal = two_point_calibration(count_1, count_2, span)
    out: dict[str, Any] = {"k": cal.coefficient, "counts": [count_1, count_2], "span": span}
    if sensor is None:
        if readings:
            raise BadInputError("--read needs --sensor (whose zero point and factory k to use)")
        return out
    name = SENSOR_ALIASES.get(sensor)
    if name is None:
        raise BadInputError(f"--sensor: unknown sensor {sensor!r} (lift, translation, angle)")
    cfg = getattr(config.sensors, name)
    out.update(
        sensor=name,
        unit=cfg.unit,
        factory_k=cfg.factory_coefficient,
        factory_error_percent=factory_error_percent(cfg.factory_coefficient, cal.coefficient),
        configured_k=cfg.coefficient,
    )
    if readings:
        factory = cfg.model_copy(update={"coefficient": cfg.factory_coefficient})
        corrected = cfg.model_copy(update={"coefficient": cal.coefficient})
        out["readings"] = [
            {
                "count": n,
                "factory_value": float(corrected_value(n, factory)),
                "corrected_value": float(corrected_value(n, corrected)),
            }
            for n in readings
        ]
    return out


# --- fit --------------------------------------------------------------------


def _provenance(
    path: Path, text: str, *, rows: int, used: int, unassigned: tuple[int, ...], stamp: str
) -> Provenance:
    return Provenance(
        teaching_file=str(path),
        sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        rows=rows,
        rows_used=used,
        unassigned_lines=unassigned,
        created_at=stamp,
    )


def fit(
    config: RodfeedConfig,
    teaching_path: Path,
    out_path: Path,
    method: str,
    now: dt.datetime | None = None,
) -> dict[str, Any]:
    if method not in METHODS:
        raise BadInputError(f"--method: unknown method {method!r} (known: {', '.join(METHODS)})")
    if _same_file(teaching_path, out_path):
        raise BadInputError(
            f"--out {out_path} is the teaching file itself; fit never overwrites its input"
        )
    text = read_input(teaching_path)
    teaching = parse_teaching_csv(text, str(teaching_path), config.sensors)
    stamp = (now or dt.datetime.now(dt.UTC)).isoformat(timespec="seconds")
    if method != paper.METHOD:
        return _fit_method(config, teaching_path, out_path, method=method, text=text, stamp=stamp)
    chain = Chain.from_config(config.rig)
    grid = SectorGrid.from_config(config.sectors, config.working_range)
    model = paper.fit(teaching, chain, grid, config.sectors.min_points_per_line)
    if not model.lines:
        raise BadInputError(
            f"{teaching_path}: no boundary line has {config.sectors.min_points_per_line} or more "
            "taught poses within the on-line tolerance of its node"
        )
    used = sum(f.points for f in model.lines.values())
    provenance = _provenance(
        teaching_path,
        text,
        rows=len(teaching),
        used=used,
        unassigned=model.unassigned_rows,
        stamp=stamp,
    )
    write_atomic(out_path, paper_model_to_text(model, config.rig, provenance, stamp))
    hn, an = grid.height_nodes_mm, grid.angle_nodes_deg
    return {
        "model": str(out_path),
        "method": method,
        "rows": len(teaching),
        "rows_used": used,
        "lines": len(model.lines),
        "lines_possible": int(np.prod(grid.shape)),
        "unassigned_lines": list(model.unassigned_rows),
        "undersized_lines": [
            {"height_mm": float(hn[k]), "angle_deg": float(an[j])}
            for k, j in model.undersized_lines
        ],
        "position_rms_mm": number(max(f.position_rms_mm for f in model.lines.values())),
        "orientation_rms_deg": number(max(f.orientation_rms_deg for f in model.lines.values())),
    }


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (b.exists() and a.exists() and a.samefile(b))
    except OSError:
        return False


def _fit_method(
    config: RodfeedConfig,
    teaching_path: Path,
    out_path: Path,
    *,
    method: str,
    text: str,
    stamp: str,
) -> dict[str, Any]:
    teaching = parse_teaching_csv(text, str(teaching_path), config.sensors)
    chain = Chain.from_config(config.rig)
    fitted = methods.fit_method(
        method, teaching, chain, config.rig, config.sensors, config.working_range
    )
    provenance = _provenance(
        teaching_path, text, rows=len(teaching), used=len(teaching), unassigned=(), stamp=stamp
    )
    write_atomic(out_path, fitted_model_to_text(fitted, config.rig, provenance, stamp, method))
    report = fitted.kinematic.report
    return {
        "model": str(out_path),
        "method": fitted.method,
        "requested_method": method,
        "rows": len(teaching),
        "rows_used": len(teaching),
        "choice": dict(fitted.choice) or None,
        "identification": report,
    }


# --- predict ----------------------------------------------------------------


@dataclass(frozen=True)
class Answer:
    line: dict[str, Any]
    reason: int
    message: str | None


Predictor = paper.Predictor | methods.FittedPredictor


def load_model(config: RodfeedConfig, model_path: Path) -> paper.PaperModel | FittedMethod:
    document = parse_model_text(read_input(model_path), str(model_path))
    if isinstance(document, FittedModelFile):
        return fitted_from_file(document, config.rig, str(model_path))
    return paper_model_from_file(document, config.rig, config.sectors, str(model_path))


def build_predictor(config: RodfeedConfig, model: paper.PaperModel | FittedMethod) -> Predictor:
    chain = Chain.from_config(config.rig)
    if isinstance(model, paper.PaperModel):
        return paper.Predictor.build(model, chain, config.working_range)
    return methods.FittedPredictor(
        model, chain, config.working_range, config.compensation.max_support_distance
    )


def target_limits(config: RodfeedConfig) -> TargetLimits:
    return TargetLimits.from_config(config.robot, config.compensation)


def _taught_queries(model: paper.PaperModel | FittedMethod) -> np.ndarray:
    """Where the model was taught: each line's node at the ends and middle of its
    taught translations, or a fitted model's support."""
    if isinstance(model, FittedMethod):
        return np.asarray(model.support, dtype=np.float64).reshape(-1, 3)
    hn, an = model.grid.height_nodes_mm, model.grid.angle_nodes_deg
    rows = []
    for (k, j), line in model.lines.items():
        lo, hi = line.translation_range_mm
        rows += [(hn[k], t, an[j]) for t in (lo, 0.5 * (lo + hi), hi)]
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def check_model_limits(
    config: RodfeedConfig,
    model: paper.PaperModel | FittedMethod,
    predictor: Predictor,
    source: str,
) -> None:
    """Interfaces §14: at its own taught poses a model's corrections keep the limits."""
    queries = _taught_queries(model)
    if not len(queries):
        return
    result = predictor.predict(queries, config.compensation.paper)
    reason, message = refuse_beyond_limits(
        result.theoretical, result.corrected, result.reason, result.message, target_limits(config)
    )
    for i in np.flatnonzero((reason != 0) & (np.asarray(result.reason) == 0)):
        h, t, a = queries[i]
        raise ModelFileError(
            f"{source}: at its taught pose (height {h:g} mm, translation {t:g} mm, angle "
            f"{a:g}°): {message[i]}; the model is not used"
        )


def load_predictor(config: RodfeedConfig, model_path: Path) -> Predictor:
    """The model's predictor, after every check of interfaces §14 on load."""
    model = load_model(config, model_path)
    predictor = build_predictor(config, model)
    check_model_limits(config, model, predictor, str(model_path))
    return predictor


def weights_with_eta(config: RodfeedConfig, eta: str | None) -> PaperWeights:
    base = config.compensation.paper
    if eta is None:
        return base
    try:
        e1, e2 = (float(v) for v in eta.split(","))
    except ValueError:
        raise BadInputError(f"--eta: expected E1,E2 (two numbers), got {eta!r}") from None
    try:
        return PaperWeights(eta1=e1, eta2=e2, omega=base.omega, tau=base.tau)
    except ValidationError as exc:
        raise BadInputError(f"--eta: {exc.errors()[0]['msg']}") from None


def _paper_detail(result: paper.Prediction, i: int) -> dict[str, Any]:
    sector = result.sector[i]
    detail: dict[str, Any] = {
        "sector": {
            "height_mm": [float(sector[0]), float(sector[1])],
            "angle_deg": [float(sector[2]), float(sector[3])],
        },
        "on_line": None,
    }
    if not np.isnan(result.on_line[i, 0]):
        detail["on_line"] = {
            "height_mm": float(result.on_line[i, 0]),
            "angle_deg": float(result.on_line[i, 1]),
        }
        return detail
    w = result.weights
    detail["vertices"] = [
        {
            "name": name,
            "height_mm": float(result.vertex_nodes[i, v, 0]),
            "angle_deg": float(result.vertex_nodes[i, v, 1]),
            "distance": number(w.distance[i, v]),
            "distance_weight": number(w.distance_weight[i, v]),
            "direction_weight": number(w.direction_weight[i, v]),
            "weight": number(w.weight[i, v]),
            "error": dict(
                zip(POSE_KEYS, (number(e) for e in result.vertex_error[i, v]), strict=True)
            ),
        }
        for v, name in enumerate(paper.VERTEX_NAMES)
    ]
    return detail


def _fitted_detail(
    result: methods.FittedPrediction, i: int, predictor: methods.FittedPredictor
) -> dict[str, Any]:
    return {
        "support_distance": number(result.support_distance[i]),
        "max_support_distance": predictor.max_support_distance,
        "uncertainty_mm": None
        if result.uncertainty_mm is None
        else number(result.uncertainty_mm[i]),
        "choice": dict(predictor.fitted.choice) or None,
    }


def predict(
    config: RodfeedConfig, predictor: Predictor, sensors: np.ndarray, params: PaperWeights
) -> Iterator[Answer]:
    result = predictor.predict(sensors, params)
    reasons, messages = refuse_beyond_limits(
        result.theoretical, result.corrected, result.reason, result.message, target_limits(config)
    )
    method = paper.METHOD if isinstance(predictor, paper.Predictor) else predictor.method
    for i, query in enumerate(np.atleast_2d(sensors)):
        line: dict[str, Any] = {
            "query": {
                "height_mm": float(query[0]),
                "translation_mm": float(query[1]),
                "angle_deg": float(query[2]),
            },
            "theoretical": None
            if np.isnan(result.theoretical[i, 0])
            else pose_json(result.theoretical[i]),
        }
        reason = int(reasons[i])
        if reason:
            line["error"] = {"reason": reason, "message": messages[i]}
            line["method"] = method
            yield Answer(line, reason, messages[i])
            continue
        line["corrected"] = pose_json(result.corrected[i])
        line["method"] = method
        if isinstance(result, paper.Prediction):
            line["detail"] = _paper_detail(result, i)
        else:
            assert isinstance(predictor, methods.FittedPredictor)
            line["detail"] = _fitted_detail(result, i, predictor)
        yield Answer(line, 0, None)


def read_queries(path: Path) -> np.ndarray:
    return parse_query_csv(read_input(path), str(path)).sensors
