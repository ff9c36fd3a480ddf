"""`AsyncLifecycle`: the ``async with`` pair of the drivers, said once.

A driver names what entering and leaving do (`_on_enter`, `_on_exit`, usually one call
of its own public open and close methods); ``async with driver`` awaits the first and
gives the driver, and awaits the second however the block ended. Leaving never
swallows the block's exception. The public names stay each driver's own:
`PythonCanPort.open/close`, `StatusClient.aclose`, `MailboxClient.aclose`,
`MqttLink.close`, `FakeRobot.start/stop`. `cancel_all` ends a driver's own tasks.
"""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from types import TracebackType
from typing import Self


class AsyncLifecycle(ABC):
    """Base of a driver used with ``async with``; see the module docstring."""

    __slots__ = ()

    @abstractmethod
    async def _on_enter(self) -> None:
        """Open: what ``async with`` does before the block."""

    @abstractmethod
    async def _on_exit(self) -> None:
        """Close: what ``async with`` does after the block, also when it raised."""

    async def __aenter__(self) -> Self:
        await self._on_enter()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self._on_exit()


async def cancel_all(tasks: tuple[asyncio.Task[object], ...]) -> None:
    """Cancel until done: aiomqtt's publish waits with `asyncio.wait_for`, which on
    Python 3.11 can swallow a cancellation that races the broker's PUBACK; the task
    then goes on waiting in the outbox, and one cancel is not enough."""
    pending = {task for task in tasks if not task.done()}
    while pending:
        for task in pending:
            task.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.1)
