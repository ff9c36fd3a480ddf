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

Errors::

    ConfigError (ValueError)   unreadable file, bad TOML, unknown or invalid key
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from config.schema import RodfeedConfig

ENV_PREFIX = "RODFEED_"
ENV_DELIMITER = "__"
DEFAULT_NAME = "default.toml"


class ConfigError(ValueError):
    """The configuration cannot be used; the message names the key and its source."""


def default_text() -> str:
    return resources.files("config").joinpath(DEFAULT_NAME).read_text(encoding="utf-8")


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: invalid TOML: {exc}") from exc


def _read_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: configuration is not UTF-8 text") from exc
    return _parse_toml(text, str(path))


def _merge(
    base: dict[str, Any],
    top: Mapping[str, Any],
    origin: dict[tuple[str, ...], str],
    source: str,
    prefix: tuple[str, ...] = (),
) -> dict[str, Any]:
    merged = dict(base)
    for key, value in top.items():
        path = (*prefix, key)
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _merge(merged[key], value, origin, source, path)
        else:
            merged[key] = value
            origin[path] = source
    return merged


def _env_layer(environ: Mapping[str, str]) -> dict[str, tuple[dict[str, Any], str]]:
    """One nested dict per RODFEED_ variable, keyed by the variable's name."""
    layers: dict[str, tuple[dict[str, Any], str]] = {}
    for name, raw in sorted(environ.items()):
        if not name.startswith(ENV_PREFIX):
            continue
        parts = [p.lower() for p in name[len(ENV_PREFIX) :].split(ENV_DELIMITER)]
        if not all(parts):
            raise ConfigError(f"environment variable {name}: empty key segment")
        value: Any = raw
        # Scalars stay strings (pydantic coerces "500000" or "true" by field type,
        # and a channel named "0" stays a string); arrays and tables are JSON.
        if raw.lstrip().startswith(("[", "{")):
            try:
                value = json.loads(raw)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"environment variable {name}: invalid JSON: {exc}") from exc
        nested: dict[str, Any] = {parts[-1]: value}
        for part in reversed(parts[:-1]):
            nested = {part: nested}
        layers[name] = (nested, f"environment variable {name}")
    return layers


def _key_name(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(p) for p in loc) or "(top level)"


def _source_for(loc: tuple[int | str, ...], origin: Mapping[tuple[str, ...], str]) -> str:
    """Where the offending value came from: the layer that set it or, for a whole table
    (a check across keys), the last layer that set any key inside it."""
    keys = tuple(str(p) for p in loc)
    inside = [source for path, source in origin.items() if path[: len(keys)] == keys and path]
    if inside:
        return inside[-1]
    for n in range(len(keys), 0, -1):
        if keys[:n] in origin:
            return origin[keys[:n]]
    return origin.get((), "configuration")


def validate(data: Mapping[str, Any], origin: Mapping[tuple[str, ...], str]) -> RodfeedConfig:
    try:
        return RodfeedConfig.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(first["loc"])
        more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
        message = str(first["msg"]).removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":
            message = "unknown key"
        raise ConfigError(f"{_source_for(loc, origin)}: {_key_name(loc)}: {message}{more}") from exc


def load_config(
    path: Path | str | None = None, environ: Mapping[str, str] | None = None
) -> RodfeedConfig:
    """The validated configuration: default, overridden by `path`, then by `environ`."""
    env = os.environ if environ is None else environ
    origin: dict[tuple[str, ...], str] = {(): f"shipped {DEFAULT_NAME}"}
    data = _parse_toml(default_text(), f"shipped {DEFAULT_NAME}")
    if path is not None:
        file_path = Path(path)
        data = _merge(data, _read_file(file_path), origin, str(file_path))
    for layer, source in _env_layer(env).values():
        data = _merge(data, layer, origin, source)
    return validate(data, origin)
