"""Interfaces §14 "Configuration": no file and no environment can break the configuration.

Invariant suites (tests/envelope/__init__.py) that throw generated TOML files and `RODFEED_*`
environments at `config.load_config`, and a few of them at the CLI, and assert on every
example:

* `load_config` returns a `RodfeedConfig` or raises `ConfigError`, never anything else;
  the error is one line that starts with the source it blames (the file, or an
  environment variable) and says more than that;
* every configuration that loads keeps the §14 invariants: `rig_id` is one MQTT topic
  level, the link table drives each joint once (the angle by a revolute joint), the CAN
  identifiers are distinct 11-bit ids, the sector grid and the queues are bounded, every
  float is finite and every string is NUL-free Unicode; and the consumers the grid and
  the kinematic chain are built from it without error;
* `rodfeed methods --config FILE` exits 0 or 2, with one line on stderr on 2 and never
  "internal error" or a traceback.

The generated files start from the shipped default's data, mutated at random paths, and
are also wholly random text, random bytes and deeply nested structures.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
import math
import os
import string
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st
from pydantic import BaseModel

from compensation.grid import SectorGrid
from compensation.kinematics import Chain
from config import ConfigError, RodfeedConfig, load_config
from config.base import (
    EMCY_BASE,
    JOINT_VARIABLES,
    MAX_GRID_NODES_PER_AXIS,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
)
from config.loader import ENV_NOT_KEYS, default_text
from gateway.cli import main as cli
from tests.envelope import envelope

DEFAULT: dict[str, Any] = tomllib.loads(default_text())

# --- a small TOML writer: every value inline, so any structure can be written -------------


def toml_string(text: str) -> str:
    out = []
    for char in text:
        if char in '"\\':
            out.append("\\" + char)
        elif ord(char) < 0x20 or ord(char) == 0x7F or 0xD800 <= ord(char) <= 0xDFFF:
            # A surrogate has no TOML escape: the document is invalid, which is a case too.
            out.append(f"\\u{ord(char):04x}")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if abs(value) > 10**4000:  # str() refuses beyond 4300 digits; TOML takes hex
            return hex(value) if value > 0 else "-" + "9" * 5000
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(item) for item in value) + "]"
    if isinstance(value, Mapping):
        items = (f"{toml_string(str(k))} = {toml_value(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    raise TypeError(f"no TOML for {value!r}")


def toml_document(data: Mapping[str, Any]) -> str:
    return "".join(f"{toml_string(key)} = {toml_value(value)}\n" for key, value in data.items())


def test_the_writer_round_trips_the_shipped_default() -> None:
    assert tomllib.loads(toml_document(DEFAULT)) == DEFAULT


# --- names: the schema's sections and keys, and ones that are not -----------------------


def schema_paths(model: type[BaseModel], prefix: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    for name, field in model.model_fields.items():
        path = (*prefix, name)
        yield path
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from schema_paths(annotation, path)


SCHEMA_PATHS = sorted(schema_paths(RodfeedConfig))
REAL_NAMES = sorted({part for path in SCHEMA_PATHS for part in path})
FAKE_NAMES = ["", "x", "chanel", "debug", "0", "links", "min", "Can", "CAN", "a.b", " ", "é"]

key_name = st.one_of(
    st.sampled_from(REAL_NAMES),
    st.sampled_from(FAKE_NAMES),
    st.text(max_size=12),
)


# --- values of every type TOML has, with the edges that matter --------------------------

EDGE_INTS = [0, 1, -1, 15, 16, 127, 128, 0x7FF, 0x800, 2**31, -(2**31) - 1, 2**63, 10**20]
EDGE_FLOATS = [0.0, -0.0, 1e-9, 5e-324, 1e308, -1e308, 1e20, 3_600_000.0, 3_600_001.0]
EDGE_TEXT = ["", "a/b", "+", "#", "\x00", "can\x000", "\n", "é", "\U0001f600", " " * 3, "0"]

huge_ints = st.sampled_from([(10, 5000, 1), (10, 4299, -1), (2, 100_000, 1)]).map(
    # Beyond Python's 4300-digit str->int limit, and big ones below it (or in hex). Built
    # here: hypothesis cannot show such constants.
    lambda t: t[2] * t[0] ** t[1]
)
ints = st.one_of(
    st.sampled_from(EDGE_INTS), st.integers(-1000, 5000), st.integers(), st.integers(), huge_ints
)
floats = st.one_of(st.sampled_from(EDGE_FLOATS), st.floats())
texts = st.one_of(st.sampled_from(EDGE_TEXT), st.text(max_size=40))
dates = st.one_of(
    st.dates(),
    st.datetimes(),
    st.datetimes(timezones=st.just(dt.UTC)),
    st.times(),
)
scalars = st.one_of(ints, floats, texts, st.booleans(), dates)


def arrays_and_tables(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    return st.one_of(st.lists(inner, max_size=4), st.dictionaries(key_name, inner, max_size=4))


toml_values = st.recursive(scalars, arrays_and_tables, max_leaves=12)


# --- mutations of the shipped default ---------------------------------------------------


def container_paths(data: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Every table and array of `data`, by path (keys and list indices)."""
    yield prefix
    children = data.items() if isinstance(data, dict) else enumerate(data)
    for key, value in children:
        if isinstance(value, dict | list):
            yield from container_paths(value, (*prefix, key))


CONTAINERS = list(container_paths(DEFAULT))


def resolve(data: Any, path: tuple[Any, ...]) -> Any:
    """The table or array at `path`, or None when an earlier mutation replaced it."""
    for part in path:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return None
    return data if isinstance(data, dict | list) else None


def like(original: Any) -> st.SearchStrategy[Any]:
    """Values of the original's type: what gets past the type checks to the bounds."""
    if isinstance(original, bool):
        return st.booleans()
    if isinstance(original, int):
        near = st.integers(original - 20, original + 20)
        return st.one_of(near, near, near, ints)
    if isinstance(original, float):
        if not abs(original) < 1e300:  # nan, inf or huge from an earlier mutation
            return floats
        near_float = st.floats(original - 1000, original + 1000)
        return st.one_of(near_float, near_float, near_float, floats)
    if isinstance(original, str):
        return texts
    if isinstance(original, dict) and original:
        return like_table(original)
    if isinstance(original, list) and original:
        return st.lists(
            st.sampled_from(original).flatmap(like),
            min_size=max(0, len(original) - 1),
            max_size=len(original) + 1,
        )
    if original is None:
        return st.one_of(st.none(), toml_values)
    return toml_values


@st.composite
def like_table(draw: st.DrawFn, original: dict[str, Any]) -> dict[str, Any]:
    """The table with a key or two of it changed, mostly to values of their own type."""
    table = dict(original)
    for key in draw(st.lists(st.sampled_from(sorted(original)), max_size=2, unique=True)):
        table[key] = draw(st.one_of(like(original[key]), like(original[key]), toml_values))
    return table


@st.composite
def mutated_default(draw: st.DrawFn) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(json.dumps(DEFAULT))  # a deep copy of plain data
    for _ in range(draw(st.sampled_from([1, 1, 1, 2, 2, 3, 4]))):
        parent = resolve(data, draw(st.sampled_from(CONTAINERS)))
        if parent is None:
            continue
        if isinstance(parent, list):
            if not parent:
                continue
            index = draw(st.integers(0, len(parent) - 1))
            if draw(st.integers(0, 3)) == 0:
                del parent[index]
            else:
                parent[index] = draw(st.one_of(like(parent[index]), toml_values))
            continue
        if parent and draw(st.integers(0, 7)) > 0:
            key = draw(st.sampled_from(sorted(parent)))  # a key the default has
            if draw(st.integers(0, 5)) == 0:
                del parent[key]
            else:
                parent[key] = draw(st.one_of(like(parent[key]), like(parent[key]), toml_values))
        else:
            parent[draw(key_name)] = draw(toml_values)
    return data


def nested(depth: int, kind: str, closed: bool) -> str:
    if kind == "array":
        return "[" * depth + ("1" + "]" * depth if closed else "")
    return "{ a = " * depth + ("1" + " }" * depth if closed else "")


wide_documents = st.builds(
    lambda key, count, item: f"{key} = [{item * count}]\n",
    st.sampled_from(["rig.links", "working_range.exclusions", "rig.feed_point_mm", "x"]),
    st.sampled_from([2, 100, 10_001, 60_000]),
    st.sampled_from(["{}, ", "1, ", "{ name = 'a' }, "]),
)
deep_documents = st.builds(
    lambda key, depth, kind, closed: f"{key} = {nested(depth, kind, closed)}\n",
    st.sampled_from(["a", "rig_id", "can.channel", "rig.links", "sensors"]),
    st.one_of(st.integers(1, 40), st.integers(900, 1100), st.just(100_000)),
    st.sampled_from(["array", "table"]),
    st.booleans(),
)

TOML_PIECES = [
    "[", "]", "{", "}", "=", " = ", ",", '"', "'", "\n", "#", ".", "[[rig.links]]", "[can]",
    "[sensors.lift]", "rig_id", "bitrate", "0x", "1e", "nan", "inf", "true", "1979-05-27",
    "T07:32:00Z", '"""', "'''", "\\u0000", "\\", "\ufeff", "\x00", "_", "+", "-",
]  # fmt: skip
random_documents = st.one_of(
    st.text(max_size=200),
    st.lists(st.sampled_from(TOML_PIECES), max_size=40).map("".join),
    st.lists(st.one_of(st.sampled_from(TOML_PIECES), st.text(max_size=5)), max_size=40).map(
        "".join
    ),
)
mutated_documents = mutated_default().map(toml_document)
documents = st.one_of(
    mutated_documents, mutated_documents, mutated_documents, mutated_documents,
    random_documents, deep_documents, wide_documents,
)  # fmt: skip


# --- the invariants ---------------------------------------------------------------------


def shown(text: str) -> str:
    """`text` as an error message shows it: escaped where not printable, long ones cut."""
    escaped = "".join(char if char.isprintable() else ascii(char)[1:-1] for char in text)
    return escaped[:100]


def assert_error(error: ConfigError, sources: tuple[str, ...]) -> None:
    message = str(error)
    # --hypothesis-show-statistics: which refusals the generators reach.
    event("refused: " + message.split(": ", 2)[-1][:30])
    assert message, "an empty error"
    assert message.isprintable(), message  # one line, nothing a terminal would act on
    blamed = [shown(source) for source in sources if message.startswith(shown(source))]
    assert blamed, f"the error blames none of {sources}: {message!r}"
    assert ": " in message[len(blamed[0]) :], message
    assert len(message) > len(blamed[0]) + 5, message


def floats_and_strings(value: Any) -> Iterator[Any]:
    if isinstance(value, Mapping):
        for item in value.values():
            yield from floats_and_strings(item)
    elif isinstance(value, list | tuple):
        for item in value:
            yield from floats_and_strings(item)
    elif isinstance(value, float | str):
        yield value


def can_ids(config: RodfeedConfig) -> list[int]:
    can = config.can
    ids = [can.nmt_id, can.plc_request_id, can.plc_answer_id]
    for sensor in (config.sensors.lift, config.sensors.translation, config.sensors.angle):
        node = sensor.node_id
        ids += [can.tpdo1_base + node, can.heartbeat_base + node]
        ids += [EMCY_BASE + node, SDO_RESPONSE_BASE + node, SDO_REQUEST_BASE + node]
    return ids


def assert_invariants(config: RodfeedConfig) -> None:
    event("loaded")
    rig_id = config.rig_id
    assert 1 <= len(rig_id) <= 64, rig_id
    assert not set(rig_id) & set("/+#"), rig_id
    assert all(ord(char) >= 0x20 and ord(char) != 0x7F for char in rig_id), rig_id

    joints = [var for link in config.rig.links for var in (link.prismatic, link.revolute) if var]
    assert sorted(joints) == sorted(JOINT_VARIABLES), joints
    assert any(link.revolute == "angle" for link in config.rig.links)

    ids = can_ids(config)
    assert all(0 <= can_id <= 0x7FF for can_id in ids), ids
    assert len(set(ids)) == len(ids), ids
    nodes = [s.node_id for s in (config.sensors.lift, config.sensors.translation)]
    nodes.append(config.sensors.angle.node_id)
    assert len(set(nodes)) == 3, nodes

    assert config.can.receive_queue_frames <= 1_000_000
    assert config.service.max_queued_requests <= 256
    assert config.sectors.min_points_per_line <= 10_000

    for value in floats_and_strings(config.model_dump()):
        if isinstance(value, float):
            assert math.isfinite(value), config
        else:
            assert "\x00" not in value, value
            value.encode("utf-8")

    # The consumers: what a bad grid or link table would break.
    grid = SectorGrid.from_config(config.sectors, config.working_range)
    assert len(grid.height_nodes_mm) <= MAX_GRID_NODES_PER_AXIS + 1
    assert len(grid.angle_nodes_deg) <= MAX_GRID_NODES_PER_AXIS + 1
    # An overflow in the chain is a failure, not a warning (an underflow is rounding).
    with np.errstate(over="raise", invalid="raise"):
        chain = Chain.from_config(config.rig)
        working = config.working_range
        corners = np.array(
            [
                (h, t, a)
                for h in (working.height_mm.min, working.height_mm.max)
                for t in (working.translation_mm.min, working.translation_mm.max)
                for a in (working.angle_deg.min, working.angle_deg.max)
            ]
        )
        assert np.isfinite(chain.poses(*corners.T)).all()


def without_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: without_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [without_none(item) for item in value]
    return value


def assert_round_trip(config: RodfeedConfig, scratch: Path) -> None:
    """What loads can be written out as a file (`config show`) that loads as the same."""
    scratch.write_text(toml_document(without_none(config.model_dump(mode="json"))))
    assert load_config(scratch, environ={}) == config


def check_file(path: Path, raw: bytes) -> RodfeedConfig | None:
    path.write_bytes(raw)
    try:
        config = load_config(path, environ={})
    except ConfigError as exc:
        assert_error(exc, (str(path),))
        return None
    assert isinstance(config, RodfeedConfig)
    assert_invariants(config)
    assert_round_trip(config, path.with_name("written.toml"))
    return config


# --- the suites -------------------------------------------------------------------------


@pytest.fixture
def config_file(tmp_path: Path) -> Path:
    return tmp_path / "rig.toml"


@envelope(examples=600)
@given(text=documents)
def test_generated_toml_files(config_file: Path, text: str) -> None:
    check_file(config_file, text.encode("utf-8", errors="surrogatepass"))


@envelope(examples=150)
@given(
    raw=st.one_of(
        st.binary(max_size=200),
        # Valid TOML with bytes that are not UTF-8, or a byte order mark, in front.
        st.builds(
            lambda head, doc: head + doc.encode(),
            st.sampled_from([b"\xef\xbb\xbf", b"\xff\xfe", b"\xe9", b"\x00", b""]),
            mutated_default().map(toml_document),
        ),
    )
)
def test_generated_bytes(config_file: Path, raw: bytes) -> None:
    check_file(config_file, raw)


# Environment layers: names built from the schema's paths and from names that are not,
# values of the key's own type (as text or JSON, the way an operator writes them) and not.

# Every key's effective default, tables and tuples as JSON would carry them.
EFFECTIVE: dict[str, Any] = load_config(environ={}).model_dump(mode="json")


def env_name_from(path: tuple[str, ...]) -> str:
    return "RODFEED_" + "__".join(part.upper() for part in path)


def env_text(value: Any) -> str:
    """A value as an operator sets it: scalars as they read, arrays and tables as JSON."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and abs(value) > 10**4000:
        return "9" * 5000
    if isinstance(value, float | int):
        return repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, dt.date | dt.time):
        return value.isoformat()
    try:
        return json.dumps(value, default=str)
    except ValueError:  # an integer beyond the digit limit: the same, written by hand
        return "[" + "9" * 5000 + "]"


json_scalars = st.one_of(st.none(), st.booleans(), ints, floats, texts)
json_values = st.recursive(json_scalars, arrays_and_tables, max_leaves=10)
any_env_value = st.one_of(
    texts,
    scalars.map(env_text),
    st.sampled_from(["true", "false", "nan", "inf", "1e20", "1e-9", "0x191", "2024-01-01"]),
    json_values.map(env_text),
    st.builds(nested, st.sampled_from([20, 1100, 100_000]), st.just("array"), st.booleans()),
    st.sampled_from(['{"a": ' * 2000 + "1" + "}" * 2000, "[1,", "{", "[nan]", " [1]", ""]),
    st.sampled_from(["can\udcff0", "\udcff"]),  # a variable whose bytes are not UTF-8
)


@st.composite
def env_entries(draw: st.DrawFn, damaged: bool = True) -> tuple[str, str]:
    path = list(draw(st.sampled_from(SCHEMA_PATHS)))
    original = resolve_value(EFFECTIVE, path)
    typed = draw(st.integers(0, 2)) > 0
    value = env_text(draw(like(original))) if typed else draw(any_env_value)
    if damaged and draw(st.integers(0, 5)) == 0:
        # A segment lost, added or misspelt, a name of no key, or a switch that is no key.
        path = draw(
            st.one_of(
                st.just(path[:-1]),
                st.just([*path, "x"]),
                st.just([*path[:-1], path[-1] + "_"]),
                st.just([*path[:-1], ""]),
                st.lists(key_name, max_size=4),
            )
        )
        name = draw(st.sampled_from([env_name_from(tuple(path)), *sorted(ENV_NOT_KEYS)]))
    else:
        name = env_name_from(tuple(path))
    return name, value


def resolve_value(data: Any, path: list[str]) -> Any:
    for part in path:
        data = data[part] if isinstance(data, dict) else None
    return data


environments = st.lists(env_entries(), max_size=4).map(dict)


def outcome(environ: Mapping[str, str], path: Path | None = None) -> RodfeedConfig | str:
    try:
        return load_config(path, environ=environ)
    except ConfigError as exc:
        return str(exc)


@envelope(examples=600)
@given(environ=environments)
def test_generated_environments(config_file: Path, environ: dict[str, str]) -> None:
    result = outcome(environ)
    keys_only = {name: raw for name, raw in environ.items() if name not in ENV_NOT_KEYS}
    if keys_only != environ:
        # RODFEED_DEBUG and its kind change nothing (interfaces §14).
        assert outcome(keys_only) == result
    if isinstance(result, str):
        assert_error(ConfigError(result), tuple(f"environment variable {n}" for n in environ))
        return
    assert_invariants(result)
    assert_round_trip(result, config_file)


@envelope(examples=250)
@given(
    text=mutated_default().map(toml_document),
    environ=st.lists(env_entries(damaged=False), max_size=3).map(dict),
)
def test_generated_files_and_environments(
    config_file: Path, text: str, environ: dict[str, str]
) -> None:
    config_file.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        config = load_config(config_file, environ=environ)
    except ConfigError as exc:
        sources = (str(config_file), *(f"environment variable {name}" for name in environ))
        assert_error(exc, sources)
        return
    assert_invariants(config)
    assert_round_trip(config, config_file.with_name("written.toml"))


# Through the real command line, in-process.


@pytest.fixture
def no_rodfeed_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("RODFEED_"):
            monkeypatch.delenv(name)


@envelope(examples=60)
@given(text=st.one_of(mutated_default().map(toml_document), random_documents, deep_documents))
def test_methods_command_with_generated_files(
    config_file: Path, no_rodfeed_env: None, text: str
) -> None:
    config_file.write_text(text, encoding="utf-8", errors="surrogatepass")
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = cli.main(["methods", "--config", str(config_file)])
    stderr = err.getvalue()
    assert status in (0, 2), stderr
    assert "internal error" not in stderr, stderr
    assert "Traceback" not in stderr, stderr
    if status == 2:
        assert stderr.count("\n") == 1, stderr
        assert stderr.endswith("\n"), stderr
        assert stderr.startswith(f"rodfeed: {config_file}: "), stderr
    else:
        assert stderr == ""
        lines = out.getvalue().splitlines()
        assert lines
        assert all(isinstance(json.loads(line), dict) for line in lines)


def test_names_used_by_the_suites_are_the_schemas() -> None:
    # The generators draw real names from the schema: a rename must not leave them empty.
    assert ("can", "receive_queue_frames") in SCHEMA_PATHS
    assert ("sensors", "lift", "node_id") in SCHEMA_PATHS
    assert set(string.ascii_lowercase) & set("".join(REAL_NAMES))
