"""`drivers.can.logs.read_log`: a CAN log file in, `Frame`s out; a log that cannot be read
whole is `CanLogError` (a `CanError`), naming the file and the frame, with what
python-can raised chained. `rodfeed replay` makes it bad input (tests/gateway/cli/test_cli.py)."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from drivers.can import CanError, CanLogError
from drivers.can.logs import read_log
from tests.support.paths import CAN_LOGS

FIXTURES = CAN_LOGS


def test_a_candump_log_gives_its_frames_in_order() -> None:
    frames = list(read_log(FIXTURES / "feed_ok.log"))
    messages = list(can.LogReader(str(FIXTURES / "feed_ok.log")))
    assert [(f.arbitration_id, f.data, f.timestamp_s) for f in frames] == [
        (m.arbitration_id, bytes(m.data), m.timestamp) for m in messages
    ]


def test_what_python_can_raises_leaves_as_a_can_log_error_chained(tmp_path: Path) -> None:
    log = tmp_path / "garbage.blf"
    log.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(CanLogError, match=r"garbage\.blf: not a readable CAN log") as raised:
        list(read_log(log))
    assert isinstance(raised.value, CanError)
    assert raised.value.__cause__ is not None


def test_no_log_format_and_no_file_are_refused_before_python_can_reads(tmp_path: Path) -> None:
    with pytest.raises(CanLogError, match="not a CAN log python-can reads") as raised:
        list(read_log(tmp_path / "notes.txt"))
    assert raised.value.__cause__ is None
    with pytest.raises(CanLogError, match="no such log file"):
        list(read_log(tmp_path / "gone.log"))


def test_a_line_that_is_no_frame_is_refused_naming_the_frame(tmp_path: Path) -> None:
    log = tmp_path / "nan.log"
    log.write_text("(1.000000) vcan0 123#00\n(nan) vcan0 123#00\n")
    frames = read_log(log)
    assert next(frames).arbitration_id == 0x123
    with pytest.raises(CanLogError, match=r"nan\.log: frame 2: timestamp nan is not finite"):
        next(frames)


def test_a_line_the_reader_skips_with_a_warning_is_a_damaged_log(tmp_path: Path) -> None:
    whole = tmp_path / "whole.trc"
    with can.Logger(str(whole)) as logger:
        for message in can.LogReader(str(FIXTURES / "feed_ok.log")):
            logger.on_message_received(message)
    cut = tmp_path / "cut.trc"
    content = whole.read_bytes()
    cut.write_bytes(content[: len(content) // 2])
    with pytest.raises(CanLogError, match=r"cut\.trc: damaged CAN log after \d+ frames"):
        list(read_log(cut))
