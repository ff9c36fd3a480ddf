"""`rodfeed predict`: a model's answers to queries, one JSON line each, refused beyond
the target limits as the gateway refuses them (interfaces §2, §14)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from compensation.limits import refuse_beyond_limits
from compensation.teaching import (
    MAX_QUERY_BYTES,
    parse_query_csv,
)
from config.schema import PaperWeights, RodfeedConfig
from gateway.shared.inputs import BadInputError, read_input
from gateway.shared.models import Predictor, target_limits
from gateway.shared.poses import number, pose_json


@dataclass(frozen=True)
class Answer:
    line: dict[str, Any]
    reason: int
    message: str | None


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


def predict(
    config: RodfeedConfig, predictor: Predictor, sensors: np.ndarray, params: PaperWeights
) -> Iterator[Answer]:
    result = predictor.predict(sensors, params)
    reasons, messages = refuse_beyond_limits(
        result.theoretical, result.corrected, result.reason, result.message, target_limits(config)
    )
    method = predictor.method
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
        line["detail"] = result.detail(i, number)
        yield Answer(line, 0, None)


def read_queries(path: Path) -> np.ndarray:
    return parse_query_csv(read_input(path, MAX_QUERY_BYTES), str(path)).sensors
