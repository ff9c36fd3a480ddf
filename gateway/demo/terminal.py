"""Tables for people: rich's boxes on a terminal, plain aligned lines elsewhere.

A log, a pipe or a CI transcript gets no box-drawing characters (they do not survive
every terminal encoding, and `grep` and `awk` read plain columns); the numbers and the
column order are the same either way.
"""

from __future__ import annotations

from rich import box
from rich.console import Console
from rich.table import Table


def make_console(interactive: bool, width: int = 110) -> Console:
    """Colour and live updates on a terminal; plain text otherwise, tables `width` wide
    and long lines not wrapped (a line of a log is one line)."""
    return Console(
        force_terminal=interactive,
        no_color=not interactive,
        width=None if interactive else width,
        soft_wrap=not interactive,
    )


def make_table(title: str, columns: tuple[str, ...], *, plain: bool) -> Table:
    """A table with right-aligned `columns`; with `plain`, no box and the title on a line
    of its own (left)."""
    table = Table(
        title=title,
        box=None if plain else box.HEAVY_HEAD,
        title_justify="left" if plain else "center",
        show_edge=not plain,
        pad_edge=False,
    )
    for column in columns:
        table.add_column(column, justify="right")
    return table


def heading(console: Console, text: str, *, plain: bool) -> None:
    if plain:
        console.print(text)
    else:
        console.rule(text)
