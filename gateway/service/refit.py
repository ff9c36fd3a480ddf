"""A refit of the running gateway's model, in a process of its own.

A fit is numpy and scipy driven from Python: in a thread of the daemon it holds the
GIL for tens of milliseconds at a time, and the CAN handling waits for it (feed
latency p99 136 ms during a 3 s refit of 48 poses, 7 ms without;
benchmarks/bench_refit.py). In a child process, started fresh (spawn: the daemon has
threads, and a fork would copy their locks) and at a lower priority, it takes the
other core and leaves the event loop alone. The child reads the teaching file and
writes the model (`shared.fitting.fit`, atomically, as `rodfeed fit`); the caller reloads it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from compensation.errors import CompensationError
from config.schema import RodfeedConfig
from gateway.shared.fitting import fit

# Added to the child's niceness: the daemon's CAN handling comes first on a busy rig.
CHILD_NICENESS = 10


def fit_apart(config: RodfeedConfig, teaching: Path, model: Path, method: str) -> dict[str, Any]:
    """`shared.fitting.fit` in a child process; blocks until it is done (call it off the loop).
    Its errors are those of the fit (`CompensationError`, `FileStoreError`)."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=context, initializer=_lower_priority) as pool:
        return pool.submit(_fit_in_child, config, teaching, model, method).result()


def _lower_priority() -> None:
    # deploy/rodfeed.service filters @resources (setpriority) with EPERM: there the
    # child runs at the daemon's priority, which the separate process alone already
    # makes harmless to the event loop.
    with contextlib.suppress(OSError):
        os.nice(CHILD_NICENESS)


def _fit_in_child(
    config: RodfeedConfig, teaching: Path, model: Path, method: str
) -> dict[str, Any]:
    try:
        return fit(config, teaching, model, method, regular_only=True)
    except CompensationError as exc:
        # The subclasses' constructors take other arguments: their text is what crosses.
        raise CompensationError(str(exc)) from None
