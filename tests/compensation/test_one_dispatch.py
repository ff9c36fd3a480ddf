"""`compensation.registry.METHODS` is the only table of methods: each entry fits, counts
its steps, loads and fits on the chain alone through its own functions, and what the
registry and the gateway do with a method name is done through its entry."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from compensation import registry
from compensation.methods import FitCache, RigScales
from compensation.model_file import Provenance, model_to_text, parse_model_text
from compensation.registry import METHODS, Method, MethodSetup
from compensation.teaching import TeachingSet, parse_teaching_csv
from config import RodfeedConfig
from config.base import METHOD_NAMES
from gateway.shared import fitting
from tests.support.paths import PAPER_TABLE4

# The paper's 16 taught poses (Table 4): every method fits them (auto picks one of them).
PAPER_DATA = PAPER_TABLE4
PROVENANCE = Provenance(
    teaching_file="teach.csv", sha256="0" * 64, rows=16, rows_used=16, created_at="2026-01-01"
)


@pytest.fixture(scope="module")
def teaching() -> TeachingSet:
    return parse_teaching_csv(PAPER_DATA.read_text())


def _text(fitted: registry.FittedModel, config: RodfeedConfig, requested: str) -> str:
    return model_to_text(
        fitted.method,
        fitted.to_parameters(),
        config.rig,
        provenance=PROVENANCE,
        created_at=PROVENANCE.created_at,
        requested_method=requested,
    )


@pytest.mark.parametrize("entry", METHODS, ids=[m.name for m in METHODS])
def test_every_entry_fits_and_loads_through_its_own_functions(
    config: RodfeedConfig, teaching: TeachingSet, entry: Method
) -> None:
    # A looser std bound (10 mm) than shipped, as in test_finite_json: then every method
    # answers at its taught poses.
    compensation = config.compensation.model_copy(update={"max_std_mm": 10.0})
    setup = MethodSetup.from_config(config.model_copy(update={"compensation": compensation}))
    cache = FitCache(teaching)
    said: list[str] = []
    fitted = entry.fit(teaching, setup, said.append, cache)
    assert 1 <= len(said) <= entry.steps(len(teaching)), said
    # Stored under its own name, or (auto) under the name of the entry it picked, which
    # reads it back: the same parameters, the same file to the byte.
    stored = entry if entry.load is not None else registry.method(fitted.method)
    assert stored.load is not None
    assert stored.name == fitted.method
    text = _text(fitted, config, entry.name)
    loaded = stored.load(parse_model_text(text), setup, "teach.json")
    assert loaded.method == fitted.method
    assert _text(loaded, config, entry.name) == text
    queries = fitted.taught_queries()
    answer = loaded.compile(setup).predict(queries, config.compensation.paper)
    assert answer.answered.all(), answer.message
    again = fitted.compile(setup).predict(queries, config.compensation.paper)
    np.testing.assert_array_equal(answer.corrected, again.corrected)
    if entry.fit_model is None:  # the paper's: fitted on its sector grid only
        return
    # The same fit on the chain alone, from the same cache: the same model.
    model = entry.fit_model(
        teaching,
        setup.chain,
        config.rig,
        config.sensors,
        config.working_range,
        scales=RigScales.from_config(config.compensation),
        cache=cache,
    )
    assert model.method == fitted.method
    assert json.dumps(model.to_parameters()) == json.dumps(fitted.to_parameters())


def test_a_replaced_entry_is_all_a_method_is(
    monkeypatch: pytest.MonkeyPatch, config: RodfeedConfig, teaching: TeachingSet
) -> None:
    """Swap the entry of a name for a stand-in: the registry's fit, steps, load and fit on
    the chain alone, and the gateway's fit, all reach the stand-in: nothing else
    dispatches on the name."""
    setup = MethodSetup.from_config(config)
    real = registry.fit("kinematic", teaching, setup)
    document = parse_model_text(_text(real, config, "kinematic"))
    calls: list[str] = []

    def fit(*args: object) -> registry.FittedModel:
        calls.append("fit")
        return real

    def steps(poses: int) -> int:
        calls.append("steps")
        return 42

    def load(*args: object) -> registry.FittedModel:
        calls.append("load")
        return real

    def fit_model(*args: object, **kwargs: object) -> object:
        calls.append("fit_model")
        return real

    stand_in = dataclasses.replace(
        registry.method("kinematic"), fit=fit, steps=steps, load=load, fit_model=fit_model
    )
    monkeypatch.setitem(registry._BY_NAME, "kinematic", stand_in)
    assert registry.fit("kinematic", teaching, setup) is real
    assert registry.fit_steps("kinematic", len(teaching)) == 42
    assert registry.load(document, setup) is real
    scales = RigScales.from_config(config.compensation)
    assert registry.fit_method("kinematic", teaching, setup.chain, config.rig, scales=scales)
    assert fitting.fit_model(config, teaching, "kinematic", "teach.csv") is real
    assert calls == ["fit", "steps", "load", "fit_model", "fit"]


def test_the_table_is_the_configurations_names() -> None:
    assert tuple(m.name for m in METHODS) == METHOD_NAMES
    assert [m["name"] for m in registry.describe_methods()] == list(METHOD_NAMES)
    # Every entry carries its own functions, none shared with another's by accident of
    # a name: the fitted methods' fits differ.
    fits = [m.fit_model for m in METHODS if m.fit_model is not None]
    assert len(set(map(id, fits))) == len(fits)
    assert all(callable(m.fit) and callable(m.steps) for m in METHODS)
