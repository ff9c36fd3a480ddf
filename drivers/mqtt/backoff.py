"""Reconnection backoff: exponential with full jitter, shared by every link."""

from __future__ import annotations

import random


def backoff_delay_s(attempt: int, initial_s: float, max_s: float, rng: random.Random) -> float:
    """Full jitter: uniform in [0, min(max_s, initial_s · 2^attempt)]; attempt counts from 0.

    Full rather than partial jitter so a fleet of rigs behind one broker that restarts does
    not come back in lock step."""
    cap = min(max_s, initial_s * 2.0 ** min(attempt, 60))
    return cap * rng.random()
