"""JSON of bounded size, whatever went into it: for the retained `state` document.

`fit(value, budget)` returns a copy of a JSON-like value (dicts, lists, tuples, scalars;
anything else as its ``str``) whose JSON text, as `gateway.telemetry.publish` writes it
(``json.dumps`` with its defaults: ASCII with ``\\uXXXX`` escapes, ``", "`` and ``": "``
between items, after `gateway.telemetry.payloads.tidy`), is at most `budget` bytes. What does not
fit is cut, visibly where it can be:

* a string longer than `text_bytes` (or than what is left) ends in ``…``;
* a list or an object ends at the last item that fits;
* a number that no display needs and that could grow under rounding (an integer beyond
  ±10^18, a float beyond ±10^15 under a ``*_ms`` key, which `tidy` makes an integer) and
  a float that is not finite become ``null``;
* nesting deeper than `depth` becomes ``null``.

A value whose JSON fits as it is comes back as it is (the same object: the common case
costs one ``json.dumps``). A `Fitted` dict is JSON already fitted (by its maker, once)
and carries its size: `fit` passes it on as it is, without measuring it again, so that
`gateway.telemetry.publish` can keep its text.

Sizes are upper bounds of what `tidy` and ``json.dumps`` make of the copy: `tidy` only
rounds floats (never longer, but for ``*_ms``, bounded above) and makes tuples lists.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

ELLIPSIS = "…"
TEXT_BYTES = 1024
DEPTH = 6
_NULL = 4  # len("null")
_MAX_INT = 10**18
_MAX_MS = 1e15
_FLOAT_BYTES = 24  # the longest repr of a float: -2.2250738585072014e-308
# Made once: json.dumps with options builds an encoder per call (half its time here).
_MEASURE = json.JSONEncoder(default=str)
_STRICT = json.JSONEncoder(default=str, allow_nan=False)


class Fitted(dict[str, Any]):
    """A JSON object already fitted to a budget; `size` is its JSON's length."""

    def __init__(self, value: Mapping[str, Any], size: int) -> None:
        super().__init__(value)
        self.size = size


def json_size(value: Any) -> int:
    """The length of ``json.dumps(value)`` (publish's separators and escapes)."""
    return len(_MEASURE.encode(value))


def fit(value: Any, budget: int, *, text_bytes: int = TEXT_BYTES, depth: int = DEPTH) -> Any:
    """`value` itself when its JSON fits `budget` bytes as it is, else a copy that does
    (`budget` at least 4: ``null``)."""
    budget = max(budget, _NULL)
    if isinstance(value, Fitted):
        return value if value.size <= budget else None
    if _fits_as_it_is(value, budget):
        return value
    return _fit(value, budget, text_bytes, depth, "")[0]


def _fits_as_it_is(value: Any, budget: int) -> bool:
    """The common case, at the C encoder's speed: finite, and short enough. A float
    that `tidy` could lengthen (an integer of ``*_ms`` ≥ 1e16) is written with ``e+``:
    such a text takes the careful path."""
    try:
        text = _STRICT.encode(value)
    except (TypeError, ValueError, RecursionError):
        return False
    return len(text) <= budget and "e+" not in text


def _fit(value: Any, budget: int, text: int, depth: int, key: str) -> tuple[Any, int]:
    """(the fitted value, an upper bound of its JSON's length, ≤ budget)."""
    if value is None or isinstance(value, bool):
        size = len(json.dumps(value))
        return (value, size) if size <= budget else (None, _NULL)
    if isinstance(value, int):
        if abs(value) >= _MAX_INT:
            return None, _NULL
        size = len(str(value))
        return (value, size) if size <= budget else (None, _NULL)
    if isinstance(value, float):
        if not math.isfinite(value) or (key.endswith("_ms") and abs(value) >= _MAX_MS):
            return None, _NULL
        return (value, _FLOAT_BYTES) if budget >= _FLOAT_BYTES else (None, _NULL)
    if isinstance(value, Fitted):
        return (value, value.size) if value.size <= budget else (None, _NULL)
    if isinstance(value, str):
        return _fit_text(value, min(budget, text))
    if depth <= 0:
        return None, _NULL
    if isinstance(value, Mapping):
        return _fit_object(value, budget, text, depth)
    if isinstance(value, list | tuple):
        return _fit_list(value, budget, text, depth, key)
    return _fit_text(str(value), min(budget, text))


def _fit_text(value: str, budget: int) -> tuple[Any, int]:
    # At most 12 bytes a character (an astral one is two \uXXXX escapes), plus quotes.
    if len(value) * 12 + 2 <= budget:
        return value, len(value) * 12 + 2
    size = json_size(value)
    if size <= budget:
        return value, size
    if budget < json_size(ELLIPSIS):
        return None, _NULL
    low, high = 0, min(len(value), budget)  # the longest prefix that fits, with its …
    while low < high:
        middle = (low + high + 1) // 2
        if json_size(value[:middle] + ELLIPSIS) <= budget:
            low = middle
        else:
            high = middle - 1
    cut = value[:low] + ELLIPSIS
    return cut, json_size(cut)


def _fit_list(
    value: list[Any] | tuple[Any, ...], budget: int, text: int, depth: int, key: str
) -> tuple[Any, int]:
    out: list[Any] = []
    used = 2  # []
    for item in value:
        separator = 2 if out else 0
        room = budget - used - separator
        if room < _NULL:
            break
        fitted, size = _fit(item, room, text, depth - 1, key)
        out.append(fitted)
        used += separator + size
    return out, used


def _fit_object(value: Mapping[Any, Any], budget: int, text: int, depth: int) -> tuple[Any, int]:
    out: dict[str, Any] = {}
    used = 2  # {}
    for raw_key, item in value.items():
        name = raw_key if isinstance(raw_key, str) else str(raw_key)
        separator = 2 if out else 0
        name_fitted, name_size = _fit_text(name, min(text, 256))
        if name_fitted is None or name_fitted in out:
            continue
        room = budget - used - separator - name_size - 2  # ": "
        if room < _NULL:
            break
        fitted, size = _fit(item, room, text, depth - 1, name_fitted)
        out[name_fitted] = fitted
        used += separator + name_size + 2 + size
    return out, used
