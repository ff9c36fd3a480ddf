"""The compensation methods, by name: one table, as python-can's `BACKENDS` is for buses.

An entry (`Method`) says what a method is in one line, how to fit it to a teaching set
in memory, and how to read one of its models back from a model file's document. What
`fit` and `load` return is a `FittedModel`: it gives its parameters for the model file
(written by `compensation.model_file.model_to_text`) and compiles into a `Predictor`,
the one interface the feed cycle, `rodfeed predict` and the gateway use, whatever the
method. `auto` is an entry too: it fits and returns the model it picked, which is
stored, and loaded, under that model's name.

The names and their order are `config.schema.METHOD_NAMES` (the configuration's
`default_method` is one of them, and config cannot import this module); the table is
checked against them on import.

A new method: its pure module (as `compensation.methods`), a `FittedModel` for its
models here, an entry in `METHODS`, its name in `config.schema.MethodName`, and a
document layout in `compensation.model_file` if neither of the two there fits it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from compensation import paper, sector
from compensation.crossval import AUTO_FOLDS
from compensation.errors import InputError, ModelFileError, UnfittableError
from compensation.fitted_scalar import KinematicGPPredictor
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.methods import (
    AUTO_MIN_GAIN,
    AUTO_MIN_POSES,
    FITTED_NAMES,
    FitCache,
    FittedMethod,
    RigScales,
    Step,
    fit_method,
)
from compensation.methods import fit_steps as methods_fit_steps
from compensation.model_file import (
    FittedModelFile,
    ModelDocument,
    ModelFile,
    fitted_from_file,
    local_from_file,
    paper_model_from_file,
    paper_parameters,
)
from compensation.paper_scalar import PaperPredictor
from compensation.teaching import TeachingSet
from config.base import METHOD_NAMES, MethodName
from config.schema import (
    CompensationConfig,
    PaperWeights,
    RigConfig,
    RodfeedConfig,
    SectorGridConfig,
    SensorsConfig,
    WorkingRangeConfig,
)

FloatArray = NDArray[np.float64]
# Rounds a computed number for output (the caller's choice of decimals).
Number = Callable[[float], float]


# --- what every method's compiled model is ------------------------------------------------


class Prediction(Protocol):
    """A batch of N answers. Refused queries have reason > 0 and NaN poses."""

    @property
    def theoretical(self) -> FloatArray: ...  # (N, 6) canonical, NaN where out of range

    @property
    def corrected(self) -> FloatArray: ...  # (N, 6) canonical, NaN where refused

    @property
    def reason(self) -> NDArray[np.int64]: ...  # 0 answered, else a Reason code

    @property
    def message(self) -> list[str | None]: ...  # why, where refused

    @property
    def answered(self) -> NDArray[np.bool_]: ...

    def detail(self, i: int, number: Number) -> dict[str, object]:
        """How answer `i` came about, JSON-ready (the method's own account)."""
        ...


class Predictor(Protocol):
    """A model compiled for fast repeated prediction."""

    @property
    def method(self) -> str: ...

    def predict(self, sensors: FloatArray, params: PaperWeights) -> Prediction:
        """Answers for queries (N, 3) of corrected height, translation, angle; `params` are
        the paper's weights (the other methods have none)."""
        ...


@dataclass(frozen=True)
class MethodSetup:
    """What the methods need of the configuration, with the chain built once."""

    rig: RigConfig
    chain: Chain
    sensors: SensorsConfig
    working: WorkingRangeConfig
    sectors: SectorGridConfig
    compensation: CompensationConfig
    scales: RigScales

    @classmethod
    def from_config(cls, config: RodfeedConfig) -> MethodSetup:
        return cls(
            config.rig,
            Chain.from_config(config.rig),
            config.sensors,
            config.working_range,
            config.sectors,
            config.compensation,
            RigScales.from_config(config.compensation),
        )


class FittedModel(Protocol):
    """A fitted model of some method, as `fit` and `load` return it."""

    @property
    def method(self) -> str:
        """What the model file says it is (`auto` answers with one of the others)."""
        ...

    @property
    def rows_used(self) -> int: ...  # taught poses the model rests on

    @property
    def unassigned_lines(self) -> tuple[int, ...]: ...  # teaching lines it could not use

    def to_parameters(self) -> dict[str, Any]:
        """The model file's `parameters` (JSON-ready)."""
        ...

    def compile(self, setup: MethodSetup) -> Predictor: ...

    def taught_queries(self) -> FloatArray:
        """Sensor positions (N, 3) it was taught at: where its corrections are checked."""
        ...

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        """What `rodfeed fit` reports of it, after the model's path: `requested` is the
        method asked for, `rows` the taught poses it was given."""
        ...


# --- the two families of models ----------------------------------------------------------


@dataclass(frozen=True)
class PaperFit:
    """A model of the paper's method: boundary-line fits on the sector grid."""

    model: paper.PaperModel

    @property
    def method(self) -> str:
        return paper.METHOD

    @property
    def rows_used(self) -> int:
        return sum(line.points for line in self.model.lines.values())

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return self.model.unassigned_rows

    def to_parameters(self) -> dict[str, Any]:
        return paper_parameters(self.model).model_dump(mode="json")

    def compile(self, setup: MethodSetup) -> Predictor:
        return PaperPredictor.build(self.model, setup.chain, setup.working)

    def taught_queries(self) -> FloatArray:
        """Each line's node at the ends and the middle of its taught translations."""
        hn, an = self.model.grid.height_nodes_mm, self.model.grid.angle_nodes_deg
        rows = []
        for (k, j), line in self.model.lines.items():
            lo, hi = line.translation_range_mm
            rows += [(hn[k], t, an[j]) for t in (lo, 0.5 * (lo + hi), hi)]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        grid, lines = self.model.grid, self.model.lines.values()
        hn, an = grid.height_nodes_mm, grid.angle_nodes_deg
        return {
            "method": requested,
            "rows": rows,
            "rows_used": self.rows_used,
            "lines": len(self.model.lines),
            "lines_possible": int(np.prod(grid.shape)),
            "unassigned_lines": list(self.model.unassigned_rows),
            "undersized_lines": [
                {"height_mm": float(hn[k]), "angle_deg": float(an[j])}
                for k, j in self.model.undersized_lines
            ],
            "position_rms_mm": number(max(line.position_rms_mm for line in lines)),
            "orientation_rms_deg": number(max(line.orientation_rms_deg for line in lines)),
            "line_fit": self.model.line_fit,
        }


@dataclass(frozen=True)
class KinematicFit:
    """A model of `compensation.methods`: identified kinematics, perhaps with a GP."""

    fitted: FittedMethod

    @property
    def method(self) -> str:
        return self.fitted.method

    @property
    def rows_used(self) -> int:
        return len(self.fitted.support)

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return ()

    def to_parameters(self) -> dict[str, Any]:
        return self.fitted.to_parameters()

    def compile(self, setup: MethodSetup) -> Predictor:
        c = setup.compensation
        return KinematicGPPredictor(
            self.fitted,
            setup.chain,
            setup.working,
            c.max_support_distance,
            c.max_std_mm,
            c.max_std_deg,
        )

    def taught_queries(self) -> FloatArray:
        return np.asarray(self.fitted.support, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        del number  # the identification report is given as it is
        return {
            "method": self.method,
            "requested_method": requested,
            "rows": rows,
            "rows_used": rows,
            "choice": dict(self.fitted.choice) or None,
            "identification": self.fitted.kinematic.report,
        }


@dataclass(frozen=True)
class LocalFit:
    """A model of `compensation.sector`: shrunk identification plus a low-order
    correction over the one region it was taught on."""

    model: sector.LocalModel

    @property
    def method(self) -> str:
        return self.model.method

    @property
    def rows_used(self) -> int:
        return len(self.model.support)

    @property
    def unassigned_lines(self) -> tuple[int, ...]:
        return ()

    def to_parameters(self) -> dict[str, Any]:
        return self.model.to_parameters()

    def compile(self, setup: MethodSetup) -> Predictor:
        c = setup.compensation
        return sector.LocalPredictor(
            self.model,
            setup.chain,
            setup.working,
            c.max_support_distance,
            c.max_std_mm,
            c.max_std_deg,
        )

    def taught_queries(self) -> FloatArray:
        return np.asarray(self.model.support, dtype=np.float64).reshape(-1, 3)

    def summary(self, requested: str, rows: int, number: Number) -> dict[str, object]:
        del number  # the reports are given as they are
        return {
            "method": self.method,
            "requested_method": requested,
            "rows": rows,
            "rows_used": rows,
            "choice": dict(self.model.choice) or None,
            "region": {
                "low": self.model.region_low.tolist(),
                "high": self.model.region_high.tolist(),
            },
            "identification": self.model.kinematic.report,
        }


# --- the table ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """One method: its name and summary, how to fit it, how to read its models back."""

    name: MethodName
    summary: str
    fit: Callable[[TeachingSet, MethodSetup, Step, FitCache | None], FittedModel]
    # None: its models are stored under another entry's name (`auto`).
    load: Callable[[ModelDocument, MethodSetup, str], FittedModel] | None = None


def _fit_paper(
    teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
) -> FittedModel:
    del cache  # nothing to share: the paper's method fits its lines on its own
    step("boundary-line fits")
    grid = SectorGrid.from_config(setup.sectors, setup.working)
    model = paper.fit(
        teaching,
        setup.chain,
        grid,
        setup.sectors.min_points_per_line,
        setup.compensation.line_fit,
    )
    if not model.lines:
        raise UnfittableError(
            f"no boundary line has {setup.sectors.min_points_per_line} or more taught poses "
            "within the on-line tolerance of its node"
        )
    return PaperFit(model)


def _load_paper(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    if not isinstance(document, ModelFile):  # parse_model_text gives each method its layout
        raise ModelFileError(f"{source}: not in the layout of the paper's models")
    return PaperFit(paper_model_from_file(document, setup.rig, setup.sectors, source))


def _fitter(
    name: MethodName,
) -> Callable[[TeachingSet, MethodSetup, Step, FitCache | None], FittedModel]:
    def fit(
        teaching: TeachingSet, setup: MethodSetup, step: Step, cache: FitCache | None
    ) -> FittedModel:
        fitted = fit_method(
            name,
            teaching,
            setup.chain,
            setup.rig,
            setup.sensors,
            setup.working,
            scales=setup.scales,
            step=step,
            cache=cache,
        )
        if isinstance(fitted, sector.LocalModel):
            return LocalFit(fitted)
        return KinematicFit(fitted)

    return fit


def _load_fitted(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    if not isinstance(document, FittedModelFile):  # as in _load_paper
        raise ModelFileError(f"{source}: not in the layout of the fitted models")
    return KinematicFit(fitted_from_file(document, setup.rig, setup.scales.support, source))


def _load_local(document: ModelDocument, setup: MethodSetup, source: str) -> FittedModel:
    if not isinstance(document, FittedModelFile):  # as in _load_paper
        raise ModelFileError(f"{source}: not in the layout of the fitted models")
    return LocalFit(local_from_file(document, setup.rig, setup.scales.support, source))


METHODS: tuple[Method, ...] = (
    Method(
        "paper",
        "the paper's method: per boundary-line Kabsch fits of positions and Euler triplets, "
        "blended inside a sector by distance/direction weights; needs every line taught "
        "(compensation.paper)",
        _fit_paper,
        _load_paper,
    ),
    Method(
        "kinematic",
        "kinematic identification by nonlinear least squares: base transform, link offsets, "
        "feed point, axis and tool rotations, sensor scales and zeros, from any taught poses; "
        "unidentifiable parameters fixed or regularised",
        _fitter("kinematic"),
        _load_fitted,
    ),
    Method(
        "kinematic+gp",
        "kinematic identification plus a Gaussian process (Matérn 5/2) on the residual "
        "positions and rotation vectors, with a predictive uncertainty",
        _fitter("kinematic+gp"),
        _load_fitted,
    ),
    Method(
        "kinematic+local",
        "for few poses in one region (a sector's lines): kinematic identification shrunk "
        "toward the nominal rig, plus a low-order correction over the region's (H, L, θ), "
        "chosen by leave-one-line-out; refuses outside the region it was taught on "
        "(compensation.sector)",
        _fitter("kinematic+local"),
        _load_local,
    ),
    Method(
        "auto",
        "kinematic+local on poses spanning one small region when it lowers the "
        "leave-one-line-out error by "
        f"{AUTO_MIN_GAIN:.0%}; else kinematic below {AUTO_MIN_POSES} taught poses or when "
        "the GP does not lower the "
        f"{AUTO_FOLDS}-fold cross-validated error by {AUTO_MIN_GAIN:.0%}; kinematic+gp "
        "otherwise (the model records the choice)",
        _fitter("auto"),
    ),
)
_BY_NAME: dict[str, Method] = {m.name: m for m in METHODS}

# A mismatch is a bug of ours: better at import than at the first fit on a rig.
if tuple(_BY_NAME) != METHOD_NAMES or len(_BY_NAME) != len(METHODS):
    raise RuntimeError(
        f"compensation.registry lists {[m.name for m in METHODS]}, config.schema.METHOD_NAMES "
        f"{list(METHOD_NAMES)}"
    )
if any(_BY_NAME[n].load is None for n in (paper.METHOD, *FITTED_NAMES, sector.METHOD)):
    raise RuntimeError("compensation.registry: a method whose models are stored cannot load them")


def method(name: str) -> Method:
    """The entry of `name`; InputError names the known ones."""
    entry = _BY_NAME.get(name)
    if entry is None:
        raise InputError(f"unknown method {name!r} (known: {', '.join(METHOD_NAMES)})")
    return entry


def describe_methods() -> list[dict[str, str]]:
    """Name and one-line summary of every method, in the order of METHOD_NAMES."""
    return [{"name": m.name, "summary": m.summary} for m in METHODS]


def fit(
    name: str,
    teaching: TeachingSet,
    setup: MethodSetup,
    step: Step | None = None,
    cache: FitCache | None = None,
) -> FittedModel:
    """Method `name` fitted to a teaching set, in memory; `step` is told what comes next,
    `fit_steps(name, len(teaching))` times; `cache` shares the identification and the GP
    between fits of several methods to the same set (`methods.FitCache`)."""
    return method(name).fit(teaching, setup, step or _no_step, cache)


def fit_steps(name: str, poses: int) -> int:
    """How many steps `fit` reports for `name` on `poses` taught poses."""
    return 1 if name == paper.METHOD else methods_fit_steps(name, poses)


def _no_step(what: str) -> None:
    del what


def load(document: ModelDocument, setup: MethodSetup, source: str = "model") -> FittedModel:
    """The model of a validated model file document, checked against this rig."""
    entry = _BY_NAME.get(document.method)
    if entry is None or entry.load is None:  # pragma: no cover - the schema knows the names
        raise ModelFileError(f"{source}: no method reads models of {document.method!r}")
    return entry.load(document, setup, source)
