"""The compensation model file (interfaces §3, §14): JSON with format name and version.

    {"format": "rodfeed-compensation-model", "version": 2,
     "method": "paper", "created_at": "…",
     "rig": {"model": "ZDY4500LK", "fingerprint": "<sha256 of the rig geometry>"},
     "provenance": {"teaching_file": "…", "sha256": "…", "rows": N, "created_at": "…", …},
     "parameters": {…method-specific…},
     "content_sha256": "<sha256 of the canonical JSON of everything else>",
     "signature": {"scheme": "ed25519", "key_id": "…", "value": "<base64>"}}

`content_sha256` is the SHA-256 of the document without that key and without the
signature, as canonical JSON (sorted keys, no spaces, UTF-8): a model truncated or
damaged on disk is refused before any of its numbers is used. Every number must be
finite (JSON's `NaN`, `Infinity` and overflowing literals such as `1e400` are
refused), and a model fitted for other rig geometry is refused, because its errors
were measured against another chain. Version 1 files (without the checksum) are
refused: fit again.

The checksum is not a seal: whoever edits a model can compute it again. The optional
`signature` is (`compensation.signing`): Ed25519 by the commissioning authority's
private key over `SIGNED_PREFIX` and the canonical JSON of the document without the
signature (the checksum included). With a `VerifyKey` (`[compensation]
model_key_file`), `parse_model_text` refuses a model that is unsigned, signed with
another key or by an unknown scheme, or whose content no longer matches its
signature. A signed model read without a key is used as an unsigned one.

Limits: a model file is at most `MAX_MODEL_BYTES` (a GP model of thousands of poses
is a few MB); the reader refuses a larger one before reading it.

Pure: text in, text out. Writing it atomically is the caller's job
(`drivers.files.write_atomic`).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from compensation.errors import ModelFileError
from compensation.finite_json import NonFiniteError, dumps
from compensation.grid import SectorGrid
from compensation.kabsch import RigidFit
from compensation.methods import FITTED_NAMES, FittedName, KinematicGPModel
from compensation.paper import METHOD as PAPER
from compensation.paper import LineFit, PaperModel
from compensation.sector import METHOD as LOCAL
from compensation.sector import LocalModel
from compensation.signing import SCHEME, SigningKey, VerifyKey
from config.base import LineFitName
from config.schema import RigConfig, SectorGridConfig

FORMAT = "rodfeed-compensation-model"
VERSION = 2
CHECKSUM_KEY = "content_sha256"
SIGNATURE_KEY = "signature"
# Before the signed JSON: a signature of a model is never one of anything else.
SIGNED_PREFIX = b"rodfeed-compensation-model signature v1\n"
MAX_MODEL_BYTES = 32 << 20
# Deeper than this is no model of ours; refusing it keeps json's recursion in bounds.
MAX_NESTING = 32
# No number in a model is larger; beyond float64 it would overflow wherever it is used.
MAX_INTEGER = 2**53

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Vector3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ModelSignature(_Strict):
    """Who signed the model (`compensation.signing`): the scheme, the key's id, the
    signature (base64)."""

    scheme: str = Field(max_length=64)
    key_id: str = Field(max_length=128)
    value: str = Field(max_length=1024)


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
    signature: ModelSignature | None = None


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
    signature: ModelSignature | None = None


# A model file's document: the paper's layout, or the one of the fitted methods.
ModelDocument = ModelFile | FittedModelFile


def canonical_json(document: dict[str, Any]) -> str:
    """Sorted keys, no spaces, no NaN: the text the checksum is taken over."""
    return dumps(document, strict=True, sort_keys=True, separators=(",", ":"))


def content_checksum(document: dict[str, Any]) -> str:
    """SHA-256 of the document without its checksum and its signature."""
    body = {k: v for k, v in document.items() if k not in (CHECKSUM_KEY, SIGNATURE_KEY)}
    return hashlib.sha256(canonical_json(body).encode("utf-8")).hexdigest()


def signed_message(document: dict[str, Any]) -> bytes:
    """What a model's signature is over: the prefix and the canonical JSON of the
    document without its signature (its checksum included)."""
    body = {k: v for k, v in document.items() if k != SIGNATURE_KEY}
    return SIGNED_PREFIX + canonical_json(body).encode("utf-8")


def _with_signature(data: dict[str, Any], key: SigningKey) -> dict[str, Any]:
    body = {k: v for k, v in data.items() if k != SIGNATURE_KEY}
    value = base64.b64encode(key.sign(signed_message(body))).decode("ascii")
    return {**body, SIGNATURE_KEY: {"scheme": SCHEME, "key_id": key.id, "value": value}}


def _indent(method: object) -> int:
    # The paper's models: two spaces; the fitted ones one (their GP weights are long).
    return 2 if method == PAPER else 1


def _document_text(data: dict[str, Any], source: str) -> str:
    try:
        text = dumps(data, strict=True, indent=_indent(data.get("method"))) + "\n"
    except NonFiniteError as exc:
        raise ModelFileError(f"{source}: not written: {exc}") from exc
    size = len(text.encode("utf-8"))
    if size > MAX_MODEL_BYTES:  # a model no reader would take
        raise ModelFileError(
            f"{source}: not written: {size} bytes, more than the {MAX_MODEL_BYTES} a model "
            "file may be (a GP keeps every taught pose: teach fewer, or fit kinematic)"
        )
    return text


def _checksummed_text(document: ModelDocument, signing_key: SigningKey | None) -> str:
    data = document.model_dump(mode="json", exclude={"content_sha256", "signature"})
    try:
        data[CHECKSUM_KEY] = content_checksum(data)
    except NonFiniteError as exc:
        raise ModelFileError(f"the fitted model: not written: {exc}") from exc
    if signing_key is not None:
        data = _with_signature(data, signing_key)
    return _document_text(data, "the fitted model")


def sign_model_text(text: str, key: SigningKey, source: str = "model") -> str:
    """The model of `text`, signed with `key` (a signature it had is replaced); the
    model is checked first (`parse_model_text`): only a whole model is signed."""
    parse_model_text(text, source)
    raw = json.loads(text)
    return _document_text(_with_signature(raw, key), source)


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
    signing_key: SigningKey | None = None,
) -> str:
    """The model file of a fitted model's parameters (its `to_parameters`), with its
    checksum, and signed with `signing_key` if one is given.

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
        return _checksummed_text(paper_document, signing_key)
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
    return _checksummed_text(fitted_document, signing_key)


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


def parse_model_text(
    text: str, source: str = "model", *, verify_key: VerifyKey | None = None
) -> ModelDocument:
    """The validated model document; ModelFileError names what is wrong. With
    `verify_key`, only a model signed with that key (see the module)."""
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
    if verify_key is not None:
        check_signature(raw, document, verify_key, source)
    return document


def check_signature(
    raw: dict[str, Any], document: ModelDocument, key: VerifyKey, source: str
) -> None:
    """The document is signed with `key` over its content; ModelFileError says which
    check fails."""
    signature = document.signature
    if signature is None:
        raise ModelFileError(
            f"{source}: signature: the model is not signed, and [compensation] "
            "model_key_file requires a model signed by the commissioning authority "
            "(rodfeed sign-model)"
        )
    if signature.scheme != SCHEME:
        raise ModelFileError(
            f"{source}: signature: unknown scheme {signature.scheme!r} (this rodfeed "
            f"verifies {SCHEME})"
        )
    if signature.key_id != key.id:
        raise ModelFileError(
            f"{source}: signature: signed with key {signature.key_id!r}, not with the key "
            f"of [compensation] model_key_file ({key.id})"
        )
    try:
        value = base64.b64decode(signature.value, validate=True)
    except (binascii.Error, ValueError):
        value = b""
    if not key.verifies(value, signed_message(raw)):
        raise ModelFileError(
            f"{source}: signature: does not match the content: the model was changed "
            "after it was signed; sign it again (rodfeed sign-model) or fit it again"
        )


def _check_rig(document: ModelDocument, rig: RigConfig, source: str) -> None:
    if document.rig.fingerprint != rig_fingerprint(rig):
        raise ModelFileError(
            f"{source}: fitted for other rig geometry ({document.rig.model}, fingerprint "
            f"{document.rig.fingerprint[:12]}…) than the configured one "
            f"({rig.model}, {rig_fingerprint(rig)[:12]}…); fit it again"
        )


def fitted_model_to_text(
    fitted: KinematicGPModel,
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
) -> KinematicGPModel:
    """The KinematicGPModel of a validated document, checked against this rig; its validity
    is judged in steps of `support_scale` (see `KinematicGPModel.from_parameters`)."""
    _check_rig(document, rig, source)
    try:
        fitted = KinematicGPModel.from_parameters(document.parameters, rig, support_scale)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ModelFileError(f"{source}: parameters: {exc}") from exc
    if fitted.method != document.method:
        raise ModelFileError(
            f"{source}: method {document.method!r} but parameters of {fitted.method!r}"
        )
    _check_covariance(fitted.kinematic.covariance, source)
    return fitted


def _check_covariance(covariance: object, source: str) -> None:
    # Without it the model knows no std, and nothing bounds its error (max_std_mm).
    if covariance is None:
        raise ModelFileError(
            f"{source}: parameters.kinematic: no covariance (a model written before the "
            "identification had one): its error cannot be bounded by max_std_mm; fit it again"
        )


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
        local = LocalModel.from_parameters(document.parameters, rig, support_scale)
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise ModelFileError(f"{source}: parameters: {exc}") from exc
    _check_covariance(local.kinematic.covariance, source)
    return local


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
