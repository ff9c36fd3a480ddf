"""`rodfeed replay LOG [--model MODEL.json]`: a recorded CAN log through the live path.

Frames come from the log by `drivers.can.logs.read_log` (python-can's readers:
candump `-L` `.log`, `.asc`, `.blf`, …), a log it cannot read whole being bad input
(`log_frames`, exit 2), and run through the live gateway's own
`drivers.can.reducer.CanReducer` (classification, encoder tracker, request tracker,
bus state) with each frame's timestamp as the clock; every feed or unload request it
serves is judged by the live gateway's `gateway.service.feed.FeedPlanner`. One JSON
line per request:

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

from config.schema import RodfeedConfig
from drivers.can import CanLogError
from drivers.can.frames import Frame
from drivers.can.logs import read_log
from drivers.can.plc_frames import PlcCommand, PlcRequest
from drivers.can.reducer import CanReducer, Repeat, Serve
from gateway.service.feed import Decision, FeedPlanner
from gateway.shared.inputs import BadInputError
from gateway.shared.models import Predictor
from gateway.shared.models import load_predictor as load_predictor_from_file
from gateway.shared.poses import pose_json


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


def log_frames(path: Path) -> Iterator[Frame]:
    """The frames of the log at `path`; a log that cannot be read whole is bad input
    (exit 2), with the reader's message: the file, and the frame once reading began."""
    try:
        yield from read_log(path)
    except CanLogError as exc:
        raise BadInputError(str(exc)) from exc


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
