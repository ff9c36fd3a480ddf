"""The effective configuration as TOML, each value followed by its origin (interfaces §11).

`render_toml` is what `rodfeed config show` prints: every key of the schema, in the
schema's order, with a comment naming the layer that set it (`default`, the file's
path, or the environment variable). Secrets (`SECRET_KEYS`) are printed as `"***"`. A
key whose value is unset (TOML has no null) is printed as a comment, so that the output
read back as a configuration file gives the same configuration, secrets aside.

tomlkit writes the TOML: it quotes strings, escapes control characters and keeps the
comments, which the standard library's reader cannot and its writer does not exist.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from enum import Enum
from pathlib import PurePath
from typing import Any

import tomlkit
from tomlkit.items import AoT, Table

from config.loader import KeyPath, LoadedConfig

# Keys whose value is never printed; `config show` may end up in a bug report.
SECRET_KEYS: frozenset[str] = frozenset({"password"})
SECRET_SHOWN = "***"


def _plain(value: Any) -> Any:
    """A value of `model_dump()` as TOML can hold it."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Enum):
        return _plain(value.value)
    if isinstance(value, PurePath):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str | dt.date | dt.time):
        return value
    return str(value)


def _is_table(value: Any) -> bool:
    return isinstance(value, Mapping)


def _is_array_of_tables(value: Any) -> bool:
    return isinstance(value, list) and bool(value) and all(_is_table(v) for v in value)


def _fill(
    table: Table | tomlkit.TOMLDocument,
    data: Mapping[str, Any],
    path: KeyPath,
    loaded: LoadedConfig,
) -> None:
    # Values first, then sub-tables: a key after a [table] header would belong to it.
    scalars = [(k, v) for k, v in data.items() if not _is_table(v) and not _is_array_of_tables(v)]
    tables = [(k, v) for k, v in data.items() if _is_table(v) or _is_array_of_tables(v)]
    for key, value in scalars:
        origin = loaded.origin_of((*path, key))
        if value is None:
            table.add(tomlkit.comment(f"{key}: not set  ({origin})"))
            continue
        item = tomlkit.item(SECRET_SHOWN if key in SECRET_KEYS and value else value)
        item.comment(origin)
        table.add(key, item)
    for key, value in tables:
        if _is_table(value):
            sub = tomlkit.table()
            _fill(sub, value, (*path, key), loaded)
            table.add(key, sub)
            continue
        # An array of tables is set whole by one layer: its origin heads it.
        array = AoT([])
        for element in value:
            sub = tomlkit.table()
            _fill(sub, element, (*path, key), loaded)
            array.append(sub)
        table.add(tomlkit.comment(f"{key}: {loaded.origin_of((*path, key))}"))
        table.add(key, array)


def render_toml(loaded: LoadedConfig) -> str:
    """The effective configuration as TOML with origins; secrets hidden."""
    document = tomlkit.document()
    document.add(tomlkit.comment("rodfeed: the effective configuration; layers merged:"))
    for source in loaded.sources:
        document.add(tomlkit.comment(f"  {source}"))
    document.add(tomlkit.nl())
    _fill(document, _plain(loaded.config.model_dump()), (), loaded)
    return tomlkit.dumps(document)
