"""A repeated error said once per interval, with a count: the event loop's exception
handler, and the HTTP listeners' refusals (`drivers.http`).

asyncio reports what no task can catch (``socket.accept() out of system resource`` when
the process is out of file descriptors, a callback that raised, a task's exception
never retrieved) to the loop's exception handler, whose default logs it with its
traceback every time: a listener out of descriptors retries its accept every second
and a flood of connections was tens of megabytes of the same traceback in the journal.
`LoopErrors` logs the first of a kind (its message and exception type) as asyncio would,
then only counts it, and says the count once per interval::

    asyncio: socket.accept() out of system resource (OSError: [Errno 24] Too many
    open files): 312 more times in the last 60 s

`Repeats` is the pure part (the clock is an argument), shared with the listeners.
Errors: none; a handler never raises into the loop.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

INTERVAL_S = 60.0
MAX_KINDS = 256


@dataclass
class _Kind:
    first_s: float
    suppressed: int = 0


@dataclass
class Repeats:
    """Which occurrences of a kind of error to say: the first, then one summary per
    `interval_s` of those that came meanwhile. At most `max_kinds` kinds are followed
    (the oldest is forgotten first), so that a stream of distinct messages costs no
    memory."""

    interval_s: float = INTERVAL_S
    max_kinds: int = MAX_KINDS
    _kinds: dict[object, _Kind] = field(default_factory=dict)

    def occurred(self, kind: object, now_s: float) -> int | None:
        """None when this occurrence is only to be counted; else it is to be said now,
        and the number is how many came unsaid before it since the kind was last said
        (0 for the first of its kind, or the first after a quiet interval)."""
        seen = self._kinds.get(kind)
        if seen is None:
            while len(self._kinds) >= self.max_kinds:
                self._kinds.pop(next(iter(self._kinds)))
            self._kinds[kind] = _Kind(now_s)
            return 0
        if now_s - seen.first_s >= self.interval_s:
            count = seen.suppressed
            seen.first_s, seen.suppressed = now_s, 0
            return count
        seen.suppressed += 1
        return None

    def due(self, now_s: float) -> list[tuple[object, int]]:
        """(kind, count) for each kind whose interval has ended with occurrences unsaid;
        its next interval starts now."""
        out = []
        for kind, seen in self._kinds.items():
            if seen.suppressed and now_s - seen.first_s >= self.interval_s:
                out.append((kind, seen.suppressed))
                seen.first_s, seen.suppressed = now_s, 0
        return out

    def next_due_s(self, now_s: float) -> float | None:
        """Seconds until the earliest summary is due, None when none is pending."""
        pending = [
            s.first_s + self.interval_s - now_s for s in self._kinds.values() if s.suppressed
        ]
        return max(0.0, min(pending)) if pending else None


def _kind(context: dict[str, Any]) -> tuple[str, str]:
    exc = context.get("exception")
    return str(context.get("message", "")), "" if exc is None else type(exc).__name__


def _text(kind: object) -> str:
    message, exc_type = kind if isinstance(kind, tuple) else (str(kind), "")
    return f"{message} ({exc_type})" if exc_type else str(message)


class LoopErrors:
    """An event loop's exception handler that says each kind of error once per interval.

    `install(loop)` sets it and returns the handler it replaced (to put back with
    `loop.set_exception_handler`)."""

    def __init__(
        self,
        logger: logging.Logger | None = None,
        interval_s: float = INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._log = logger or logging.getLogger("asyncio")
        self._repeats = Repeats(interval_s)
        self._clock = clock
        self._timer: asyncio.TimerHandle | None = None
        self.count = 0

    def install(self, loop: asyncio.AbstractEventLoop) -> Callable[..., Any] | None:
        previous = loop.get_exception_handler()
        loop.set_exception_handler(self)
        return previous

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        self.count += 1
        try:
            kind = _kind(context)
            unsaid = self._repeats.occurred(kind, self._clock())
            if unsaid == 0:
                # The first of its kind in full, traceback and all, as asyncio says it.
                loop.default_exception_handler(context)
            elif unsaid is not None:
                self._log.error(
                    "%s: %d times in the last %.0f s",
                    _text(kind),
                    unsaid + 1,
                    self._repeats.interval_s,
                )
            else:
                self._schedule(loop)
        except Exception:  # the loop's last resort must not raise
            return

    def _schedule(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._timer is not None or loop.is_closed():
            return
        wait_s = self._repeats.next_due_s(self._clock())
        if wait_s is not None:
            self._timer = loop.call_later(wait_s, self._flush, loop)

    def _flush(self, loop: asyncio.AbstractEventLoop) -> None:
        self._timer = None
        for kind, count in self._repeats.due(self._clock()):
            interval = self._repeats.interval_s
            self._log.error("%s: %d more times in the last %.0f s", _text(kind), count, interval)
        self._schedule(loop)

    def flush(self) -> None:
        """Say the counts pending now (on the way out: nothing counted goes unsaid)."""
        for kind, count in self._repeats.due(float("inf")):
            self._log.error("%s: %d more times", _text(kind), count)
