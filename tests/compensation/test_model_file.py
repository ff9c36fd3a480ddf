"""Interfaces §3: the model file round-trips, refuses damage and other rigs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from compensation import paper, paper_scalar
from compensation.errors import ModelFileError
from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from compensation.model_file import (
    CHECKSUM_KEY,
    Provenance,
    content_checksum,
    paper_model_from_file,
    paper_model_to_text,
    parse_model_text,
)
from config import RodfeedConfig
from config.schema import PaperWeights
from tests.support.rig import make_teaching, random_sensors, rigid_error

PROVENANCE = Provenance(
    teaching_file="teach.csv",
    sha256="0" * 64,
    rows=380,
    rows_used=380,
    created_at="2026-12-14T00:00:00+00:00",
)


@pytest.fixture(scope="module")
def text_and_model(chain: Chain, grid: SectorGrid, config: RodfeedConfig):  # type: ignore[no-untyped-def]
    model = paper.fit(make_teaching(chain, grid, rigid_error()), chain, grid)
    return paper_model_to_text(model, config.rig, PROVENANCE, PROVENANCE.created_at), model


def test_round_trip_predicts_the_same(text_and_model, chain: Chain, config: RodfeedConfig) -> None:  # type: ignore[no-untyped-def]
    text, model = text_and_model
    again = paper_model_from_file(parse_model_text(text), config.rig, config.sectors)
    q = random_sensors(100, np.random.default_rng(4))
    a = paper_scalar.predict(model, chain, config.working_range, PaperWeights(), q)
    b = paper_scalar.predict(again, chain, config.working_range, PaperWeights(), q)
    np.testing.assert_array_equal(a.corrected, b.corrected)


def _signed(document: dict) -> str:  # type: ignore[type-arg]
    """The document with a checksum that matches it: damage past the checksum."""
    document[CHECKSUM_KEY] = content_checksum(document)
    return json.dumps(document)


def _damaged(text: str, path: list[str | int], value: object) -> str:
    document = json.loads(text)
    node = document
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return _signed(document)


@pytest.mark.parametrize(
    ("path", "value", "fragment"),
    [
        (["format"], "something-else", "not a rodfeed compensation model"),
        (["version"], 3, "version 3"),
        (["method"], "magic", "method"),
        (
            ["parameters", "lines", 0, "position", "rotation"],
            [[2, 0, 0], [0, 1, 0], [0, 0, 1]],
            "not a proper rotation",
        ),
        (["parameters", "lines", 0, "height_mm"], 55.0, "is not a node"),
        (["parameters", "lines", 0, "points"], 0, "parameters.lines.0.points"),
        (["parameters", "height_nodes_mm"], [0.0, 0.0], "grid nodes must increase"),
        (["rig", "fingerprint"], "abc", "other rig geometry"),
        (["surprise"], 1, "surprise"),
    ],
)
def test_damage_is_refused_with_a_reason(
    text_and_model,
    config: RodfeedConfig,  # type: ignore[no-untyped-def]
    path: list[str | int],
    value: object,
    fragment: str,
) -> None:
    text, _ = text_and_model
    with pytest.raises(ModelFileError, match=fragment):
        paper_model_from_file(
            parse_model_text(_damaged(text, path, value), "m.json"),
            config.rig,
            config.sectors,
            "m.json",
        )


def test_duplicate_line_is_refused(text_and_model, config: RodfeedConfig) -> None:  # type: ignore[no-untyped-def]
    text, _ = text_and_model
    document = json.loads(text)
    document["parameters"]["lines"].append(document["parameters"]["lines"][0])
    with pytest.raises(ModelFileError, match="twice"):
        paper_model_from_file(parse_model_text(_signed(document)), config.rig, config.sectors)


def test_truncated_file_is_refused(text_and_model) -> None:  # type: ignore[no-untyped-def]
    text, _ = text_and_model
    with pytest.raises(ModelFileError, match="not JSON"):
        parse_model_text(text[: len(text) // 2], "m.json")


def test_a_change_after_writing_is_refused_by_the_checksum(text_and_model) -> None:  # type: ignore[no-untyped-def]
    text, _ = text_and_model
    document = json.loads(text)
    document["parameters"]["lines"][0]["position"]["translation"][0] += 1e6
    with pytest.raises(ModelFileError, match="does not match the content"):
        parse_model_text(json.dumps(document), "m.json")
    del document[CHECKSUM_KEY]
    with pytest.raises(ModelFileError, match="no content_sha256"):
        parse_model_text(json.dumps(document), "m.json")


@pytest.mark.parametrize(
    ("raw", "fragment"),
    [
        ('{"a": NaN}', "not JSON"),
        ('{"a": [1e400]}', "a.0: inf is not finite"),
        ("[" * 60_000 + "]" * 60_000, "nested deeper"),
        ('{"a":' * 40 + "1" + "}" * 40, "nested deeper"),
    ],
)
def test_numbers_must_be_finite_and_nesting_bounded(raw: str, fragment: str) -> None:
    with pytest.raises(ModelFileError, match=fragment):
        parse_model_text(raw, "m.json")


def test_version_1_without_a_checksum_says_fit_again(text_and_model) -> None:  # type: ignore[no-untyped-def]
    document = json.loads(text_and_model[0])
    document["version"] = 1
    with pytest.raises(ModelFileError, match="fit it again"):
        parse_model_text(json.dumps(document), "m.json")
