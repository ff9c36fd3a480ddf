"""The safety envelope's invariant suites (interfaces §14): what they share.

Every suite throws generated input at one entry point and asserts the invariants of
§14 on each example: a command exits 0 or 2 (a service keeps running), no target
outside the limits is ever written, no acknowledged record is lost, an abort is final.

`envelope(examples)` marks a hypothesis test as one of them, with a bounded number of
examples for CI. `pytest --long` (`./dev envelope --long`) runs every envelope test
again and again, each time with fresh random examples, until its share of
`--long-seconds` (default 3600) is spent. Either way the run ends with a line per
suite saying how many examples it ran (tests/envelope/plugin.py counts them).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import pytest
from hypothesis import HealthCheck, settings

F = TypeVar("F", bound=Callable[..., Any])


def envelope(examples: int, **overrides: Any) -> Callable[[F], F]:
    """Mark a @given test as an envelope suite running `examples` examples in CI."""

    def apply(test: F) -> F:
        bounded = settings(
            max_examples=examples,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            **overrides,
        )(test)
        marked: F = pytest.mark.envelope(bounded)
        return marked

    return apply
