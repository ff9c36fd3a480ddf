"""Reconnection backoff, one policy for every link: exponential, capped, with jitter.

The n-th wait (n from 0 since the last good exchange) is drawn uniformly from
``[(1 - jitter) · cap, cap)`` with ``cap = min(max_s, initial_s · 2ⁿ)``. Each link's
knobs are configuration (`[robot] reconnect_*_ms`, `reconnect_jitter`; `[mqtt]` the
same): jitter 1 ("full jitter") for the broker, so that a fleet of rigs behind one
broker that restarts does not come back in lock step; 0.5 for the robot controller, so
that one which accepts and then hangs up is never hammered.

`keep_trying` is the one reconnect loop of the broker links (the MQTT link, the
Sparkplug edge node): a session, its failure recorded, the wait, again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TypeVar


def backoff_delay_s(
    attempt: int, initial_s: float, max_s: float, rng: random.Random, jitter: float = 1.0
) -> float:
    """The wait before attempt `attempt` (from 0): see the module docstring."""
    cap = min(max_s, initial_s * 2.0 ** min(attempt, 60))
    return cap * (1.0 - jitter + jitter * rng.random())


@dataclass
class Backoff:
    """The waits of one link: `next_s()` before each reconnection, `reset()` after a
    good exchange; the last ones are kept in `recent_s` (diagnostics, tests)."""

    initial_s: float
    max_s: float
    jitter: float = 1.0
    rng: random.Random = field(default_factory=random.Random)
    attempt: int = 0
    recent_s: deque[float] = field(default_factory=lambda: deque(maxlen=32))

    def __post_init__(self) -> None:
        if not 0 < self.initial_s <= self.max_s:
            raise ValueError("need 0 < initial_s <= max_s")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError("jitter must be in [0, 1]")

    def next_s(self) -> float:
        delay_s = backoff_delay_s(self.attempt, self.initial_s, self.max_s, self.rng, self.jitter)
        self.attempt += 1
        self.recent_s.append(delay_s)
        return delay_s

    def reset(self) -> None:
        self.attempt = 0


_E = TypeVar("_E", bound=Exception)


async def keep_trying(
    session: Callable[[], Awaitable[object]],
    *,
    backoff: Backoff,
    closing: asyncio.Event,
    connections: Callable[[], int],
    expected: type[_E],
    failed: Callable[[_E], None],
    last_error: Callable[[], Exception | None],
    what: str,
    log: logging.Logger,
) -> None:
    """Run `session` until `closing` is set, waiting `backoff`'s delay between tries.

    A failure of the `expected` kind is recorded (`failed`); any other is a bug, logged
    with its traceback and recorded as an `expected` one: it must not take the gateway
    down. A session that got through its connect (`connections()` grew) starts a fresh
    backoff, and its next trouble is logged again; the same trouble is logged once, not
    on every try."""
    logged: str | None = None
    while not closing.is_set():
        before = connections()
        try:
            await session()
        except expected as exc:
            failed(exc)
        except Exception as exc:
            log.exception("%s session failed unexpectedly", what)
            error = expected(f"internal error: {exc!r}")
            error.__cause__ = exc
            failed(error)
        if connections() != before:
            backoff.reset()
            logged = None
        if closing.is_set():
            break
        delay = backoff.next_s()
        last = last_error()
        if last is not None and str(last) != logged:
            logged = str(last)
            log.warning("%s: %s; retrying (next in %.1f s)", what, logged, delay)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(delay):
                await closing.wait()
