"""What the teaching file already holds, by label: for `teach` to be idempotent and for
the `state` document's summary (``"teaching": {"rows": n, "labels": [...], "poses": [...],
"poses_truncated": false}``, with ``"labels_truncated": true`` when labels were left out).

A commissioning guide names each pose it teaches (`gateway.commissioning.guide`); a label already in
the file is answered with its row instead of a second row, so a guide that restarts, or
a command that is delivered twice, never teaches a pose twice. The summary lets a guide
that starts recover its progress from the gateway itself, and a dashboard that starts draw
the taught poses: ``poses`` are the sensor positions ``[height_mm, translation_mm,
angle_deg]`` of the last `MAX_SUMMARY_POSES` rows, in file order, rounded to 0.001
(``poses_truncated`` says when older rows were left out).

The summary's JSON is at most `TEACHING_BYTES` whatever the file holds (100 000 rows,
labels of any length and any characters): the poses take at most `POSES_BYTES` (the
last rows that fit), the labels `LABELS_BYTES` (the last ones that fit, each cut to
`LABEL_BYTES`; ``labels_truncated`` says when older ones were left out), the problem
`PROBLEM_BYTES`. A commissioning guide's plan is a few dozen labels of 20 characters:
they fit many times over, and the guide teaches again (answered ``already_taught``) a
label it cannot see.

`find_taught` is blocking (the gateway runs it on its persistence task, in order with
the appends). `TeachingSummary.get` does no I/O (the state document is built several
times a second, on the event loop); `refresh`, blocking, stats the file and reads it
again only when it changed: the gateway calls it in a thread each state period and in
the job that appends a taught pose, so that a teaching file of many MB is never parsed
on the event loop.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from pathlib import Path
from typing import Any

from compensation.errors import TeachingDataError
from compensation.teaching import TeachingSet, parse_teaching_csv
from config.base import SENSOR_VALUE_KEYS
from config.schema import SensorsConfig
from drivers.files import FileStoreError
from gateway.errors import CommandError
from gateway.service.bounded import Fitted, fit, json_size
from gateway.service.store import read_teaching_file
from gateway.shared.poses import pose_json

log = logging.getLogger("rodfeed.gateway")

LABEL_COLUMN = "label"
MAX_SUMMARY_POSES = 2000
"""The most taught positions the state document carries (the last rows of the file)."""
POSES_BYTES = 60 * 1024
LABELS_BYTES = 24 * 1024
LABEL_BYTES = 64 * 12 + 2  # the longest label `teach` takes, in the worst escapes
PROBLEM_BYTES = 1024
TEACHING_BYTES = POSES_BYTES + LABELS_BYTES + PROBLEM_BYTES + 3 * 1024
"""The most the summary's JSON takes (what is not poses, labels or problem: < 200 B)."""


def _parsed(text: str, source: str, sensors: SensorsConfig | None) -> TeachingSet | None:
    """The taught rows, None for a file that holds a header only (or nothing)."""
    if sum(1 for line in text.splitlines() if line.strip()) <= 1:
        return None
    return parse_teaching_csv(text, source, sensors)


def _labels(teaching: TeachingSet | None) -> list[str]:
    if teaching is None or LABEL_COLUMN not in teaching.extra_columns:
        return []
    column = teaching.extra_columns.index(LABEL_COLUMN)
    return [row[column] for row in teaching.extra_values]


def find_taught(path: Path, label: str, sensors: SensorsConfig | None) -> dict[str, Any] | None:
    """The row taught with `label` (its first, should a file edited by hand hold two), as
    `teach` answers it; None when the label is not in the file (or there is no file)."""
    if not label or not path.exists():
        return None
    try:
        teaching = _parsed(read_teaching_file(path), str(path), sensors)
    except (FileStoreError, TeachingDataError) as exc:
        # The append would refuse such a file too: the same words, nothing written.
        raise CommandError(f"cannot teach: {exc}; nothing was written") from exc
    labels = _labels(teaching)
    if teaching is None or label not in labels:
        return None
    i = labels.index(label)
    extra = dict(zip(teaching.extra_columns, teaching.extra_values[i], strict=True))
    return {
        "sensors": dict(zip(SENSOR_VALUE_KEYS, map(float, teaching.sensors[i]), strict=True)),
        "pose": pose_json(teaching.poses[i]),
        "label": label,
        "taught_at": extra.get("taught_at", ""),
        "file": str(path),
    }


def _empty(rows: int | None = 0, problem: str | None = None) -> Fitted:
    summary: dict[str, Any] = {"rows": rows, "labels": [], "poses": [], "poses_truncated": False}
    if problem is not None:
        summary["problem"] = fit(problem, PROBLEM_BYTES)
    return Fitted(summary, json_size(summary))


def _last_that_fit(items: list[Any], budget: int) -> list[Any]:
    """The last of `items` (already fitted) whose JSON list fits `budget`, in order."""
    kept: list[Any] = []
    used = 2
    for item in reversed(items):
        size = json_size(item) + (2 if kept else 0)
        if used + size > budget:
            break
        kept.append(item)
        used += size
    kept.reverse()
    return kept


def _position(value: float) -> float:
    rounded = round(float(value), 3)
    return 0.0 if rounded == 0.0 else rounded  # no -0.0, as `gateway.telemetry.payloads` rounds


class TeachingSummary:
    """``{"rows": n, "labels": [non-empty labels, in file order], "poses": [[h, l, θ], …],
    "poses_truncated": bool}`` (and ``"labels_truncated": true`` when older labels were
    left out), or with ``"problem"`` when the file cannot be read (then rows is None:
    unknown, not zero). Computed when the file changes, not per call.

    `get` never reads the file in a running event loop (100 000 rows take seconds to
    parse): it answers what the last `refresh` read (rows None before the first). The
    gateway refreshes in a thread before it serves and each state period, and `teach`
    after its append, on the persistence task, so the state that follows the answer
    already counts the new row."""

    def __init__(self, path: Path, sensors: SensorsConfig | None) -> None:
        self._path = path
        self._sensors = sensors
        # (the file's (mtime, size) when read, its summary): swapped whole, under the lock.
        self._read_as: tuple[tuple[int, int] | None, dict[str, Any]] = (None, _empty(None))
        # A refresh in the publisher's thread and one in the persistence task's.
        self._lock = threading.Lock()

    def get(self) -> dict[str, Any]:
        """The summary as the last `refresh` found it: no I/O in a running event loop (the
        gateway refreshes it in a thread); outside one, it refreshes first."""
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return self.refresh()
        return self._read_as[1]

    def refresh(self) -> dict[str, Any]:
        """Stat the file, read it again if it changed; the summary (blocking)."""
        with self._lock:
            try:
                stat = os.stat(self._path)
            except FileNotFoundError:
                self._read_as = (None, _empty())
                return self._read_as[1]
            except OSError as exc:
                self._read_as = (None, _empty(None, f"{self._path}: {exc.strerror}"))
                return self._read_as[1]
            key = (stat.st_mtime_ns, stat.st_size)
            known, summary = self._read_as
            if key == known:
                return summary
            try:
                summary = self._read()
            except Exception as exc:
                # In a thread nobody awaits: a bug here must be said, not lost, and the
                # state must still be published.
                log.exception("teaching summary of %s", self._path)
                summary = _empty(None, f"internal error: {exc!r}")
            self._read_as = (key, summary)
            return summary

    def _read(self) -> dict[str, Any]:
        try:
            teaching = _parsed(read_teaching_file(self._path), str(self._path), self._sensors)
        except (FileStoreError, TeachingDataError) as exc:
            return _empty(None, str(exc))
        if teaching is None:
            return _empty()
        rows = teaching.sensors[-MAX_SUMMARY_POSES:].tolist()
        poses = _last_that_fit([[_position(v) for v in row] for row in rows], POSES_BYTES)
        labels = [label for label in _labels(teaching) if label]
        # Only as many as could fit at all are cut and measured (a label is ≥ 4 bytes).
        recent = [fit(label, LABEL_BYTES) for label in labels[-(LABELS_BYTES // 4) :]]
        kept = _last_that_fit(recent, LABELS_BYTES)
        summary: dict[str, Any] = {
            "rows": len(teaching),
            "labels": kept,
            "poses": poses,
            "poses_truncated": len(teaching) > len(poses),
        }
        if len(labels) > len(kept):
            summary["labels_truncated"] = True
        return Fitted(summary, json_size(summary))
