"""The offline commands: pose, calibrate, fit, predict (interfaces §2).

Each returns JSON-ready objects and raises `compensation` or `config` errors
for bad input; `gateway.cli` turns those into exit status 2 and one line.
File access goes through `drivers.files`: `fit` is reading and writing around
`compensation.registry`, which fits in memory (as `rodfeed evaluate` and the demos
do, without files).
"""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
from pydantic import ValidationError

from compensation import registry
from compensation.errors import InputError, ModelFileError, Reason, UnfittableError
from compensation.grid import out_of_range
from compensation.kinematics import POSE_KEYS, Chain
from compensation.limits import TargetLimits, refuse_beyond_limits, too_far
from compensation.methods import FitCache, Step
from compensation.model_file import (
    MAX_MODEL_BYTES,
    ModelDocument,
    Provenance,
    model_to_text,
    parse_model_text,
    sign_model_text,
)
from compensation.registry import FittedModel, MethodSetup
from compensation.sensors import corrected_value, factory_error_percent, two_point_calibration
from compensation.signing import MAX_KEY_BYTES, SigningKey, VerifyKey
from compensation.teaching import (
    MAX_QUERY_BYTES,
    MAX_TEACHING_BYTES,
    TeachingSet,
    parse_query_csv,
    parse_teaching_csv,
)
from config.schema import PaperWeights, RodfeedConfig
from drivers.files import FileStoreError, read_file, read_text, write_atomic

# Every method's compiled model; the gateway's modules (service, replay) take it from here.
Predictor: TypeAlias = registry.Predictor
METHODS = {m["name"]: m["summary"] for m in registry.describe_methods()}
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


def read_input(path: Path, max_bytes: int, *, regular_only: bool = False) -> str:
    """A file the user named, as text, of at most `max_bytes` (the limit of its kind:
    `MAX_TEACHING_BYTES`, `MAX_QUERY_BYTES`, `MAX_MODEL_BYTES`); unreadable or larger is
    bad input (exit 2). `regular_only`: a FIFO or a device is refused too (the gateway's
    files: a read that waits for a writer would hold up a reload or a refit)."""
    try:
        return read_text(path, max_bytes=max_bytes, regular_only=regular_only)
    except FileStoreError as exc:
        raise BadInputError(str(exc)) from exc


# --- the keys that sign models (compensation.signing) -----------------------------


def _read_key(path: Path, what: str) -> tuple[bytes, int]:
    try:
        data, info = read_file(path, max_bytes=MAX_KEY_BYTES, regular_only=True)
    except FileStoreError as exc:
        raise BadInputError(f"{what}: {exc}") from exc
    return data, info.st_mode


def read_signing_key(path: Path) -> SigningKey:
    """The authority's private key from a PEM file that only its owner can read."""
    data, mode = _read_key(path, "--key")
    key = SigningKey.from_pem(data, str(path))
    if mode & 0o077:
        raise BadInputError(
            f"{path}: a private key that others than its owner can read or write (mode "
            f"{mode & 0o777:04o}); make it private: chmod 600 {path}"
        )
    return key


def read_verify_key(path: Path) -> VerifyKey:
    """The public key of `[compensation] model_key_file`, from a PEM file that not
    everyone can replace."""
    data, mode = _read_key(path, "compensation.model_key_file")
    key = VerifyKey.from_pem(data, str(path))
    if mode & 0o002:
        raise BadInputError(
            f"{path}: anyone can write this key file (mode {mode & 0o777:04o}), and with it "
            f"sign models; chmod o-w {path}"
        )
    return key


def verify_key(config: RodfeedConfig) -> VerifyKey | None:
    """The key models must be signed with (None: `model_key_file` is not set)."""
    name = config.compensation.model_key_file
    return read_verify_key(Path(name)) if name else None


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


def _known_method(method: str) -> None:
    if method not in METHODS:
        raise BadInputError(f"--method: unknown method {method!r} (known: {', '.join(METHODS)})")


def fit_model(
    config: RodfeedConfig,
    teaching: TeachingSet,
    method: str,
    source: str,
    step: Step | None = None,
    *,
    cache: FitCache | None = None,
) -> FittedModel:
    """`method` fitted to a teaching set, in memory; `source` names the set in errors;
    `step` is told what the fit does next (`registry.fit_steps` times); `cache` shares
    the fits' common parts between methods (`methods.FitCache`)."""
    _known_method(method)
    try:
        return registry.fit(method, teaching, MethodSetup.from_config(config), step, cache)
    except UnfittableError as exc:
        raise BadInputError(f"{source}: {exc}") from exc


def save_fit(
    config: RodfeedConfig,
    teaching: TeachingSet,
    out_path: Path,
    method: str,
    *,
    source: str,
    text: str,
    now: dt.datetime | None = None,
    step: Step | None = None,
    signing_key: SigningKey | None = None,
) -> dict[str, Any]:
    """Fit in memory and write the model file atomically (signed with `signing_key`,
    if given); what `rodfeed fit` reports.

    `text` is what `teaching` was parsed from and `source` where it came from: the
    model's provenance."""
    stamp = (now or dt.datetime.now(dt.UTC)).isoformat(timespec="seconds")
    fitted = fit_model(config, teaching, method, source, step)
    provenance = Provenance(
        teaching_file=source,
        sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        rows=len(teaching),
        rows_used=fitted.rows_used,
        unassigned_lines=fitted.unassigned_lines,
        created_at=stamp,
    )
    document = model_to_text(
        fitted.method,
        fitted.to_parameters(),
        config.rig,
        provenance=provenance,
        created_at=stamp,
        requested_method=method,
        signing_key=signing_key,
    )
    write_atomic(out_path, document)
    summary = fitted.summary(method, len(teaching), number)
    answers = answered_share(config, build_predictor(config, fitted))
    signed = None if signing_key is None else {"scheme": "ed25519", "key_id": signing_key.id}
    return {
        "model": str(out_path),
        **summary,
        "answers_of_working_range": number(answers),
        "signature": signed,
    }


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


def fit(
    config: RodfeedConfig,
    teaching_path: Path,
    out_path: Path,
    method: str,
    now: dt.datetime | None = None,
    *,
    progress: Callable[[int], Step] | None = None,
    allow_far: bool = False,
    signing_key: SigningKey | None = None,
    regular_only: bool = False,
) -> dict[str, Any]:
    """`rodfeed fit`: read and parse the teaching file once, fit, write the model.

    Rows farther from their theoretical pose than `[teaching] max_deviation_mm` or
    `max_deviation_deg` are refused, each named (`far_rows`), unless `allow_far`.
    `progress`, given the number of steps the fit will report, returns what to tell
    them to (a progress bar; `gateway.progress`). `signing_key` signs the model;
    `regular_only`: the teaching file must be a regular file (the gateway's refit)."""
    _known_method(method)
    if _same_file(teaching_path, out_path):
        raise BadInputError(
            f"--out {out_path} is the teaching file itself; fit never overwrites its input"
        )
    text = read_input(teaching_path, MAX_TEACHING_BYTES, regular_only=regular_only)
    teaching = parse_teaching_csv(text, str(teaching_path), config.sensors)
    if not allow_far:
        problem = far_rows(config, teaching, str(teaching_path))
        if problem is not None:
            raise BadInputError(problem)
    step = None if progress is None else progress(registry.fit_steps(method, len(teaching)))
    return save_fit(
        config,
        teaching,
        out_path,
        method,
        source=str(teaching_path),
        text=text,
        now=now,
        step=step,
        signing_key=signing_key,
    )


# A teaching file's far rows named in one error line, at most this many.
MAX_FAR_ROWS_NAMED = 20


def far_rows(config: RodfeedConfig, teaching: TeachingSet, source: str) -> str | None:
    """Why the teaching set cannot be fitted as it is: each row (file and line) farther
    from its theoretical pose than `[teaching]` allows; None when there is none."""
    theoretical = Chain.from_config(config.rig).poses(*teaching.sensors.T)
    found = [
        f"{source}:{line}: {problem}"
        for line, problem in zip(
            teaching.source_lines,
            too_far(theoretical, teaching.poses, config.teaching),
            strict=True,
        )
        if problem is not None
    ]
    if not found:
        return None
    more = len(found) - MAX_FAR_ROWS_NAMED
    named = "; ".join(found[:MAX_FAR_ROWS_NAMED]) + (f"; and {more} more" if more > 0 else "")
    return (
        f"{len(found)} taught pose(s) too far from the theoretical pose to be this rig's: "
        f"{named} (correct or remove them; --allow-far fits them all the same)"
    )


def too_far_to_teach(
    config: RodfeedConfig, sensors: Sequence[float], pose: Sequence[float]
) -> str | None:
    """Why a live taught pose is refused (`[teaching]`), or None: the `teach` command's
    check, the same as `far_rows`'."""
    theoretical = Chain.from_config(config.rig).poses(*(np.array([v]) for v in sensors))
    return too_far(theoretical, np.array([pose], dtype=np.float64), config.teaching)[0]


def sign_model(model_path: Path, key: SigningKey) -> dict[str, Any]:
    """`rodfeed sign-model`: the model file signed in place, atomically (its other
    content as it was; a signature it had is replaced)."""
    text = read_input(model_path, MAX_MODEL_BYTES)
    write_atomic(model_path, sign_model_text(text, key, str(model_path)))
    return {"model": str(model_path), "signature": {"scheme": "ed25519", "key_id": key.id}}


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (b.exists() and a.exists() and a.samefile(b))
    except OSError:
        return False


# --- predict ----------------------------------------------------------------


@dataclass(frozen=True)
class Answer:
    line: dict[str, Any]
    reason: int
    message: str | None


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
