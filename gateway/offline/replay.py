"""`rodfeed replay LOG [--model MODEL.json]`: a recorded CAN log through the live path.

Frames are read with python-can's `LogReader` (candump `-L` `.log`, `.asc`,
`.blf`, …) and run through the live gateway's own `drivers.can.reducer.CanReducer`
(classification, encoder tracker, request tracker, bus state) with each frame's
timestamp as the clock; every feed or unload request it serves is judged by the live
gateway's `gateway.service.feed.FeedPlanner`. One JSON line per request:

    {"time": …, "command": "feed", "sequence": 7, "rod": 3, "retransmission": false,
     "sensors": {"height_mm": …, "translation_mm": …, "angle_deg": …,
                 "counts": {"lift": …, "translation": …, "angle": …}},
     "outcome": "target", "method": "paper", "theoretical": {x…c}, "target": {x…c}}

or `"outcome": "refused", "reason": 129, "message": "…"`. A retransmission is
answered with the first request's outcome, never judged again. Abort requests
are not feed/unload requests and print no line (interfaces §2).
"""

from __future__ import annotations

import contextlib
import logging
import math
import sqlite3
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can.io.blf import BLFParseError

from config.schema import RodfeedConfig
from drivers.can.bus import frame_from_message
from drivers.can.frames import Frame
from drivers.can.plc_frames import PlcCommand, PlcRequest
from drivers.can.reducer import CanReducer, Repeat, Serve
from gateway.service.feed import Decision, FeedPlanner
from gateway.shared.inputs import BadInputError
from gateway.shared.models import Predictor
from gateway.shared.models import load_predictor as load_predictor_from_file
from gateway.shared.poses import pose_json

LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")


@dataclass
class ReplayStats:
    """What a replay read: frames, the malformed ones skipped (and the first reasons,
    `drivers.can.reducer.MALFORMED_REASONS_KEPT` of them), requests answered."""

    frames: int = 0
    malformed: int = 0
    requests: int = 0
    retransmissions: int = 0
    malformed_reasons: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "malformed": self.malformed,
            "malformed_reasons": self.malformed_reasons,
            "requests": self.requests,
            "retransmissions": self.retransmissions,
        }

    def line(self) -> str:
        first = f" (first: {self.malformed_reasons[0]})" if self.malformed_reasons else ""
        return (
            f"{self.frames} frames, {self.malformed} malformed and skipped{first}, "
            f"{self.requests} requests ({self.retransmissions} retransmissions)"
        )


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
    """Frames of a log file; a damaged log is bad input naming the file (and the frame)."""
    name = path.name.lower().removesuffix(".gz")
    if not name.endswith(LOG_SUFFIXES):
        raise BadInputError(f"{path}: not a CAN log python-can reads ({', '.join(LOG_SUFFIXES)})")
    if not path.is_file():
        raise BadInputError(f"{path}: no such log file")
    if name.endswith(".mf4") and not mf4_readable():
        raise BadInputError(
            f"{path}: reading .mf4 logs needs the asammdf package (python-can[mf4])"
        )
    if name.endswith(".db"):
        _check_sqlite_log(path)
    count = 0
    with _reader_warnings() as warned:
        try:
            reader = can.LogReader(str(path))
        except _LOG_ERRORS as exc:
            raise BadInputError(f"{path}: not a readable CAN log: {_why(exc)}") from exc
        with reader:
            messages = iter(reader)
            while True:
                # Only python-can's reading is translated: an error of ours stays one.
                try:
                    message = next(messages, None)
                except _LOG_ERRORS as exc:
                    raise BadInputError(
                        f"{path}: unreadable CAN log after {count} frames: {_why(exc)}"
                    ) from exc
                if warned:
                    raise BadInputError(
                        f"{path}: damaged CAN log after {count} frames: {warned[0]}"
                    )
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
    (TRC) or guess a length that does not match (ASC) with a warning; for a replay that
    log is damaged, bad input like any other, not a warning on stderr."""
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
        raise BadInputError(f"{path}: not a readable CAN log: {_why(exc)}") from exc
    if row is not None:
        raise BadInputError(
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
    can hold any type, a candump timestamp can read `nan`): what is no CAN frame is bad
    input, naming the file and the frame."""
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
        raise BadInputError(f"{where}: timestamp {timestamp!r} is not a number")
    if not math.isfinite(timestamp):
        raise BadInputError(f"{where}: timestamp {timestamp!r} is not finite")
    if isinstance(can_id, bool) or not isinstance(can_id, int):
        raise BadInputError(f"{where}: identifier {can_id!r} is not a whole number")
    if not 0 <= can_id <= MAX_ARBITRATION_ID:
        raise BadInputError(f"{where}: identifier {can_id:#x} is not a CAN identifier")
    if len(message.data) > MAX_DATA_BYTES:
        raise BadInputError(
            f"{where}: {len(message.data)} data bytes, a CAN frame has at most {MAX_DATA_BYTES}"
        )
    return frame_from_message(message)  # an int timestamp, say: a frame all the same


def _decision_json(decision: Decision) -> dict[str, Any]:
    out: dict[str, Any] = {"sensors": decision.sensors.as_json()}
    if decision.refused:
        out.update(outcome="refused", reason=decision.reason, message=decision.message)
        return out
    assert decision.theoretical is not None
    assert decision.target is not None
    out.update(
        outcome="target",
        method=decision.method,
        theoretical=pose_json(decision.theoretical),
        target=pose_json(decision.target),
    )
    return out


def replay(
    config: RodfeedConfig,
    frames: Iterator[Frame],
    predictor: Predictor | None,
    stats: ReplayStats | None = None,
) -> Iterator[dict[str, Any]]:
    """One JSON-ready object per feed or unload request in `frames`: the live gateway's
    `CanReducer`, driven by the log's timestamps, and the live gateway's planner."""
    stats = stats if stats is not None else ReplayStats()
    reducer = CanReducer(
        config.can, config.sensors, nmt_poll_period_s=config.service.nmt_poll_period_ms / 1e3
    )
    planner = FeedPlanner.from_config(config, predictor, allow_uncompensated=predictor is None)
    try:
        yield from _replay_frames(frames, reducer, planner, stats)
    finally:
        stats.malformed = reducer.malformed
        stats.malformed_reasons = list(reducer.malformed_reasons)


def _replay_frames(
    frames: Iterator[Frame],
    reducer: CanReducer,
    planner: FeedPlanner,
    stats: ReplayStats,
) -> Iterator[dict[str, Any]]:
    judged: dict[int, dict[str, Any]] = {}
    started = False
    for frame in frames:
        stats.frames += 1
        now_s = frame.timestamp_s
        if not started:
            reducer.start(now_s)
            started = True
        for output in reducer.step(frame, now_s):
            if isinstance(output, Serve):
                request = output.request
                judged[request.sequence] = _decision_json(planner.decide(reducer.snapshot(now_s)))
                stats.requests += 1
                yield {
                    **_request_json(request, now_s, retransmission=False),
                    **judged[request.sequence],
                }
            elif isinstance(output, Repeat) and output.request.command is not PlcCommand.ABORT:
                request = output.request
                stats.requests += 1
                stats.retransmissions += 1
                first = judged.get(request.sequence)
                if first is None:  # its first was judged before this log began
                    first = _decision_json(planner.decide(reducer.snapshot(now_s)))
                yield {**_request_json(request, now_s, retransmission=True), **first}


def _request_json(request: PlcRequest, now_s: float, *, retransmission: bool) -> dict[str, Any]:
    return {
        "time": now_s,
        "command": request.command.name.lower(),
        "sequence": request.sequence,
        "rod": request.rod_index,
        "retransmission": retransmission,
    }


def load_predictor(config: RodfeedConfig, model_path: Path | None) -> Predictor | None:
    if model_path is None:
        return None
    return load_predictor_from_file(config, model_path)
