"""Reading the gateway's JSON tolerantly (pure): a field of the wrong type is absent.

The gateway may add fields or carry units in names (``value`` or ``value_mm``); what the
dashboard does not understand it leaves out, never fails on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

MAX_PAYLOAD_BYTES = 256 * 1024


def json_object(payload: bytes) -> dict[str, Any] | None:
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        # NaN and Infinity are not JSON (the gateway never sends them): refused, so that
        # every section stays JSON for the page.
        body = json.loads(payload, parse_constant=_not_json)
    except (ValueError, RecursionError):
        return None
    return body if isinstance(body, dict) else None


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
            unit = key.removeprefix("value_")
            return finite(raw), {"deg": "°"}.get(unit, unit)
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
