"""What the tests of the retained `state`'s bound share: the worst label a teaching file
can hold, a teaching file of any length of them, and the document as it is published."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from compensation.teaching import TEACHING_COLUMNS
from gateway.telemetry.payloads import tidy

# The worst a label of 64 characters can be in JSON: astral characters, two \uXXXX each.
WORST_LABEL = "\U0001f600" * 40 + "é\u2028\x7f" * 8


def published(document: dict[str, Any]) -> bytes:
    """The `state` as `gateway.telemetry.publish` writes it."""
    return json.dumps(tidy(json.loads(json.dumps(document, default=str)))).encode()


def teaching_file(path: Path, rows: int, label: str) -> None:
    header = ",".join((*TEACHING_COLUMNS, "label", "taught_at"))
    line = "{h:.3f},{t:.3f},{a:.3f},1.0,1345.0,900.0,0.0,155.0,-90.0,{label},2026-12-01T00:00:00"
    with path.open("w", encoding="utf-8") as out:
        out.write(header + "\n")
        for i in range(rows):
            h, t, a = 100 + (i % 400) * 0.731, (i % 300) * 0.5 - 75, (i % 90) - 45.0001
            out.write(line.format(h=h, t=t, a=a, label=f"{label[:59]}{i:05d}") + "\n")
