"""CAN log files, read with python-can's readers: a file in, `Frame`s out.

`read_log(path)` reads what `can.LogReader` reads (`LOG_SUFFIXES`: candump `-L` `.log`,
`.asc`, `.blf`, `.csv`, SQLite `.db`, `.mf4` with asammdf installed, `.trc`; each also
gzipped) and hands out each message as the port would (`bus.frame_from_message`). A log
it cannot read whole is `CanLogError`, naming the file and, once reading began, the
frame:

* what python-can's readers raise on a damaged or foreign file is translated here
  (`raise … from`), and only that: an error of ours stays what it is;
* what they only log as a warning (a line skipped, a length guessed) is an error too;
* a message that is no CAN frame (an identifier beyond 29 bits, more than 64 data
  bytes, a timestamp that is no finite number) is refused before it becomes a `Frame`;
* a SQLite log whose data column would make python-can allocate without bound is
  refused before python-can reads it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import sqlite3
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import can
from can.io.blf import BLFParseError

from drivers.can import CanLogError
from drivers.can.bus import frame_from_message
from drivers.can.frames import Frame

LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")

# What python-can's readers raise on a damaged or foreign file, by format: text that is
# not UTF-8 or not numbers (ValueError), short lines (IndexError, KeyError), a truncated
# gzip stream (EOFError, zlib.error, OSError), BLF structures (struct.error,
# BLFParseError, zlib.error), SQLite (sqlite3.Error), a row that is no message
# (TypeError from can.Message), a TRC version it cannot read (NotImplementedError).
_LOG_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    IndexError,
    KeyError,
    TypeError,
    EOFError,
    OSError,
    NotImplementedError,
    struct.error,
    zlib.error,
    sqlite3.Error,
    BLFParseError,
    can.CanError,
)
MAX_ARBITRATION_ID = 0x1FFFFFFF
MAX_DATA_BYTES = 64  # CAN FD


def read_log(path: Path) -> Iterator[Frame]:
    """Frames of a log file; a damaged log is `CanLogError` naming the file (and the frame)."""
    name = path.name.lower().removesuffix(".gz")
    if not name.endswith(LOG_SUFFIXES):
        raise CanLogError(f"{path}: not a CAN log python-can reads ({', '.join(LOG_SUFFIXES)})")
    if not path.is_file():
        raise CanLogError(f"{path}: no such log file")
    if name.endswith(".mf4") and not mf4_readable():
        raise CanLogError(f"{path}: reading .mf4 logs needs the asammdf package (python-can[mf4])")
    if name.endswith(".db"):
        _check_sqlite_log(path)
    count = 0
    with _reader_warnings() as warned:
        try:
            reader = can.LogReader(str(path))
        except _LOG_ERRORS as exc:
            raise CanLogError(f"{path}: not a readable CAN log: {_why(exc)}") from exc
        with reader:
            messages = iter(reader)
            while True:
                # Only python-can's reading is translated: an error of ours stays one.
                try:
                    message = next(messages, None)
                except _LOG_ERRORS as exc:
                    raise CanLogError(
                        f"{path}: unreadable CAN log after {count} frames: {_why(exc)}"
                    ) from exc
                if warned:
                    raise CanLogError(f"{path}: damaged CAN log after {count} frames: {warned[0]}")
                if message is None:
                    return
                count += 1
                yield _frame(message, path, count)


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def _reader_warnings() -> Iterator[list[str]]:
    """What python-can's readers log while reading. They skip a line they cannot parse
    (TRC) or guess a length that does not match (ASC) with a warning; for a reader of
    the log that log is damaged, an error like any other, not a warning on stderr."""
    logger = logging.getLogger("can.io")
    handler = _Collect()
    propagate = logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    try:
        yield handler.messages
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate


def _check_sqlite_log(path: Path) -> None:
    """python-can's SqliteReader makes a frame's data with `bytearray(value)` of the
    seventh column: an integer there allocates that many bytes (a 10 kB file can ask
    for exabytes). Refuse such a log before python-can reads it."""
    try:
        with contextlib.closing(
            sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        ) as db:
            columns = [row[1] for row in db.execute("PRAGMA table_info(messages)")]
            if len(columns) < 7:
                return  # python-can reports the missing table or columns
            data = '"' + columns[6].replace('"', '""') + '"'
            row = db.execute(
                f"SELECT rowid, typeof({data}) FROM messages "
                f"WHERE typeof({data}) NOT IN ('blob', 'null') LIMIT 1"
            ).fetchone()
    except sqlite3.Error as exc:
        raise CanLogError(f"{path}: not a readable CAN log: {_why(exc)}") from exc
    if row is not None:
        raise CanLogError(
            f"{path}: row {row[0]}: the data column holds {row[1]}, not the frame's bytes"
        )


def mf4_readable() -> bool:
    """python-can reads .mf4 only with asammdf installed."""
    from can.io import mf4  # noqa: PLC0415

    return getattr(mf4, "asammdf", None) is not None


def _why(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


def _frame(message: can.Message, path: Path, index: int) -> Frame:
    """A message as the decoding path takes it. The readers check nothing (a SQLite row
    can hold any type, a candump timestamp can read `nan`): what is no CAN frame is
    `CanLogError`, naming the file and the frame."""
    timestamp, can_id = message.timestamp, message.arbitration_id
    # One test that passes for every good frame; the reason is worked out for a bad one.
    if (
        type(timestamp) is float
        and math.isfinite(timestamp)
        and type(can_id) is int
        and 0 <= can_id <= MAX_ARBITRATION_ID
        and len(message.data) <= MAX_DATA_BYTES
    ):
        return frame_from_message(message)
    where = f"{path}: frame {index}"
    if isinstance(timestamp, bool) or not isinstance(timestamp, int | float):
        raise CanLogError(f"{where}: timestamp {timestamp!r} is not a number")
    if not math.isfinite(timestamp):
        raise CanLogError(f"{where}: timestamp {timestamp!r} is not finite")
    if isinstance(can_id, bool) or not isinstance(can_id, int):
        raise CanLogError(f"{where}: identifier {can_id!r} is not a whole number")
    if not 0 <= can_id <= MAX_ARBITRATION_ID:
        raise CanLogError(f"{where}: identifier {can_id:#x} is not a CAN identifier")
    if len(message.data) > MAX_DATA_BYTES:
        raise CanLogError(
            f"{where}: {len(message.data)} data bytes, a CAN frame has at most {MAX_DATA_BYTES}"
        )
    return frame_from_message(message)  # an int timestamp, say: a frame all the same
