"""Loading the configuration: shipped default, then a user TOML file, then the environment.

Each layer may set only some keys; later layers win key by key (tables merge,
arrays are replaced whole). The merged data is validated once by
`config.schema.RodfeedConfig`, and every problem is reported as a
`ConfigError` that names the key and where it came from (the file, or the
environment variable).

The environment layer is written here rather than taken from
pydantic-settings: its sources drop unknown `RODFEED_*` variables silently
and cannot say which source a bad value came from, and an operator's typo in
a variable name must be an error, as a typo in the file is.

`RODFEED_*` variables that are not configuration keys (`ENV_NOT_KEYS`), skipped here::

    RODFEED_DEBUG          the CLI's traceback switch (interfaces §14)
    RODFEED_UML_TIMEOUT_S  how long the test runner lets user-mode Linux run the vcan tests

The configuration is an entry point that nothing can break (interfaces §14):
whatever the file or the environment holds, `load_config` returns a
`RodfeedConfig` or raises `ConfigError`, whose message is one line. Before any
layer reaches the recursive merge and the validator, its size is bounded: a file
is read up to `MAX_FILE_BYTES`, and a layer nested deeper than `MAX_NESTING`
levels of tables and arrays, or holding more than `MAX_VALUES` values, is
refused (pydantic reports every error of a large document, and listing a
million of them takes seconds and gigabytes).

Errors::

    ConfigError (ValueError)   unreadable file, bad TOML, unknown or invalid key
"""

from __future__ import annotations

import contextlib
import json
import os
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pydantic import ValidationError

from config.base import KeysError
from config.schema import RodfeedConfig

ENV_PREFIX = "RODFEED_"
ENV_DELIMITER = "__"
ENV_NOT_KEYS: frozenset[str] = frozenset({"RODFEED_DEBUG", "RODFEED_UML_TIMEOUT_S"})
DEFAULT_NAME = "default.toml"
# The origin of a value no layer after the shipped default set (interfaces §11).
ORIGIN_DEFAULT = "default"
# A configuration is a few kilobytes; the bound keeps `--config /dev/zero` from filling memory.
MAX_FILE_BYTES = 256 << 10
# The schema's deepest value (working_range.exclusions[i].height_mm.min) is 5 levels down.
MAX_NESTING = 16
# The shipped default holds about 120 values (keys, table and array items).
MAX_VALUES = 10_000
# Key names in messages are cut here, so that a megabyte of key stays a readable line.
_MAX_SHOWN = 120

KeyPath = tuple[str, ...]


class ConfigError(ValueError):
    """The configuration cannot be used; the message names the key and its source.

    The message is one line whatever the input: the CLI prints it as the one line on
    stderr, and a quoted TOML key or a variable name may hold a newline or a byte that
    is not text. Such characters are shown escaped.
    """

    def __init__(self, message: str) -> None:
        super().__init__(
            "".join(char if char.isprintable() else ascii(char)[1:-1] for char in message)
        )


def _shown(text: str) -> str:
    return text if len(text) <= _MAX_SHOWN else f"{text[:_MAX_SHOWN]}..."


def _is_text(text: str) -> bool:
    # os.environ decodes bytes that are not UTF-8 into lone surrogates.
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def default_text() -> str:
    return resources.files("config").joinpath(DEFAULT_NAME).read_text(encoding="utf-8")


def _shape_error(data: Any) -> str | None:
    """What makes `data` too large to validate (MAX_NESTING, MAX_VALUES), if anything.

    Iterative, so that it never recurses itself."""
    stack: list[tuple[tuple[str, ...], Any]] = [((), data)]
    values = 0
    while stack:
        path, value = stack.pop()
        values += 1
        if values > MAX_VALUES:
            return f"more than {MAX_VALUES} values"
        if isinstance(value, Mapping):
            children: list[tuple[str, Any]] = [(str(k), v) for k, v in value.items()]
        elif isinstance(value, list):
            children = [(str(i), v) for i, v in enumerate(value)]
        else:
            continue
        if len(path) >= MAX_NESTING:
            return (
                f"{_key_name(path)}: nested deeper than {MAX_NESTING} levels of tables and arrays"
            )
        stack.extend(((*path, key), child) for key, child in children)
    return None


def _nested_too_deep(source: str) -> ConfigError:
    return ConfigError(f"{source}: nested deeper than {MAX_NESTING} levels of tables and arrays")


@contextlib.contextmanager
def _parse_errors(source: str, language: str) -> Iterator[None]:
    """What the TOML and JSON parsers raise, as one ConfigError naming the source."""
    try:
        yield
    except RecursionError:
        # Both parse nested arrays and tables recursively.
        raise _nested_too_deep(source) from None
    except ValueError as exc:
        # TOMLDecodeError and JSONDecodeError are ValueErrors, and so is a decimal integer
        # beyond Python's str->int digit limit, whose hint (after ';') about
        # sys.set_int_max_str_digits is not for an operator.
        raise ConfigError(f"{source}: invalid {language}: {str(exc).split(';')[0]}") from exc


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    with _parse_errors(source, "TOML"):
        data = tomllib.loads(text)
    problem = _shape_error(data)
    if problem is not None:
        raise ConfigError(f"{source}: {problem}")
    return data


def _read_file(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as stream:
            raw = stream.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration: {exc.strerror or exc}") from exc
    except ValueError as exc:
        # The one ValueError of open(): a NUL in the path.
        raise ConfigError(f"{path}: cannot read configuration: the path contains NUL") from exc
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES >> 10} KiB, not a configuration")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}: not UTF-8 text (line {line})") from exc
    # Editors on Windows write a byte order mark; TOML has no use for it.
    return _parse_toml(text.removeprefix("\ufeff"), str(path))


def _merge(
    base: dict[str, Any],
    top: Mapping[str, Any],
    origin: dict[KeyPath, str],
    source: str,
    prefix: KeyPath = (),
) -> dict[str, Any]:
    """`top` over `base`; `origin` records which source set each key, most recent last."""
    merged = dict(base)
    for key, value in top.items():
        path = (*prefix, key)
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(merged[key], value, origin, source, path)
        else:
            merged[key] = value
            # Re-inserted, so that the order of `origin` is the order of the layers.
            origin.pop(path, None)
            origin[path] = source
    return merged


def _env_value(raw: str, source: str) -> Any:
    # Scalars stay strings (pydantic coerces "500000" or "true" by field type, and a
    # channel named "0" stays a string); arrays and tables are JSON.
    if not raw.lstrip().startswith(("[", "{")):
        return raw
    with _parse_errors(source, "JSON"):
        value = json.loads(raw)
    return value


def _env_layer(environ: Mapping[str, str]) -> dict[str, tuple[dict[str, Any], str]]:
    """One nested dict per RODFEED_ variable, keyed by the variable's name."""
    layers: dict[str, tuple[dict[str, Any], str]] = {}
    for name, raw in sorted(environ.items()):
        if not name.startswith(ENV_PREFIX) or name in ENV_NOT_KEYS:
            continue
        source = f"environment variable {_shown(name)}"
        if not _is_text(name):
            raise ConfigError(f"{source}: the name is not UTF-8 text")
        if not _is_text(raw):
            raise ConfigError(f"{source}: the value is not UTF-8 text")
        parts = [p.lower() for p in name[len(ENV_PREFIX) :].split(ENV_DELIMITER)]
        if not all(parts):
            raise ConfigError(f"{source}: empty key segment")
        if len(parts) > MAX_NESTING:
            raise ConfigError(f"{source}: more than {MAX_NESTING} key segments")
        nested: dict[str, Any] = {parts[-1]: _env_value(raw, source)}
        for part in reversed(parts[:-1]):
            nested = {part: nested}
        # The variable's segments count towards the depth of the JSON it sets, and its
        # own key paths mean nothing to the operator: the variable is named instead.
        problem = _shape_error(nested)
        if problem is not None:
            raise ConfigError(f"{source}: {problem.rsplit(': ', 1)[-1]}")
        layers[name] = (nested, source)
    return layers


def _key_name(loc: tuple[int | str, ...]) -> str:
    if not loc:
        return "(top level)"
    # A quoted TOML key may be empty.
    return _shown(".".join(str(p) or '""' for p in loc))


def _latest(keys: KeyPath, origin: Mapping[KeyPath, str]) -> tuple[int, str]:
    """The most recent layer that set `keys`, a key inside it or a table around it, as
    (its place in `origin`, its source); the shipped default when no layer did."""
    found = (-1, origin.get((), "configuration"))
    for place, (path, source) in enumerate(origin.items()):
        if path and (path[: len(keys)] == keys or keys[: len(path)] == path):
            found = (place, source)
    return found


def validate(data: Mapping[str, Any], origin: Mapping[KeyPath, str]) -> RodfeedConfig:
    try:
        return RodfeedConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(str(p) for p in first["loc"])
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        message = str(first["msg"]).removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":
            message = "unknown key"
        error = first.get("ctx", {}).get("error")
        source = _latest(loc, origin)[1]
        if isinstance(error, KeysError):
            # A check across keys: name the one set last, most likely the one just changed.
            place = -2
            for key in (tuple(name.split(".")) for name in error.keys):
                key_place, key_source = _latest(key, origin)
                if key_place > place:
                    place, source, loc = key_place, key_source, key
        raise ConfigError(f"{source}: {_key_name(loc)}: {message}{more}") from exc


@dataclass(frozen=True)
class LoadedConfig:
    """The validated configuration and where each of its values came from."""

    config: RodfeedConfig
    # The layers that were merged, in order: the shipped default, the file, variables.
    sources: tuple[str, ...]
    _origin: Mapping[KeyPath, str]

    def origin_of(self, keys: KeyPath) -> str:
        """`default`, the file's path, or `environment variable RODFEED_…`: the last
        layer that set `keys`, a key inside it, or the table or array around it."""
        place, source = _latest(keys, self._origin)
        return ORIGIN_DEFAULT if place < 0 else source


def load_layers(
    path: Path | str | None = None, environ: Mapping[str, str] | None = None
) -> LoadedConfig:
    """The validated configuration: default, overridden by `path`, then by `environ`."""
    env = os.environ if environ is None else environ
    shipped = f"shipped {DEFAULT_NAME}"
    origin: dict[KeyPath, str] = {(): shipped}
    sources = [shipped]
    data = _parse_toml(default_text(), shipped)
    if path is not None:
        file_path = Path(path)
        data = _merge(data, _read_file(file_path), origin, str(file_path))
        sources.append(str(file_path))
    for layer, source in _env_layer(env).values():
        data = _merge(data, layer, origin, source)
        sources.append(source)
    return LoadedConfig(validate(data, origin), tuple(sources), MappingProxyType(origin))


def load_config(
    path: Path | str | None = None, environ: Mapping[str, str] | None = None
) -> RodfeedConfig:
    """The validated configuration: default, overridden by `path`, then by `environ`."""
    return load_layers(path, environ).config
