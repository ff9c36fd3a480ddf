"""A model file to a checked predictor (interfaces §14 on load): what the daemon, `predict`,
`replay` and commissioning all load a model with; and how much of the working range a
predictor answers."""

from __future__ import annotations

from pathlib import Path
from typing import TypeAlias

import numpy as np

from compensation import registry
from compensation.errors import ModelFileError, Reason
from compensation.limits import TargetLimits, refuse_beyond_limits
from compensation.model_file import (
    MAX_MODEL_BYTES,
    ModelDocument,
    parse_model_text,
)
from compensation.registry import FittedModel, MethodSetup
from config.schema import RodfeedConfig
from gateway.shared.inputs import read_input
from gateway.shared.keys import verify_key

Predictor: TypeAlias = registry.Predictor

# Probes of `answered_share` per axis: a 13 x 13 x 13 lattice over the working range box.
COVERAGE_PROBES = 13


def answered_share(config: RodfeedConfig, predictor: Predictor) -> float:
    """The share of the working range (without its exclusions) where `predictor`
    answers, on a fixed lattice of probes: where the validity (support, std) lets it."""
    w = config.working_range
    axes = [
        np.linspace(b.min, b.max, COVERAGE_PROBES)
        for b in (w.height_mm, w.translation_mm, w.angle_deg)
    ]
    probes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    answer = predictor.predict(probes, config.compensation.paper)
    inside = answer.reason != int(Reason.OUT_OF_RANGE)
    return float(np.mean(answer.reason[inside] == 0)) if inside.any() else 0.0


def read_model_document(
    config: RodfeedConfig, model_path: Path, *, regular_only: bool = False
) -> ModelDocument:
    """The model file's document, after every check of its own (checksum, numbers, and
    the signature when `[compensation] model_key_file` is set)."""
    text = read_input(model_path, MAX_MODEL_BYTES, regular_only=regular_only)
    return parse_model_text(text, str(model_path), verify_key=verify_key(config))


def load_model(config: RodfeedConfig, model_path: Path) -> FittedModel:
    return load_document(config, read_model_document(config, model_path), str(model_path))


def load_document(config: RodfeedConfig, document: ModelDocument, source: str) -> FittedModel:
    return registry.load(document, MethodSetup.from_config(config), source)


def build_predictor(config: RodfeedConfig, model: FittedModel) -> Predictor:
    return model.compile(MethodSetup.from_config(config))


def target_limits(config: RodfeedConfig) -> TargetLimits:
    return TargetLimits.from_config(config.robot, config.compensation)


def check_model_limits(
    config: RodfeedConfig, model: FittedModel, predictor: Predictor, source: str
) -> None:
    """Interfaces §14: at its own taught poses a model's corrections keep the limits."""
    queries = model.taught_queries()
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


def checked_predictor(config: RodfeedConfig, model: FittedModel, source: str) -> Predictor:
    """The model's predictor, once its corrections keep the limits (`check_model_limits`):
    for a model fitted in memory as for one read from a file."""
    predictor = build_predictor(config, model)
    check_model_limits(config, model, predictor, source)
    return predictor


def load_predictor(config: RodfeedConfig, model_path: Path) -> Predictor:
    """The model's predictor, after every check of interfaces §14 on load."""
    return checked_predictor(config, load_model(config, model_path), str(model_path))
