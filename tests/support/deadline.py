"""Deadlines for async code in the tests: a hang is a failure with a stack, never a stuck
CI job.

The `async def` tests are run by pytest-asyncio, each in an event loop of its own, and
bounded as every test is by pytest-timeout: the suite's `timeout` (pyproject.toml), or a
test's or a module's `pytest.mark.timeout`. When one runs out, the report shows where
each task of its loop was waiting (tests/support/markers.py).

`run(coro, timeout_s)` is for the hypothesis suites, each of whose examples runs in an
event loop of its own: it runs a coroutine to completion within a deadline; when it runs
out it prints every task's stack (for the CI log) and raises TimeoutError. It uses
`asyncio.timeout`, not `asyncio.wait_for`, which on Python 3.11 can swallow a
cancellation that races its timeout (see CHANGELOG, 0.1.0). `run_link` is `run` with
`LINK_DEADLINE_S`, the deadline of a test of one link on loopback (the modules of such
tests give it to each test as its `pytest.mark.timeout`).

`eventually(predicate, timeout_s, what)` polls a condition from inside the loop.
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T], timeout_s: float = 60.0) -> T:
    async def bounded() -> T:
        try:
            async with asyncio.timeout(timeout_s):
                return await coro
        except TimeoutError:
            # Say where it hung: every task's stack, for the CI log.
            for task in asyncio.all_tasks():
                print(f"--- task {task.get_name()}", file=sys.stderr)
                task.print_stack(file=sys.stderr)
            raise TimeoutError(f"test still running after {timeout_s} s") from None

    return asyncio.run(bounded())


# The deadline of a test of one link on loopback: a robot's, a broker's.
LINK_DEADLINE_S = 20.0


def run_link(coro: Coroutine[Any, Any, T], timeout_s: float = LINK_DEADLINE_S) -> T:
    """`run` with the deadline of a link's test, `LINK_DEADLINE_S`."""
    return run(coro, timeout_s)


async def eventually(
    predicate: Callable[[], bool], timeout_s: float = 5.0, what: str = "", poll_s: float = 0.005
) -> None:
    """Return once `predicate()` holds; AssertionError naming `what` after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what or predicate}")
        await asyncio.sleep(poll_s)
