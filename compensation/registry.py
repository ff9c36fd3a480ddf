"""The compensation methods, by name: one table, as python-can's `BACKENDS` is for buses.

An entry (`Method`) says what a method is in one line and carries everything its fit
and its models need: how to fit it to a teaching set in memory (`fit`), how many steps
that fit reports (`steps`), how to read one of its models back from a model file's
document (`load`), and, for a method fitted on the rig's chain alone, that fit with the
GP's knobs, returning the method's own model (`fit_model`). Nothing else picks a
method's fit, step count or load by its name: `fit`, `fit_steps`, `load` and
`fit_method` look the entry up (the model file picks one of its two layouts by the
name: the format's own, `compensation.model_file`).

What `fit` and `load` return is a `FittedModel`: it gives its parameters for the model
file (written by `compensation.model_file.model_to_text`) and compiles into a
`Predictor`, the one interface the feed cycle, `rodfeed predict` and the gateway use,
whatever the method (the protocols, with `MethodSetup`, are in
`compensation.protocols`; this module gives them to its callers). `auto` is an entry
too: it fits and returns the model it picked, which is stored, and loaded, under that
model's name.

Names: a protocol is named for its role (`FittedModel`, `Predictor`, `Prediction`); a
concrete class for its method family and its part: `<family>Model` the fitted
parameters, `<family>Fit` the `FittedModel` around them, `<family>Predictor` the
compiled `Predictor` (one query on floats), `<family>BatchPredictor` its vectorised
path alone, `<family>Prediction` its answers:

* `Paper`: `paper` (`compensation.paper`; fit and load in `compensation.paper_fit`;
  `PaperPredictor` in `compensation.paper_scalar`);
* `KinematicGP`: `kinematic` and `kinematic+gp` (`compensation.methods`; fit and load
  in `compensation.kinematic_gp_fit`; `KinematicGPPredictor` in
  `compensation.fitted_scalar`);
* `Local`: `kinematic+local` (`compensation.sector`, with `LocalPredictor`; fit and
  load in `compensation.local_fit`);
* `Fitted`: what the last two families share (`FittedPrediction`, the model file's
  `FittedModelFile`).

The names and their order are `config.schema.METHOD_NAMES` (the configuration's
`default_method` is one of them, and config cannot import this module); the table is
checked against them on import.

A new method: its pure module (as `compensation.sector`), its `FittedModel` with the
entry's fit and load in a module beside it (as `compensation.local_fit`), an entry in
`METHODS`, its name in `config.schema.MethodName`, and its name in the layout of the
fitted methods of `compensation.model_file` (or a layout of its own there): the file
validates a model's method against its layout.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from compensation import auto, kinematic_gp_fit, local_fit, paper, paper_fit, sector
from compensation.errors import InputError, ModelFileError
from compensation.kinematics import Chain
from compensation.methods import (
    FITTED_NAMES,
    KINEMATIC_GP_STEPS,
    KINEMATIC_STEPS,
    FitCache,
    KinematicGPModel,
    RigScales,
    Step,
    fit_kinematic,
    fit_kinematic_gp,
    no_step,
)
from compensation.model_file import ModelDocument
from compensation.protocols import (
    Fit,
    FittedModel,
    Load,
    MethodSetup,
    ModelFit,
    Number,
    Prediction,
    Predictor,
)
from compensation.residual import HYPER_MAX_POINTS
from compensation.sector import LocalModel
from compensation.teaching import TeachingSet
from config.base import METHOD_NAMES, MethodName
from config.schema import RigConfig, SensorsConfig, WorkingRangeConfig

__all__ = [
    "METHODS",
    "FittedModel",
    "Method",
    "MethodSetup",
    "Number",
    "Prediction",
    "Predictor",
    "describe_methods",
    "fit",
    "fit_method",
    "fit_steps",
    "load",
    "method",
]


@dataclass(frozen=True)
class Method:
    """One method: its name and summary, and everything its fit and its models need."""

    name: MethodName
    summary: str
    fit: Fit
    # How many times `fit` calls its step on so many taught poses (a progress bar's length).
    steps: Callable[[int], int]
    # None: its models are stored under another entry's name (`auto`).
    load: Load | None = None
    # The fit on the rig's chain alone (`fit_method`); None: the paper's, which needs the
    # sector grid of the configuration (`compensation.paper.fit`).
    fit_model: ModelFit[KinematicGPModel | LocalModel] | None = None


def _always(steps: int) -> Callable[[int], int]:
    def count(poses: int) -> int:
        del poses  # as many whatever the teaching set
        return steps

    return count


METHODS: tuple[Method, ...] = (
    Method(
        "paper",
        "the paper's method: per boundary-line Kabsch fits of positions and Euler triplets, "
        "blended inside a sector by distance/direction weights; needs every line taught "
        "(compensation.paper)",
        paper_fit.fit,
        _always(paper_fit.PAPER_STEPS),
        paper_fit.load,
    ),
    Method(
        "kinematic",
        "kinematic identification by nonlinear least squares: base transform, link offsets, "
        "feed point, axis and tool rotations, sensor scales and zeros, from any taught poses; "
        "unidentifiable parameters fixed or regularised",
        kinematic_gp_fit.fitter(fit_kinematic),
        _always(KINEMATIC_STEPS),
        kinematic_gp_fit.load,
        fit_kinematic,
    ),
    Method(
        "kinematic+gp",
        "kinematic identification plus a Gaussian process (Matérn 5/2) on the residual "
        "positions and rotation vectors, with a predictive uncertainty",
        kinematic_gp_fit.fitter(fit_kinematic_gp),
        _always(KINEMATIC_GP_STEPS),
        kinematic_gp_fit.load,
        fit_kinematic_gp,
    ),
    Method(
        "kinematic+local",
        "for few poses in one region (a sector's lines): kinematic identification shrunk "
        "toward the nominal rig, plus a low-order correction over the region's (H, L, θ), "
        "chosen by leave-one-line-out; refuses outside the region it was taught on "
        "(compensation.sector)",
        local_fit.fit,
        _always(sector.LOCAL_STEPS),
        local_fit.load,
        sector.fit_kinematic_local,
    ),
    Method(
        "auto",
        auto.SUMMARY,
        auto.fit,
        auto.fit_steps,
        None,
        auto.fit_auto,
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
    return method(name).fit(teaching, setup, step or no_step, cache)


def fit_steps(name: str, poses: int) -> int:
    """How many steps `fit` reports for `name` on `poses` taught poses."""
    return method(name).steps(poses)


def fit_method(  # noqa: PLR0917 - the common arguments of every fitted method
    name: str,
    teaching: TeachingSet,
    chain: Chain,
    rig: RigConfig,
    sensors_cfg: SensorsConfig | None = None,
    working: WorkingRangeConfig | None = None,
    *,
    scales: RigScales,
    restarts: int = 3,
    seed: int = 0,
    gp_max_points: int = HYPER_MAX_POINTS,
    step: Step = no_step,
    cache: FitCache | None = None,
) -> KinematicGPModel | LocalModel:
    """Fit one method other than the paper's (`kinematic`, `kinematic+gp`,
    `kinematic+local`, `auto`) on the rig's chain alone, returning its own model.

    `chain` must be the nominal chain of `rig` (it only checks that); `sensors_cfg`
    bounds the plausible sensor values of the teaching set; `working` is accepted for
    the common arguments (the support, not the range, limits these models); `scales`
    are the rig's units of sensor space (`RigScales.from_config`).
    `restarts` and `gp_max_points` trade the GP's hyperparameter fit against time.
    `step` is called with what comes next, `fit_steps(name, len(teaching))` times."""
    model_fit = method(name).fit_model
    if model_fit is None:
        raise InputError(
            f"{name}: not fitted on the chain alone: the paper's method is fitted by "
            "compensation.paper.fit on its sector grid, every method by "
            "compensation.registry.fit"
        )
    return model_fit(
        teaching,
        chain,
        rig,
        sensors_cfg,
        working,
        scales=scales,
        restarts=restarts,
        seed=seed,
        gp_max_points=gp_max_points,
        step=step,
        cache=cache,
    )


def load(document: ModelDocument, setup: MethodSetup, source: str = "model") -> FittedModel:
    """The model of a validated model file document, checked against this rig."""
    entry = _BY_NAME.get(document.method)
    if entry is None or entry.load is None:  # pragma: no cover - the schema knows the names
        raise ModelFileError(f"{source}: no method reads models of {document.method!r}")
    return entry.load(document, setup, source)
