"""What the teaching file already holds, by label: for `teach` to be idempotent and for
the `state` document's summary (``"teaching": {"rows": n, "labels": [...], "poses": [...],
"poses_truncated": false}``).

A commissioning guide names each pose it teaches (`gateway.guide`); a label already in
the file is answered with its row instead of a second row, so a guide that restarts, or
a command that is delivered twice, never teaches a pose twice. The summary lets a guide
that starts recover its progress from the gateway itself, and a dashboard that starts draw
the taught poses: ``poses`` are the sensor positions ``[height_mm, translation_mm,
angle_deg]`` of the last `MAX_SUMMARY_POSES` rows, in file order, rounded to 0.001
(``poses_truncated`` says when older rows were left out).

`find_taught` is blocking (the gateway runs it on its persistence task, in order with
the appends). `TeachingSummary.get` does no I/O (the state document is built several
times a second, on the event loop); `refresh`, blocking, stats the file and reads it
again only when it changed: the gateway calls it in a thread each state period and in
the job that appends a taught pose, so that a teaching file of many MB is never parsed
on the event loop.
"""

from __future__ import annotations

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
from gateway.offline import pose_json
from gateway.store import read_teaching_file

LABEL_COLUMN = "label"
MAX_SUMMARY_POSES = 2000
"""The most taught positions the state document carries (the last rows of the file)."""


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


def _empty(rows: int | None = 0) -> dict[str, Any]:
    return {"rows": rows, "labels": [], "poses": [], "poses_truncated": False}


def _position(value: float) -> float:
    rounded = round(float(value), 3)
    return 0.0 if rounded == 0.0 else rounded  # no -0.0, as `gateway.payloads` rounds


class TeachingSummary:
    """``{"rows": n, "labels": [non-empty labels, in file order], "poses": [[h, l, θ], …],
    "poses_truncated": bool}``, or with ``"problem"`` when the file cannot be read (then
    rows is None: unknown, not zero). Computed when the file changes, not per call."""

    def __init__(self, path: Path, sensors: SensorsConfig | None) -> None:
        self._path = path
        self._sensors = sensors
        self._key: tuple[int, int] | None = None
        self._summary: dict[str, Any] = _empty()
        # A refresh in the publisher's thread and one in the persistence task's.
        self._lock = threading.Lock()

    def get(self) -> dict[str, Any]:
        """The summary as the last `refresh` found it (no I/O)."""
        return self._summary

    def refresh(self) -> dict[str, Any]:
        """Stat the file, read it again if it changed; the summary (blocking)."""
        with self._lock:
            try:
                stat = os.stat(self._path)
            except FileNotFoundError:
                self._key, self._summary = None, _empty()
                return self._summary
            except OSError as exc:
                self._key = None
                self._summary = {**_empty(None), "problem": f"{self._path}: {exc.strerror}"}
                return self._summary
            key = (stat.st_mtime_ns, stat.st_size)
            if key != self._key:
                self._key = key
                self._summary = self._read()
            return self._summary

    def _read(self) -> dict[str, Any]:
        try:
            teaching = _parsed(read_teaching_file(self._path), str(self._path), self._sensors)
        except (FileStoreError, TeachingDataError) as exc:
            return {**_empty(None), "problem": str(exc)}
        if teaching is None:
            return _empty()
        kept = teaching.sensors[-MAX_SUMMARY_POSES:]
        return {
            "rows": len(teaching),
            "labels": [label for label in _labels(teaching) if label],
            "poses": [[_position(v) for v in row] for row in kept.tolist()],
            "poses_truncated": len(teaching) > len(kept),
        }
