"""The compensation model file (interfaces §3, §14): JSON with format name and version.

    {"format": "rodfeed-compensation-model", "version": 2,
     "method": "paper", "created_at": "…",
     "rig": {"model": "ZDY4500LK", "fingerprint": "<sha256 of the rig geometry>"},
     "provenance": {"teaching_file": "…", "sha256": "…", "rows": N, "created_at": "…", …},
     "parameters": {…method-specific…},
     "content_sha256": "<sha256 of the canonical JSON of everything else>"}

`content_sha256` is the SHA-256 of the document without that key, as canonical JSON
(sorted keys, no spaces, UTF-8): a model edited by hand, truncated or damaged on disk
is refused before any of its numbers is used. Every number must be finite (JSON's
`NaN`, `Infinity` and overflowing literals such as `1e400` are refused), and a model
fitted for other rig geometry is refused, because its errors were measured against
another chain. Version 1 files (without the checksum) are refused: fit again.

Pure: text in, text out. Writing it atomically is the caller's job
(`drivers.files.write_atomic`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from compensation.errors import ModelFileError
from compensation.grid import SectorGrid
from compensation.kabsch import RigidFit
from compensation.methods import FITTED_NAMES, FittedMethod, FittedName
from compensation.paper import METHOD as PAPER
from compensation.paper import LineFit, PaperModel
from compensation.sector import METHOD as LOCAL
from compensation.sector import LocalModel
from config.base import LineFitName
from config.schema import RigConfig, SectorGridConfig

FORMAT = "rodfeed-compensation-model"
VERSION = 2
CHECKSUM_KEY = "content_sha256"
# Deeper than this is no model of ours; refusing it keeps json's recursion in bounds.
MAX_NESTING = 32
# No number in a model is larger; beyond float64 it would overflow wherever it is used.
MAX_INTEGER = 2**53

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Vector3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class RigStamp(_Strict):
    model: str
    fingerprint: str


class Provenance(_Strict):
    teaching_file: str
    sha256: str
    rows: int = Field(ge=0)
    rows_used: int = Field(ge=0)
    unassigned_lines: tuple[int, ...] = ()
    created_at: str


class RigidFitFile(_Strict):
    rotation: Matrix3
    translation: Vector3
    rank: int = Field(ge=0, le=3)
    reflection_corrected: bool = False
    rms: float = Field(ge=0)


class LineFile(_Strict):
    height_mm: float
    angle_deg: float
    points: int = Field(ge=1)
    translation_range_mm: tuple[float, float]
    position: RigidFitFile
    orientation: RigidFitFile


class PaperParameters(_Strict):
    height_nodes_mm: tuple[float, ...] = Field(min_length=2)
    angle_nodes_deg: tuple[float, ...] = Field(min_length=2)
    lines: tuple[LineFile, ...]
    # Files written before `--line-fit` existed have none: they were regularized.
    line_fit: LineFitName = "regularized"


class ModelFile(_Strict):
    format: Literal["rodfeed-compensation-model"]
    version: Literal[2]
    method: Literal["paper"]
    created_at: str
    rig: RigStamp
    provenance: Provenance
    parameters: PaperParameters
    content_sha256: str = ""


class FittedModelFile(_Strict):
    """A model of `compensation.methods` (kinematic, kinematic+gp) or of
    `compensation.sector` (kinematic+local, same layout, its own parameters);
    `requested_method` is what was asked for (e.g. `auto`), `method` what was fitted."""

    format: Literal["rodfeed-compensation-model"]
    version: Literal[2]
    method: FittedName | Literal["kinematic+local"]
    requested_method: str
    created_at: str
    rig: RigStamp
    provenance: Provenance
    parameters: dict[str, Any]
    content_sha256: str = ""


# A model file's document: the paper's layout, or the one of the fitted methods.
ModelDocument = ModelFile | FittedModelFile


def canonical_json(document: dict[str, Any]) -> str:
    """Sorted keys, no spaces, no NaN: the text the checksum is taken over."""
    return json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)


def content_checksum(document: dict[str, Any]) -> str:
    """SHA-256 of the document without its checksum key."""
    body = {k: v for k, v in document.items() if k != CHECKSUM_KEY}
    return hashlib.sha256(canonical_json(body).encode("utf-8")).hexdigest()


def _signed_text(document: ModelDocument, indent: int) -> str:
    data = document.model_dump(mode="json", exclude={"content_sha256"})
    data[CHECKSUM_KEY] = content_checksum(data)
    return json.dumps(data, indent=indent, allow_nan=False) + "\n"


def _check_structure(raw: Any, source: str) -> None:
    """No number that is not finite, no nesting beyond MAX_NESTING (iteratively)."""
    stack: list[tuple[Any, int, str]] = [(raw, 0, "")]
    while stack:
        node, depth, where = stack.pop()
        if depth > MAX_NESTING:
            raise ModelFileError(f"{source}: nested deeper than {MAX_NESTING} levels")
        if isinstance(node, float) and not math.isfinite(node):
            raise ModelFileError(f"{source}: {where or '(top level)'}: {node} is not finite")
        if isinstance(node, int) and not isinstance(node, bool) and abs(node) > MAX_INTEGER:
            raise ModelFileError(f"{source}: {where or '(top level)'}: an integer too large")
        if isinstance(node, dict):
            stack.extend(
                (v, depth + 1, f"{where}.{k}" if where else str(k)) for k, v in node.items()
            )
        elif isinstance(node, list):
            stack.extend((v, depth + 1, f"{where}.{i}") for i, v in enumerate(node))


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not a finite number")


def rig_fingerprint(rig: RigConfig) -> str:
    """A hash of what the theoretical poses depend on: the links, feed point and mounting."""
    geometry = rig.model_dump(mode="json", exclude={"model"})
    return hashlib.sha256(json.dumps(geometry, sort_keys=True).encode()).hexdigest()


def _rigid_to_file(fit: RigidFit, rms: float) -> RigidFitFile:
    rotation = tuple(tuple(float(v) for v in row) for row in fit.rotation)
    return RigidFitFile(
        rotation=rotation,
        translation=tuple(float(v) for v in fit.translation),
        rank=fit.rank,
        reflection_corrected=fit.reflection_corrected,
        rms=rms,
    )


def _rigid_from_file(data: RigidFitFile, where: str, reflection: bool = False) -> RigidFit:
    """The fit of a line; `reflection`: det R = −1 is allowed (the as-printed fit)."""
    rotation = np.array(data.rotation, dtype=np.float64)
    if not np.all(np.isfinite(rotation)) or not np.all(np.isfinite(data.translation)):
        raise ModelFileError(f"{where}: non-finite fit parameters")
    # A rotation's entries are within ±1: checked before any product can overflow.
    if np.abs(rotation).max() > 1.0 + 1e-6:
        raise ModelFileError(f"{where}: the rotation is not a proper rotation matrix")
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-6:
        raise ModelFileError(f"{where}: the rotation is not a proper rotation matrix")
    if np.linalg.det(rotation) < 0 and not reflection:
        raise ModelFileError(f"{where}: the rotation is not a proper rotation matrix")
    return RigidFit(rotation, np.array(data.translation), data.rank, data.reflection_corrected)


def model_to_text(
    method: str,
    parameters: Mapping[str, Any],
    rig: RigConfig,
    *,
    provenance: Provenance,
    created_at: str,
    requested_method: str,
) -> str:
    """The signed model file of a fitted model's parameters (its `to_parameters`).

    The paper's models keep their own layout: parameters validated field by field, two
    spaces of indent, no requested method (it is always itself). The fitted methods'
    record what was asked for (`auto` answers with one of them), one space of indent:
    their GP weights make them long."""
    stamp = RigStamp(model=rig.model, fingerprint=rig_fingerprint(rig))
    if method == PAPER:
        paper_document = ModelFile(
            format=FORMAT,
            version=VERSION,
            method=PAPER,
            created_at=created_at,
            rig=stamp,
            provenance=provenance,
            parameters=PaperParameters.model_validate(dict(parameters)),
        )
        return _signed_text(paper_document, indent=2)
    fitted_document = FittedModelFile.model_validate(
        {
            "format": FORMAT,
            "version": VERSION,
            "method": method,
            "requested_method": requested_method,
            "created_at": created_at,
            "rig": stamp,
            "provenance": provenance,
            "parameters": dict(parameters),
        }
    )
    return _signed_text(fitted_document, indent=1)


def paper_parameters(model: PaperModel) -> PaperParameters:
    """The parameters of a paper model, as its model file holds them."""
    hn, an = model.grid.height_nodes_mm, model.grid.angle_nodes_deg
    lines = tuple(
        LineFile(
            height_mm=float(hn[k]),
            angle_deg=float(an[j]),
            points=fit.points,
            translation_range_mm=fit.translation_range_mm,
            position=_rigid_to_file(fit.position, fit.position_rms_mm),
            orientation=_rigid_to_file(fit.orientation, fit.orientation_rms_deg),
        )
        for (k, j), fit in sorted(model.lines.items())
    )
    return PaperParameters(
        height_nodes_mm=tuple(float(v) for v in hn),
        angle_nodes_deg=tuple(float(v) for v in an),
        lines=lines,
        line_fit=model.line_fit,
    )


def paper_model_to_text(
    model: PaperModel, rig: RigConfig, provenance: Provenance, created_at: str
) -> str:
    parameters = paper_parameters(model).model_dump(mode="json")
    return model_to_text(
        PAPER, parameters, rig, provenance=provenance, created_at=created_at, requested_method=PAPER
    )


def _first_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"]) or "(top level)"
    return f"{loc}: {first['msg']}"


def parse_model_text(text: str, source: str = "model") -> ModelDocument:
    """The validated model document; ModelFileError names what is wrong."""
    try:
        raw: Any = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError) as exc:
        raise ModelFileError(f"{source}: not JSON: {exc}") from exc
    except RecursionError:
        raise ModelFileError(f"{source}: nested deeper than {MAX_NESTING} levels") from None
    if not isinstance(raw, dict):
        raise ModelFileError(f"{source}: expected a JSON object")
    _check_structure(raw, source)
    if raw.get("format") != FORMAT:
        raise ModelFileError(f"{source}: not a rodfeed compensation model (format {FORMAT!r})")
    if raw.get("version") != VERSION:
        hint = " (no checksum: fit it again)" if raw.get("version") == 1 else ""
        raise ModelFileError(
            f"{source}: model format version {raw.get('version')!r}, this rodfeed reads "
            f"{VERSION}{hint}"
        )
    schema: type[ModelFile] | type[FittedModelFile] = (
        FittedModelFile if raw.get("method") in (*FITTED_NAMES, LOCAL) else ModelFile
    )
    try:
        document = schema.model_validate(raw)
    except ValidationError as exc:
        raise ModelFileError(f"{source}: {_first_error(exc)}") from exc
    # After the schema, so that an incomplete file names what it lacks; before any number
    # of it is used.
    if not document.content_sha256:
        raise ModelFileError(f"{source}: no {CHECKSUM_KEY}: not a file rodfeed wrote")
    if document.content_sha256 != content_checksum(raw):
        raise ModelFileError(
            f"{source}: {CHECKSUM_KEY} does not match the content: the file was changed "
            "or damaged after it was written; fit it again"
        )
    return document


def _check_rig(document: ModelDocument, rig: RigConfig, source: str) -> None:
    if document.rig.fingerprint != rig_fingerprint(rig):
        raise ModelFileError(
            f"{source}: fitted for other rig geometry ({document.rig.model}, fingerprint "
            f"{document.rig.fingerprint[:12]}…) than the configured one "
            f"({rig.model}, {rig_fingerprint(rig)[:12]}…); fit it again"
        )


def fitted_model_to_text(
    fitted: FittedMethod,
    rig: RigConfig,
    provenance: Provenance,
    created_at: str,
    requested_method: str,
) -> str:
    return model_to_text(
        fitted.method,
        fitted.to_parameters(),
        rig,
        provenance=provenance,
        created_at=created_at,
        requested_method=requested_method,
    )


def fitted_from_file(
    document: FittedModelFile,
    rig: RigConfig,
    support_scale: np.ndarray,
    source: str = "model",
) -> FittedMethod:
    """The FittedMethod of a validated document, checked against this rig; its validity
    is judged in steps of `support_scale` (see `FittedMethod.from_parameters`)."""
    _check_rig(document, rig, source)
    try:
        fitted = FittedMethod.from_parameters(document.parameters, rig, support_scale)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ModelFileError(f"{source}: parameters: {exc}") from exc
    if fitted.method != document.method:
        raise ModelFileError(
            f"{source}: method {document.method!r} but parameters of {fitted.method!r}"
        )
    return fitted


def local_from_file(
    document: FittedModelFile,
    rig: RigConfig,
    support_scale: np.ndarray,
    source: str = "model",
) -> LocalModel:
    """The LocalModel of a validated `kinematic+local` document, checked against this
    rig (as `fitted_from_file`)."""
    _check_rig(document, rig, source)
    if document.method != LOCAL:
        raise ModelFileError(f"{source}: method {document.method!r}, not {LOCAL!r}")
    try:
        return LocalModel.from_parameters(document.parameters, rig, support_scale)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ModelFileError(f"{source}: parameters: {exc}") from exc


def paper_model_from_file(
    document: ModelFile, rig: RigConfig, sectors: SectorGridConfig, source: str = "model"
) -> PaperModel:
    """The PaperModel of a validated document, checked against this rig."""
    _check_rig(document, rig, source)
    p = document.parameters
    hn, an = np.array(p.height_nodes_mm), np.array(p.angle_nodes_deg)
    if np.any(np.diff(hn) <= 0) or np.any(np.diff(an) <= 0):
        raise ModelFileError(f"{source}: grid nodes must increase")
    grid = SectorGrid(hn, an, sectors.on_line_height_mm, sectors.on_line_angle_deg)
    lines: dict[tuple[int, int], LineFit] = {}
    reflection = p.line_fit == "as-printed"
    for number, line in enumerate(p.lines):
        where = f"{source}: parameters.lines.{number}"
        k = np.flatnonzero(np.isclose(hn, line.height_mm, rtol=0, atol=1e-9))
        j = np.flatnonzero(np.isclose(an, line.angle_deg, rtol=0, atol=1e-9))
        if len(k) != 1 or len(j) != 1:
            raise ModelFileError(f"{where}: ({line.height_mm}, {line.angle_deg}) is not a node")
        key = (int(k[0]), int(j[0]))
        if key in lines:
            raise ModelFileError(f"{where}: line ({line.height_mm}, {line.angle_deg}) twice")
        lines[key] = LineFit(
            key[0],
            key[1],
            line.points,
            line.translation_range_mm,
            _rigid_from_file(line.position, where + ".position", reflection),
            _rigid_from_file(line.orientation, where + ".orientation", reflection),
            line.position.rms,
            line.orientation.rms,
        )
    return PaperModel(grid, lines, line_fit=p.line_fit)
