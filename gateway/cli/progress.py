"""A progress bar for the long commands (`fit`, `evaluate`, `plan`, `simulate`) on a
terminal; nothing at all when standard output is not one.

The work says what it does next (`step(what)`, the `compensation.methods.Step` it is
handed); the bar knows how many steps to expect and shows the current one with the
elapsed time. It is drawn on standard error and cleared at the end, so standard output
stays the JSON lines a script reads.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator
from typing import TextIO

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
)

from compensation.methods import Step


def wanted(stdout: TextIO | None = None, stderr: TextIO | None = None) -> bool:
    """Only for a person watching: both streams are a terminal."""
    out = sys.stdout if stdout is None else stdout
    err = sys.stderr if stderr is None else stderr
    return out.isatty() and err.isatty()


@contextlib.contextmanager
def bar(
    title: str, *, show: bool | None = None, stream: TextIO | None = None
) -> Iterator[Callable[[int], Step]]:
    """`with bar("fit") as start: step = start(total)`; then `step(what)` per step.

    Without `show` (not a terminal) the steps cost nothing and draw nothing."""
    if not (wanted() if show is None else show):
        yield lambda total: _nothing
        return
    # Asked for (a terminal, or a test's stream): drawn as on a terminal.
    console = Console(file=sys.stderr if stream is None else stream, force_terminal=True)
    columns = (
        TextColumn("[bold]{task.fields[title]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.description}"),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("", total=None, title=title)
        started = [False]

        def start(total: int) -> Step:
            progress.update(task, total=total, completed=0)

            def step(what: str) -> None:
                # A step is announced as it begins: the previous one is then complete.
                if started[0]:
                    progress.advance(task)
                started[0] = True
                progress.update(task, description=what)

            return step

        yield start
        progress.update(task, completed=progress.tasks[0].total or 0)


def _nothing(what: str) -> None:
    del what
