"""Reading the gateway's JSON tolerantly (pure): a field of the wrong type is absent.

The gateway may add fields or carry units in names (``value`` or ``value_mm``); what the
dashboard does not understand it leaves out, never fails on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from gateway.shared.rig_values import Unit

MAX_PAYLOAD_BYTES = 256 * 1024
# Above this a payload is parsed in a thread (mqtt_side), not in the event loop: a few
# milliseconds of JSON there would delay every stream of every browser.
THREAD_PARSE_BYTES = 32 * 1024


@dataclass(frozen=True)
class Read:
    """A payload as read: its object, or why there is none (in words, for the page)."""

    body: dict[str, Any] | None
    problem: str | None = None


def read_json(payload: bytes) -> Read:
    if len(payload) > MAX_PAYLOAD_BYTES:
        size, most = _kib(len(payload)), _kib(MAX_PAYLOAD_BYTES)
        return Read(None, f"too large ({size}; the dashboard reads at most {most})")
    if not payload:
        return Read(None, "empty")
    try:
        # NaN and Infinity are not JSON (the gateway never sends them): refused, so that
        # every section stays JSON for the page.
        body = json.loads(payload, parse_constant=_not_json)
    except RecursionError:
        return Read(None, "unreadable (nested too deep)")
    except ValueError:
        return Read(None, "unreadable (not JSON)")
    if not isinstance(body, dict):
        return Read(None, "unreadable (not a JSON object)")
    return Read(body)


def json_object(payload: bytes) -> dict[str, Any] | None:
    return read_json(payload).body


def _kib(size: int) -> str:
    return f"{size / 1024:.0f} KiB"


def _not_json(token: str) -> None:
    raise ValueError(token)


def finite(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def texts(value: object) -> list[str]:
    if isinstance(value, str):
        return [value]
    return [str(v) for v in value] if isinstance(value, list) else []


def mapping(value: object) -> Mapping[str, Any] | None:
    return value if isinstance(value, Mapping) else None


def integer(value: object) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def text(value: object) -> str | None:
    return value if isinstance(value, str) else None


def sensor_value(fields: Mapping[str, Any]) -> tuple[float | None, str | None]:
    """The value and, when its key names one (``value_mm``), its unit."""
    for key, raw in fields.items():
        if key == "value":
            return finite(raw), None
        if key.startswith("value_"):
            suffix = key.removeprefix("value_")
            units = {unit.suffix: unit.symbol for unit in Unit}
            return finite(raw), units.get(suffix, suffix)
    return None, None


def age_ms(fields: Mapping[str, Any]) -> float | None:
    for key in ("age_ms", "age"):
        if key in fields:
            return finite(fields[key])
    return None


def first(body: Mapping[str, Any], *keys: str) -> Any:
    """The value of the first of `keys` that `body` has."""
    for key in keys:
        if key in body:
            return body[key]
    return None


def positions(value: object, limit: int) -> list[tuple[float, float, float]]:
    """``[[h, l, θ], …]`` as the state's teaching summary carries them: the last `limit`
    items, those that are three finite numbers."""
    if not isinstance(value, list):
        return []
    out = []
    for item in value[-limit:]:
        if isinstance(item, list) and len(item) == 3:
            h, l_, a = (finite(v) for v in item)
            if h is not None and l_ is not None and a is not None:
                out.append((h, l_, a))
    return out
