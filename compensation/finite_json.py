"""The one JSON writer of rodfeed: no NaN and no infinity in any JSON it writes.

JSON has no NaN or infinity (RFC 8259). Python's `json` writes them as `NaN` and
`Infinity`, which strict readers (browsers, Home Assistant, jq) refuse, or with
`allow_nan=False` raises `ValueError` in the middle of an answer. Every JSON text
rodfeed writes goes through `dumps`, in one of two ways:

* an output (a CLI line, an MQTT payload, an event, the `state` document, the health
  file): a number that is not finite becomes `null`. Where a number can be unbounded
  (a bound that does not apply), its producer writes `null` itself and says why in the
  text beside it; the mapping here is the last guard, so that no output dies on a
  number;
* a file rodfeed reads back (a model, calibration records): `strict=True`, and a
  number that is not finite raises `NonFiniteError` naming where it is: nothing is
  written, and the file on disk stays as it was.

Pure: objects in, text out.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

from compensation.errors import InputError


class NonFiniteError(InputError):
    """A number that is not finite where `dumps(strict=True)` writes; names where."""


def finite(value: Any, *, strict: bool = False, where: str = "") -> Any:
    """`value` (dicts, lists, tuples, scalars) with every float that is not finite
    replaced by None, or (`strict`) NonFiniteError at the first one; tuples become
    lists. Other objects are left to `json` (and its `default`)."""
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        if strict:
            raise NonFiniteError(f"{where or '(top level)'}: {value} is not a finite number")
        return None
    if isinstance(value, Mapping):
        return {
            k: finite(v, strict=strict, where=f"{where}.{k}" if where else str(k))
            for k, v in value.items()
        }
    if isinstance(value, list | tuple):
        return [finite(v, strict=strict, where=f"{where}.{i}") for i, v in enumerate(value)]
    return value


def dumps(value: Any, *, strict: bool = False, **options: Any) -> str:
    """`json.dumps(value, **options)` without NaN or infinity (see the module).

    Most values hold no such number: `json` writes them as they are (refusing one with
    `ValueError`), and only then is the copy without them made, or the error named. With
    a `default`, the copy always comes first: `finite` turns every mapping into a dict,
    which `json` would otherwise hand to `default`."""
    if "default" not in options:
        try:
            return json.dumps(value, allow_nan=False, **options)
        except (ValueError, TypeError):
            pass  # a number to map or to name, or a mapping json does not write itself
    return json.dumps(finite(value, strict=strict), allow_nan=False, **options)
