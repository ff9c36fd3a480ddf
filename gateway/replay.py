"""`rodfeed replay LOG [--model MODEL.json]`: a recorded CAN log through the live path.

Frames are read with python-can's `LogReader` (candump `-L` `.log`, `.asc`,
`.blf`, …), decoded by `drivers.can.frames`, tracked by the same
`EncoderTracker` and `PlcRequestTracker` as the gateway, with each frame's
timestamp as the clock, and every feed or unload request is judged by
`gateway.feed.FeedPlanner`. One JSON line per request:

    {"time": …, "command": "feed", "sequence": 7, "rod": 3, "retransmission": false,
     "sensors": {"height_mm": …, "translation_mm": …, "angle_deg": …,
                 "counts": {"lift": …, "translation": …, "angle": …}},
     "outcome": "target", "method": "paper", "theoretical": {x…c}, "target": {x…c}}

or `"outcome": "refused", "reason": 129, "message": "…"`. A retransmission is
answered with the first request's outcome, never judged again. Abort requests
are not feed/unload requests and print no line (interfaces §2).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from config.schema import RodfeedConfig
from drivers.can.bus import frame_from_message
from drivers.can.encoders import EncoderTracker
from drivers.can.frames import (
    CanLayout,
    Frame,
    Heartbeat,
    Malformed,
    PlcCommand,
    PlcRequest,
    TpdoPosition,
    classify,
)
from drivers.can.plc import PlcRequestTracker, RequestKind
from gateway.feed import Decision, FeedPlanner
from gateway.offline import BadInputError, Predictor, pose_json
from gateway.offline import load_predictor as load_predictor_from_file

LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")


@dataclass
class ReplayStats:
    frames: int = 0
    malformed: int = 0
    requests: int = 0
    retransmissions: int = 0
    malformed_reasons: list[str] = field(default_factory=list)


def read_log(path: Path) -> Iterator[Frame]:
    """Frames of a log file; a damaged log is bad input naming the file."""
    name = path.name.lower().removesuffix(".gz")
    if not name.endswith(LOG_SUFFIXES):
        raise BadInputError(f"{path}: not a CAN log python-can reads ({', '.join(LOG_SUFFIXES)})")
    if not path.is_file():
        raise BadInputError(f"{path}: no such log file")
    count = 0
    try:
        with can.LogReader(str(path)) as reader:
            for message in reader:
                count += 1
                yield frame_from_message(message)
    except (ValueError, IndexError, KeyError, OSError, can.CanError) as exc:
        raise BadInputError(f"{path}: unreadable CAN log after {count} frames: {exc}") from exc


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
    """One JSON-ready object per feed or unload request in `frames`."""
    stats = stats if stats is not None else ReplayStats()
    layout = CanLayout.from_config(config.can, config.sensors)
    tracker = EncoderTracker(config.can, config.sensors)
    requests = PlcRequestTracker.from_config(config.can)
    planner = FeedPlanner.from_config(config, predictor, allow_uncompensated=predictor is None)
    judged: dict[int, dict[str, Any]] = {}
    observe = tracker.observe
    tracked = (TpdoPosition, Heartbeat)
    for frame in frames:
        stats.frames += 1
        now_s = frame.timestamp_s
        event = classify(frame, layout)
        if isinstance(event, tracked):
            observe(event, now_s)
        elif isinstance(event, Malformed):
            stats.malformed += 1
            if len(stats.malformed_reasons) < 20:
                stats.malformed_reasons.append(event.reason)
        elif isinstance(event, PlcRequest) and event.command is not PlcCommand.ABORT:
            stats.requests += 1
            decision = requests.decide(event, now_s)
            line: dict[str, Any] = {
                "time": now_s,
                "command": event.command.name.lower(),
                "sequence": event.sequence,
                "rod": event.rod_index,
            }
            if decision.kind is RequestKind.RETRANSMISSION and event.sequence in judged:
                stats.retransmissions += 1
                line["retransmission"] = True
                line.update(judged[event.sequence])
            else:
                line["retransmission"] = False
                judged[event.sequence] = _decision_json(planner.decide(tracker.snapshot(now_s)))
                line.update(judged[event.sequence])
            yield line


def load_predictor(config: RodfeedConfig, model_path: Path | None) -> Predictor | None:
    if model_path is None:
        return None
    return load_predictor_from_file(config, model_path)
