"""The daemon's log lines (interfaces §11): journald gets no timestamp of ours, but the
priority; elsewhere every line is stamped; `--log-level` decides what is written.

The journal is recognised as systemd tells a service: `JOURNAL_STREAM` holds the device
and inode of the stream it connected to stderr. Here a real file plays the journal's
socket, its device and inode in the variable.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

import pytest
from hypothesis import given
from hypothesis import strategies as st

from config.loader import load_layers
from gateway.telemetry.logs import setup_logging, startup_lines, writes_to_journal

STAMP = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} ")


@pytest.fixture(autouse=True)
def restore_root_logger() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    for handler in root.handlers:
        if handler not in handlers:
            handler.close()
    root.handlers[:] = handlers
    root.setLevel(level)


def journal_of(stream: TextIO) -> dict[str, str]:
    status = os.fstat(stream.fileno())
    return {"JOURNAL_STREAM": f"{status.st_dev}:{status.st_ino}"}


def logged(
    path: Path, level: str, environ: dict[str, str] | None = None, log_dir: str = ""
) -> list[str]:
    """The lines written to `path` as stderr; `environ` None: `path` is the journal."""
    with path.open("w", encoding="utf-8") as stream:
        env = journal_of(stream) if environ is None else environ
        setup_logging(level, log_dir, stream=stream, environ=env)
        log = logging.getLogger("rodfeed.gateway")
        log.debug("a debug line")
        log.info("an info line")
        log.warning("a warning line")
        log.error("an error line")
        for handler in logging.getLogger().handlers:
            handler.flush()
    return path.read_text(encoding="utf-8").splitlines()


def test_under_the_journal_no_timestamp_but_the_priority(tmp_path: Path) -> None:
    lines = logged(tmp_path / "journal", "info")
    assert lines == [
        "<6>INFO rodfeed.gateway: an info line",
        "<4>WARNING rodfeed.gateway: a warning line",
        "<3>ERROR rodfeed.gateway: an error line",
    ]


def test_elsewhere_every_line_is_stamped(tmp_path: Path) -> None:
    lines = logged(tmp_path / "stderr", "info", {})
    assert len(lines) == 3
    assert all(STAMP.match(line) for line in lines), lines


def test_a_journal_stream_of_another_file_is_not_ours(tmp_path: Path) -> None:
    # The unit redirected stderr elsewhere: systemd's variable names another stream.
    other = tmp_path / "other"
    with other.open("w") as stream:
        environ = journal_of(stream)
    lines = logged(tmp_path / "stderr", "info", environ)
    assert all(STAMP.match(line) for line in lines), lines


@given(st.text(max_size=40))
def test_any_journal_stream_value_is_safe(value: str) -> None:
    with open(os.devnull, "w") as stream:
        mine = journal_of(stream)["JOURNAL_STREAM"]
        assert writes_to_journal(stream, {"JOURNAL_STREAM": value}) is (value == mine)


@pytest.mark.parametrize(
    ("level", "first"),
    [("debug", "a debug line"), ("warning", "a warning line"), ("error", "an error line")],
)
def test_the_level_decides_what_is_written(tmp_path: Path, level: str, first: str) -> None:
    lines = logged(tmp_path / "stderr", level, {})
    assert lines[0].endswith(first)
    assert len(lines) == {"debug": 4, "warning": 2, "error": 1}[level]


def test_the_log_file_keeps_its_timestamps_under_the_journal(tmp_path: Path) -> None:
    logged(tmp_path / "journal", "info", None, str(tmp_path / "logs"))
    lines = (tmp_path / "logs" / "rodfeed.log").read_text().splitlines()
    assert len(lines) == 3
    assert all(STAMP.match(line) for line in lines), lines


def test_startup_lines_name_each_part(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(
        '[can]\ninterface = "socketcan"\nchannel = "can0"\n'
        '[mqtt]\nenabled = true\nhost = "broker.mine"\nport = 8883\ntls = true\n'
        'username = "rig-01"\npassword = "secret!"\n'
    )
    lines = startup_lines(load_layers(path, {"RODFEED_ROBOT__HOST": "10.1.2.3"}))
    text = "\n".join(lines)
    assert f"configuration: shipped default.toml, {path}, environment variable " in text
    assert "CAN: interface socketcan, channel can0, 500000 bit/s" in lines
    assert "robot: 10.1.2.3, status port 8008, Modbus TCP port 502 (unit 1)" in lines
    assert "MQTT broker broker.mine:8883 (TLS, user rig-01)" in lines
    assert "state directory: /var/lib/rodfeed" in lines
    assert "secret!" not in text
    assert "MQTT off" in "\n".join(startup_lines(load_layers(environ={})))
