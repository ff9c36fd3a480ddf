"""Interfaces §14, state files: generated teaching files, calibration records and models.

* Teaching: whatever the teaching file holds and whatever pose arrives, a taught pose is
  either refused with the file byte for byte as it was, or appended so that the file
  parses with every earlier row as it was and the new row exactly as taught.
* Calibration records: reading never raises; a file that cannot be used is reported.
* Models: a model file either fails to load with a model error, or every target it
  answers keeps the limits, at its own taught poses and anywhere else.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from compensation.errors import CompensationError
from compensation.limits import violations
from compensation.model_file import content_checksum
from compensation.teaching import (
    TeachingSet,
    format_teaching_csv,
    parse_teaching_csv,
)
from config import RodfeedConfig
from drivers.files import FileStoreError
from gateway.errors import CommandError
from gateway.offline import prediction
from gateway.service.store import StateStore
from gateway.shared import fitting, models
from tests.envelope import envelope

# -- teaching -----------------------------------------------------------------------------

finite_sensor = st.tuples(st.floats(-10, 410), st.floats(-450, 450), st.floats(-95, 95))
any_float = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([1e30, -1e30, 1e5])
sensor_values = finite_sensor | st.tuples(any_float, any_float, any_float)
pose_values = st.tuples(
    st.floats(-2000, 2000),
    st.floats(-2000, 2000),
    st.floats(-2000, 2000),
    st.floats(-180, 180),
    st.floats(0, 180),
    st.floats(-180, 180),
) | st.lists(any_float, min_size=6, max_size=6).map(tuple)


@st.composite
def teaching_texts(draw: st.DrawFn) -> str | None:
    kind = draw(st.sampled_from(["none", "empty", "valid", "mutated", "garbage"]))
    if kind == "none":
        return None
    if kind == "empty":
        return draw(st.sampled_from(["", "\n", "\ufeff", "  \n\n"]))
    if kind == "garbage":
        return draw(st.text(max_size=300))
    n = draw(st.integers(1, 5))
    sensors = np.array([draw(finite_sensor) for _ in range(n)])
    poses = np.array([draw(st.tuples(*[st.floats(-1000, 1000)] * 6)) for _ in range(n)])
    extra = draw(st.sampled_from([(), ("label",), ("label", "taught_at"), ("operator",)]))
    values = tuple(
        tuple(
            draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=6))
            for _ in extra
        )
        for _ in range(n)
    )
    text = format_teaching_csv(TeachingSet(sensors, poses, extra, values))
    if draw(st.booleans()):
        text = text.rstrip("\n")
    if draw(st.booleans()):
        text = text.replace("\n", "\r\n")
    if kind == "mutated":
        at = draw(st.integers(0, len(text)))
        text = text[:at] + draw(st.text(max_size=5)) + text[at + draw(st.integers(0, 5)) :]
    return text


@envelope(examples=300)
@given(
    existing=teaching_texts(),
    sensors=sensor_values,
    pose=pose_values,
    label=st.text(max_size=20),
)
def test_a_taught_pose_is_appended_validly_or_not_at_all(
    tmp_path_factory: pytest.TempPathFactory,
    config: RodfeedConfig,
    existing: str | None,
    sensors: tuple[float, float, float],
    pose: tuple[float, ...],
    label: str,
) -> None:
    store = StateStore(tmp_path_factory.mktemp("teach"), config.sensors)
    path = store.teaching_path
    if existing is not None:
        path.write_text(existing, newline="")
    before = path.read_bytes() if path.exists() else None
    refused: CommandError | None = None
    try:
        store.append_taught(sensors, pose, label=label, taught_at="2026-12-15T20:00:00+00:00")
    except CommandError as exc:
        refused = exc
    if refused is not None:
        assert "cannot teach" in str(refused)
        assert (path.read_bytes() if path.exists() else None) == before
        return
    after = path.read_bytes()
    if before is not None:
        assert after.startswith(before)
    teaching = parse_teaching_csv(after.decode(), str(path), config.sensors)
    old = len(parse_teaching_csv(before.decode())) if before and _has_rows(before) else 0
    assert len(teaching) == old + 1
    assert teaching.sensors[-1].tolist() == list(sensors)
    assert teaching.poses[-1].tolist() == list(pose)
    assert all(math.isfinite(v) for v in (*sensors, *pose))


def _has_rows(text: bytes) -> bool:
    try:
        parse_teaching_csv(text.decode())
    except CompensationError:
        return False
    return True


# -- calibration records ------------------------------------------------------------------

record = st.fixed_dictionaries(
    {
        "zero_count": st.integers(-(2**33), 2**33) | st.floats() | st.text(max_size=3),
        "zero_value": st.floats() | st.integers(-(10**7), 10**7) | st.none(),
        "zeroed_at": st.text(max_size=30),
    },
    optional={"previous_zero_count": st.integers(), "surprise": st.integers()},
)
calibration_texts = (
    st.binary(max_size=200).map(lambda b: b.decode("latin-1"))
    | st.dictionaries(
        st.sampled_from(["lift", "translation", "angle", "height"]), record, max_size=3
    ).map(lambda d: json.dumps(d, allow_nan=True))
    | st.integers(0, 20_000).map(lambda n: "[" * n + "]" * n)
)


@envelope(examples=300)
@given(text=calibration_texts)
def test_reading_calibration_records_never_raises(
    tmp_path_factory: pytest.TempPathFactory, text: str
) -> None:
    store = StateStore(tmp_path_factory.mktemp("calibration"))
    store.calibration_path.write_text(text, encoding="latin-1")
    loaded = store.read_calibration()
    if loaded.problem is not None:
        assert "calibration.json" in loaded.problem
        assert loaded.records == {}
        return
    for name, entry in loaded.records.items():
        assert name in ("lift", "translation", "angle")
        assert math.isfinite(entry.zero_value)
        assert isinstance(entry.zero_count, int)


# -- models ---------------------------------------------------------------------------------


def _numbers(node: Any) -> list[float]:
    if isinstance(node, dict):
        return [v for value in node.values() for v in _numbers(value)]
    if isinstance(node, list):
        return [v for value in node for v in _numbers(value)]
    if isinstance(node, int | float) and not isinstance(node, bool):
        return [float(node)]
    return []


def _numeric_paths(node: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    if isinstance(node, dict):
        return [p for k, v in node.items() for p in _numeric_paths(v, (*path, k))]
    if isinstance(node, list):
        return [p for i, v in enumerate(node) for p in _numeric_paths(v, (*path, i))]
    if isinstance(node, int | float) and not isinstance(node, bool):
        return [path]
    return []


@pytest.fixture(scope="module")
def model_documents(
    model: Path, tmp_path_factory: pytest.TempPathFactory, config: RodfeedConfig
) -> list[dict[str, Any]]:
    from compensation.grid import SectorGrid  # noqa: PLC0415
    from compensation.kinematics import Chain  # noqa: PLC0415
    from tests.support.rig import make_teaching, rigid_error  # noqa: PLC0415

    chain = Chain.from_config(config.rig)
    grid = SectorGrid.from_config(config.sectors, config.working_range)
    root = tmp_path_factory.mktemp("kinematic")
    teach = root / "teach.csv"
    teaching = make_teaching(chain, grid, rigid_error(), translations_mm=(-110.0, 440.0))
    teach.write_text(format_teaching_csv(teaching))
    kinematic = root / "kinematic.json"
    fitting.fit(config, teach, kinematic, "kinematic")
    return [json.loads(model.read_text()), json.loads(kinematic.read_text())]


queries = st.lists(
    st.tuples(st.floats(-20, 420), st.floats(-460, 460), st.floats(-95, 95)), min_size=1, max_size=8
)


@envelope(examples=120)
@given(
    which=st.integers(0, 1),
    changes=st.lists(
        st.tuples(
            st.integers(0, 10**6), st.sampled_from([0.0, -1.0, 1e-6, 1.01, 3.0, 1e3, 1e6, 1e300])
        ),
        max_size=4,
    ),
    resign=st.booleans(),
    q=queries,
)
def test_a_model_that_loads_keeps_the_limits(
    tmp_path_factory: pytest.TempPathFactory,
    config: RodfeedConfig,
    model_documents: list[dict[str, Any]],
    which: int,
    changes: list[tuple[int, float]],
    resign: bool,
    q: list[tuple[float, float, float]],
) -> None:
    document = json.loads(json.dumps(model_documents[which]))
    paths = _numeric_paths(document["parameters"])
    for index, factor in changes:
        node = document["parameters"]
        *head, last = paths[index % len(paths)]
        for key in head:
            node = node[key]
        value = node[last]
        node[last] = float(value) * factor if factor != 0.0 else 0.0
    finite = all(
        math.isfinite(value) for value in _numbers(document["parameters"])
    )  # ×1e300 twice is inf: no checksum can be taken, and JSON says Infinity
    if resign and finite:
        document["content_sha256"] = content_checksum(document)
    path = tmp_path_factory.mktemp("model") / "model.json"
    path.write_text(json.dumps(document, allow_nan=True))
    try:
        predictor = models.load_predictor(config, path)
    except (CompensationError, FileStoreError):
        return
    answers = list(
        prediction.predict(config, predictor, np.array(q, dtype=float), config.compensation.paper)
    )
    limits = models.target_limits(config)
    for answer in answers:
        if answer.reason:
            continue
        line = answer.line
        theoretical = [line["theoretical"][k] for k in "xyzabc"]
        corrected = [line["corrected"][k] for k in "xyzabc"]
        assert violations(np.array([theoretical]), np.array([corrected]), limits) == [None]
    changed = json.dumps(document["parameters"]) != json.dumps(model_documents[which]["parameters"])
    assert resign or not changed, "a changed model without a matching checksum was loaded"


@pytest.mark.parametrize(
    ("path", "value"),
    [
        (("support", 0, 0), None),  # JSON null reads as NaN
        (("support", 3), [1e300, 0.0, 0.0]),
        (("kinematic", "parameters", "base.offset_mm.x"), None),
        (("kinematic", "parameters", "base.offset_mm.x"), 1e308),
        (("kinematic", "parameters", "base.offset_mm.x"), True),
    ],
    ids=["null-support", "huge-support", "null-parameter", "huge-parameter", "bool-parameter"],
)
def test_a_fitted_model_with_broken_numbers_is_refused_on_load(
    tmp_path: Path,
    config: RodfeedConfig,
    model_documents: list[dict[str, Any]],
    path: tuple[Any, ...],
    value: Any,
) -> None:
    """Found by the long envelope run: each of these was an internal error in predict."""
    document = json.loads(json.dumps(model_documents[1]))
    node = document["parameters"]
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    document["content_sha256"] = content_checksum(document)
    target = tmp_path / "model.json"
    target.write_text(json.dumps(document))
    with pytest.raises(CompensationError):
        models.load_predictor(config, target)
