"""A fit from a teaching file to a model file, atomically: `rodfeed fit` and the daemon's
refit (in its child process) run the same function; and the check of how far a taught pose
may be from the theoretical one (`[teaching]`), for a file and for a live `teach`.

File access goes through `drivers.files`: this is reading and writing around
`compensation.registry`, which fits in memory (as `rodfeed evaluate` and the demos do,
without files)."""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from compensation import registry
from compensation.errors import UnfittableError
from compensation.kinematics import Chain
from compensation.limits import too_far
from compensation.methods import FitCache, Step
from compensation.model_file import (
    Provenance,
    model_to_text,
)
from compensation.registry import FittedModel, MethodSetup
from compensation.signing import SigningKey
from compensation.teaching import (
    MAX_TEACHING_BYTES,
    TeachingSet,
    parse_teaching_csv,
)
from config.schema import RodfeedConfig
from drivers.files import write_atomic
from gateway.shared.inputs import BadInputError, read_input
from gateway.shared.models import answered_share, build_predictor
from gateway.shared.poses import number

METHODS = {m["name"]: m["summary"] for m in registry.describe_methods()}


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
    them to (a progress bar; `gateway.cli.progress`). `signing_key` signs the model;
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


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (b.exists() and a.exists() and a.samefile(b))
    except OSError:
        return False
