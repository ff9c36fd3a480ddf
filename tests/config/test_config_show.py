"""`rodfeed config show` and `rodfeed --version` (interfaces §11).

The output is TOML that names, after each value, the layer that set it; read back as a
configuration file it gives the configuration it shows (the password aside, which is
never printed).
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from config import RodfeedConfig
from config.loader import ORIGIN_DEFAULT, default_text, load_layers
from config.schema import Interval, SensorConfig
from config.show import SECRET_SHOWN, render_toml
from gateway import __version__
from tests.support.cli import rodfeed


def leaf_keys(model: type[BaseModel], prefix: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    """Every key of the schema down to a value (arrays of tables counted as one key)."""
    for name, info in model.model_fields.items():
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from leaf_keys(annotation, (*prefix, name))
        else:
            yield (*prefix, name)


def lookup(data: dict[str, Any], keys: tuple[str, ...]) -> Any:
    for key in keys:
        data = data[key]
    return data


def comment_after(text: str, section: str, key: str) -> str:
    """The origin comment of `key = …` in `[section]` of the rendered text."""
    current = ""
    for line in text.splitlines():
        if line.startswith("[") and not line.startswith("[["):
            current = line.strip("[]")
        elif current == section and line.startswith(f"{key} = "):
            return line.rsplit(" # ", 1)[1]
    raise AssertionError(f"{section}.{key} not shown")


def test_every_key_of_the_schema_is_shown() -> None:
    text = render_toml(load_layers(environ={}))
    shown = tomllib.loads(text)
    for keys in leaf_keys(RodfeedConfig):
        *path, last = keys
        try:
            table = lookup(shown, tuple(path))
        except KeyError:
            raise AssertionError(f"{'.'.join(keys)}: its table is not shown") from None
        if last not in table:
            # A key without a value is shown as a comment (TOML has no null).
            assert f"# {last}: not set" in text, f"{'.'.join(keys)} not shown"


def test_origins_name_default_file_and_variable(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text('[can]\nchannel = "can0"\n[robot]\nhost = "10.0.0.5"\n')
    layers = load_layers(path, {"RODFEED_ROBOT__HOST": "10.0.0.9"})
    text = render_toml(layers)
    assert comment_after(text, "can", "channel") == str(path)
    assert comment_after(text, "can", "bitrate") == ORIGIN_DEFAULT
    # The variable came last: it wins, and is named.
    assert comment_after(text, "robot", "host") == "environment variable RODFEED_ROBOT__HOST"
    assert 'host = "10.0.0.9"' in text
    assert text.index(str(path)) < text.index("RODFEED_ROBOT__HOST")  # the layers, in order


def test_an_array_of_tables_is_set_whole(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(
        "[[working_range.exclusions]]\nname = 'clamp'\n"
        "height_mm = {min = 10.0, max = 20.0}\ntranslation_mm = {min = 0.0, max = 5.0}\n"
        "angle_deg = {min = -1.0, max = 1.0}\n"
    )
    text = render_toml(load_layers(path, {}))
    assert f"# exclusions: {path}" in text
    assert f'name = "clamp" # {path}' in text
    assert tomllib.loads(text)["working_range"]["exclusions"][0]["height_mm"]["max"] == 20.0


# A marker that nothing else in the output holds, then anything.
secret = st.text(max_size=40).map(lambda s: "Qx7#" + s).filter(lambda s: "\x00" not in s)


@settings(max_examples=100, deadline=None)
@given(password=secret)
def test_the_password_is_never_printed(password: str) -> None:
    text = render_toml(load_layers(environ={"RODFEED_MQTT__PASSWORD": password}))
    assert tomllib.loads(text)["mqtt"]["password"] == SECRET_SHOWN
    assert "Qx7#" not in text


OVERRIDES = st.fixed_dictionaries(
    {},
    optional={
        # A value that starts with [ or { is JSON by the loader's rule (config/loader.py).
        "RODFEED_CAN__CHANNEL": st.text(
            st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=20
        ).filter(lambda s: "\x00" not in s and not s.lstrip().startswith(("[", "{"))),
        "RODFEED_CAN__BITRATE": st.sampled_from(["125000", "250000", "500000", "1000000"]),
        "RODFEED_ROBOT__HOST": st.from_regex(r"[a-z][a-z0-9.-]{0,30}", fullmatch=True),
        "RODFEED_SENSORS__LIFT__SERIAL_NUMBER": st.integers(1, 2**32 - 1).map(str),
        "RODFEED_SENSORS__ANGLE__COEFFICIENT": st.floats(1e-4, 1.0).map(repr),
        "RODFEED_MAINTENANCE__LAST_REASSEMBLY": st.dates().map(str),
        "RODFEED_METRICS__ENABLED": st.sampled_from(["true", "false"]),
    },
)


@settings(max_examples=150, deadline=None)
@given(environ=OVERRIDES)
def test_what_is_shown_loads_back_as_the_same_configuration(
    tmp_path_factory: pytest.TempPathFactory, environ: dict[str, str]
) -> None:
    layers = load_layers(environ=environ)
    shown = tmp_path_factory.mktemp("show") / "shown.toml"
    shown.write_text(render_toml(layers), encoding="utf-8")
    again = load_layers(shown, {}).config
    assert again == layers.config


def test_the_cli_shows_it_and_refuses_a_bad_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text('[mqtt]\npassword = "hunter22"\n')
    result = rodfeed("config", "show", "--config", path)
    assert "hunter22" not in result.stdout
    assert f'password = "{SECRET_SHOWN}" # {path}' in result.stdout
    path.write_text("[can]\nbitrate = 'fast'\n")
    bad = rodfeed("config", "show", "--config", path, check=False)
    assert bad.returncode == 2
    assert bad.stdout == ""
    assert "can.bitrate" in bad.stderr


def test_version_is_the_package_version() -> None:
    from importlib.metadata import version  # noqa: PLC0415

    result = rodfeed("--version")
    assert result.stdout.strip() == f"rodfeed {__version__}"
    # The installed metadata reads the same place (pyproject's dynamic version).
    assert version("rodfeed") == __version__


# --- the shipped default documents every key (interfaces §11) ----------------------------


def documented_keys(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, str]]:
    """(section, key) for every key of the schema, into arrays of tables too."""
    for name, info in model.model_fields.items():
        annotation = info.annotation
        inner = [a for a in get_args(annotation) if isinstance(a, type)]
        if annotation is Interval:  # written inline: `height_mm = { min = …, max = … }`
            yield prefix, name
            continue
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            yield from documented_keys(annotation, f"{prefix}.{name}".lstrip("."))
            continue
        element = next((a for a in inner if issubclass(a, BaseModel)), None)
        if element is not None and element is not Interval:
            yield prefix, name
            yield from documented_keys(element, f"{prefix}.{name}".lstrip("."))
            continue
        yield prefix, name


def sections(text: str) -> dict[str, str]:
    """Each [section] or [[section]] of a TOML text (also one commented out) with the
    lines under it."""
    out: dict[str, str] = {"": ""}
    current = ""
    for line in text.splitlines():
        # A header commented out starts a section too: the example of an array of tables.
        header = re.fullmatch(r"(?:#\s*)?\[\[?([^\]]+)\]\]?(\s*#.*)?", line.strip())
        if header is not None:
            current = header.group(1)
            out.setdefault(current, "")
            continue
        out[current] += line + "\n"
    return out


def test_the_shipped_default_names_every_key() -> None:
    text = default_text()
    blocks = sections(text)
    missing = []
    for section, key in documented_keys(RodfeedConfig):
        block = blocks.get(section, "")
        # A key is set (`key = …`), shown commented out (`# key = …`), or named in a
        # comment of its section ("last_calibrated, …: as for the lift"); an array of
        # tables is its own [[section]].
        named = re.search(rf"^(#\s*)?{key}\s*=|^#.*\b{key}\b", block, re.MULTILINE)
        if named is None and f"{section}.{key}".lstrip(".") not in blocks:
            missing.append(f"{section}.{key}".lstrip("."))
    assert missing == []


def test_the_shipped_default_agrees_with_the_schema_defaults() -> None:
    shipped = load_layers(environ={}).config
    for name, info in RodfeedConfig.model_fields.items():
        if not info.is_required():
            # The schema's default of a whole section is what the file says it is.
            assert getattr(shipped, name) == info.get_default(call_default_factory=True), name
    for sensor in ("lift", "translation", "angle"):
        values = getattr(shipped.sensors, sensor)
        for field_name, info in SensorConfig.model_fields.items():
            if not info.is_required():
                assert getattr(values, field_name) == info.get_default(), (sensor, field_name)
