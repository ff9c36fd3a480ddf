"""Teaching data and query files (interfaces §3): parsed from and written to text.

Teaching CSV, one taught pose per row, with a header:

    height_mm,translation_mm,angle_deg,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg[,more…]

Further columns (`label`, `taught_at`, …) are kept, in order, when the set is
written again. Query CSVs have the first three columns only (more are ignored).
Every row is validated; errors name the source and the line.

Limits: a teaching file is at most `MAX_TEACHING_BYTES` and `MAX_TEACHING_ROWS` taught
poses (a commissioning teaches hundreds; the simulator's rows are ~170 bytes), a query
file at most `MAX_QUERY_BYTES` and `MAX_QUERY_ROWS` (`rodfeed plan --random` writes a
million at most). The readers refuse a larger file before reading it whole
(`drivers.files`); the parsers refuse more rows, naming the line where the limit is
passed; an append that would pass either limit of the teaching file is refused.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from compensation.errors import TeachingDataError
from config.base import SENSOR_OF_VALUE_KEY, SENSOR_VALUE_KEYS
from config.schema import SensorsConfig

SENSOR_COLUMNS = SENSOR_VALUE_KEYS
POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "a_deg", "b_deg", "c_deg")
TEACHING_COLUMNS = SENSOR_COLUMNS + POSE_COLUMNS
SENSOR_FOR_COLUMN = SENSOR_OF_VALUE_KEY
# Robot poses beyond these cannot be a feed position of this kind of rig.
MAX_ABS_POSITION_MM = 1.0e5
MAX_ABS_ANGLE_DEG = 360.0
MAX_TEACHING_BYTES = 64 << 20
MAX_TEACHING_ROWS = 200_000
MAX_QUERY_BYTES = 128 << 20
MAX_QUERY_ROWS = 1_000_000


@dataclass(frozen=True)
class TeachingSet:
    """Taught poses: sensors (N, 3) h/l/θ, poses (N, 6) x…c, plus the extra columns."""

    sensors: NDArray[np.float64]
    poses: NDArray[np.float64]
    extra_columns: tuple[str, ...] = ()
    extra_values: tuple[tuple[str, ...], ...] = ()
    source_lines: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.sensors)
        if self.sensors.shape != (n, 3) or self.poses.shape != (n, 6):
            raise ValueError("sensors must be (N, 3) and poses (N, 6)")
        if not self.extra_values:
            object.__setattr__(
                self, "extra_values", tuple(("",) * len(self.extra_columns) for _ in range(n))
            )
        if not self.source_lines:
            object.__setattr__(self, "source_lines", tuple(range(2, n + 2)))

    def __len__(self) -> int:
        return len(self.sensors)

    def append(
        self, sensors: Sequence[float], pose: Sequence[float], extra: Sequence[str] = ()
    ) -> TeachingSet:
        """A new set with one more row (extra values in the order of extra_columns)."""
        values = tuple(extra) + ("",) * (len(self.extra_columns) - len(extra))
        return TeachingSet(
            np.vstack([self.sensors, np.asarray(sensors, dtype=np.float64)[None]]),
            np.vstack([self.poses, np.asarray(pose, dtype=np.float64)[None]]),
            self.extra_columns,
            (*self.extra_values, values[: len(self.extra_columns)]),
            (*self.source_lines, (self.source_lines[-1] + 1) if self.source_lines else 2),
        )


def _rows(text: str, source: str) -> Iterator[tuple[int, list[str]]]:
    reader = csv.reader(io.StringIO(text.removeprefix("\ufeff")))
    try:
        for row in reader:
            if row and any(cell.strip() for cell in row):
                yield reader.line_num, row
    except csv.Error as exc:
        raise TeachingDataError(
            f"malformed CSV: {exc}", line=reader.line_num, source=source
        ) from exc


def _number(cell: str, column: str, line: int, source: str) -> float:
    try:
        value = float(cell)
    except ValueError:
        raise TeachingDataError(
            f"column {column!r}: {cell.strip()!r} is not a number", line=line, source=source
        ) from None
    if not math.isfinite(value):
        raise TeachingDataError(
            f"column {column!r}: {cell.strip()} is not finite", line=line, source=source
        )
    return value


def _header(
    rows: Iterator[tuple[int, list[str]]], required: Sequence[str], source: str
) -> tuple[list[str], dict[str, int]]:
    try:
        line, header = next(rows)
    except StopIteration:
        raise TeachingDataError("empty file, expected a header", source=source) from None
    names = [h.strip() for h in header]
    missing = [c for c in required if c not in names]
    if missing:
        raise TeachingDataError(
            f"header lacks column(s) {', '.join(missing)} (expected {','.join(required)})",
            line=line,
            source=source,
        )
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise TeachingDataError(
            f"duplicate column(s) {', '.join(duplicates)}", line=line, source=source
        )
    return names, {n: i for i, n in enumerate(names)}


def check_sensor_value(
    value: float, column: str, sensors: SensorsConfig | None, line: int | None, source: str
) -> None:
    """A corrected sensor value (its column's) inside that sensor's plausible range."""
    if sensors is None:
        return
    cfg = getattr(sensors, SENSOR_FOR_COLUMN[column])
    if not cfg.min_value <= value <= cfg.max_value:
        raise TeachingDataError(
            f"column {column!r}: {value:g} is outside the sensor's plausible range "
            f"[{cfg.min_value:g}, {cfg.max_value:g}]",
            line=line,
            source=source,
        )


def check_taught_pose(
    sensors: Sequence[float],
    pose: Sequence[float],
    sensors_cfg: SensorsConfig | None = None,
    *,
    line: int | None = None,
    source: str = "teaching data",
) -> None:
    """One taught pose as a teaching file may hold it: every value finite, sensors in
    their plausible range, the pose within what a feed position can be."""
    for value, column in zip(sensors, SENSOR_COLUMNS, strict=True):
        if not math.isfinite(value):
            raise TeachingDataError(
                f"column {column!r}: {value} is not finite", line=line, source=source
            )
        check_sensor_value(value, column, sensors_cfg, line, source)
    for value, column in zip(pose, POSE_COLUMNS, strict=True):
        limit = MAX_ABS_POSITION_MM if column.endswith("_mm") else MAX_ABS_ANGLE_DEG
        if not math.isfinite(value):
            raise TeachingDataError(
                f"column {column!r}: {value} is not finite", line=line, source=source
            )
        if abs(value) > limit:
            raise TeachingDataError(
                f"column {column!r}: {value:g} is beyond ±{limit:g}", line=line, source=source
            )


def teaching_append_text(
    existing: str | None,
    sensors: Sequence[float],
    pose: Sequence[float],
    extra: Mapping[str, str],
    default_extra_columns: Sequence[str],
    *,
    source: str = "teaching data",
    sensors_cfg: SensorsConfig | None = None,
) -> str:
    """The text to append to a teaching file so that it stays valid with one more row.

    `existing` is the file's text (None or empty: a new file, which starts with the
    header of TEACHING_COLUMNS + `default_extra_columns`). The file must parse, and its
    header decides the row: `extra` fills the columns it names, any other column stays
    empty, an extra value without a column is not stored. A missing final newline is
    added first. Raises TeachingDataError (naming the file and line) when the file does
    not parse or the pose is not one a teaching file may hold; nothing is to be written
    then."""
    check_taught_pose(sensors, pose, sensors_cfg, source=source)
    for key, value in extra.items():
        if any(ord(c) < 0x20 or ord(c) == 0x7F for c in value):
            raise TeachingDataError(f"{key!r} holds a control character", source=source)
    body = existing.removeprefix("\ufeff") if existing else ""
    prefix = ""
    if body.strip():
        rows = _rows(body, source)
        names, _ = _header(rows, TEACHING_COLUMNS, source)
        # A header alone is a valid empty file; rows must parse, and leave room for one.
        taught = (
            0 if next(rows, None) is None else len(parse_teaching_csv(body, source, sensors_cfg))
        )
        if taught >= MAX_TEACHING_ROWS:
            raise TeachingDataError(
                f"holds {MAX_TEACHING_ROWS} taught poses, the most a teaching file may",
                source=source,
            )
        if not body.endswith(("\n", "\r")):
            prefix = "\n"
    else:
        names = [*TEACHING_COLUMNS, *default_extra_columns]
        prefix = ",".join(names) + "\n" if not existing else "\n" + ",".join(names) + "\n"
    values = dict(zip(TEACHING_COLUMNS, (repr(float(v)) for v in (*sensors, *pose)), strict=True))
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(
        [values.get(name, extra.get(name, "")) for name in names]
    )
    text = prefix + out.getvalue()
    if len((existing or "").encode("utf-8")) + len(text.encode("utf-8")) > MAX_TEACHING_BYTES:
        raise TeachingDataError(
            f"one more row would make it larger than the {MAX_TEACHING_BYTES >> 20} MiB a "
            "teaching file may be",
            source=source,
        )
    return text


def parse_teaching_csv(
    text: str, source: str = "teaching data", sensors: SensorsConfig | None = None
) -> TeachingSet:
    """Parse and validate a teaching CSV; `sensors` bounds the plausible sensor values."""
    rows = _rows(text, source)
    names, index = _header(rows, TEACHING_COLUMNS, source)
    extra_columns = tuple(n for n in names if n not in TEACHING_COLUMNS)
    sensor_rows: list[list[float]] = []
    pose_rows: list[list[float]] = []
    extra_rows: list[tuple[str, ...]] = []
    lines: list[int] = []
    for line, row in rows:
        if len(sensor_rows) >= MAX_TEACHING_ROWS:
            raise TeachingDataError(
                f"more than {MAX_TEACHING_ROWS} taught poses, the most a teaching file may hold",
                line=line,
                source=source,
            )
        if len(row) != len(names):
            raise TeachingDataError(
                f"{len(row)} fields, the header has {len(names)}", line=line, source=source
            )
        s = [_number(row[index[c]], c, line, source) for c in SENSOR_COLUMNS]
        p = [_number(row[index[c]], c, line, source) for c in POSE_COLUMNS]
        check_taught_pose(s, p, sensors, line=line, source=source)
        sensor_rows.append(s)
        pose_rows.append(p)
        extra_rows.append(tuple(row[index[c]] for c in extra_columns))
        lines.append(line)
    if not sensor_rows:
        raise TeachingDataError("no taught poses after the header", source=source)
    return TeachingSet(
        np.array(sensor_rows), np.array(pose_rows), extra_columns, tuple(extra_rows), tuple(lines)
    )


def format_teaching_csv(teaching: TeachingSet) -> str:
    """The CSV text of a teaching set: required columns first, extra columns kept."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow([*TEACHING_COLUMNS, *teaching.extra_columns])
    for sensors, pose, extra in zip(
        teaching.sensors, teaching.poses, teaching.extra_values, strict=True
    ):
        writer.writerow(
            [*(repr(float(v)) for v in sensors), *(repr(float(v)) for v in pose), *extra]
        )
    return out.getvalue()


def format_teaching_row(
    sensors: Sequence[float], pose: Sequence[float], extra: Sequence[str] = ()
) -> str:
    """One CSV row (with newline), for appending to an existing teaching file."""
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerow(
        [*(repr(float(v)) for v in sensors), *(repr(float(v)) for v in pose), *extra]
    )
    return out.getvalue()


@dataclass(frozen=True)
class QuerySet:
    sensors: NDArray[np.float64]  # (N, 3) height, translation, angle
    source_lines: tuple[int, ...]


def parse_query_csv(text: str, source: str = "queries") -> QuerySet:
    """Parse a query CSV (height_mm, translation_mm, angle_deg; more columns ignored)."""
    rows = _rows(text, source)
    names, index = _header(rows, SENSOR_COLUMNS, source)
    values: list[list[float]] = []
    lines: list[int] = []
    for line, row in rows:
        if len(values) >= MAX_QUERY_ROWS:
            raise TeachingDataError(
                f"more than {MAX_QUERY_ROWS} queries, the most a query file may hold",
                line=line,
                source=source,
            )
        if len(row) != len(names):
            raise TeachingDataError(
                f"{len(row)} fields, the header has {len(names)}", line=line, source=source
            )
        values.append([_number(row[index[c]], c, line, source) for c in SENSOR_COLUMNS])
        lines.append(line)
    if not values:
        raise TeachingDataError("no queries after the header", source=source)
    return QuerySet(np.array(values), tuple(lines))


def format_query_csv(sensors: NDArray[np.float64]) -> str:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(SENSOR_COLUMNS)
    for row in np.asarray(sensors, dtype=np.float64):
        writer.writerow([repr(float(v)) for v in row])
    return out.getvalue()
