"""docs/safety.md: every row of the threat model names tests, and every test it names exists.

The threat model is a list of the places where data enters rodfeed. A row without a
test is a promise nobody checks, and a test renamed or removed would leave a row that
points nowhere: both fail here, so the next boundary cannot be added without its test.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.support.paths import ROOT

SAFETY = ROOT / "docs" / "safety.md"
# A pytest node id of this repository: tests/<file>.py::<function>[<parameters>].
NODE_ID = re.compile(r"tests/[\w/]+\.py::[A-Za-z_]\w*(?:\[[^\]`]*\])?")
# A test file the rows of the check's own tests name.
CLI = "tests/gateway/cli/test_cli.py"
# The table of each boundary group: | boundary | what arrives | what rodfeed does | limits | tests |
COLUMNS = 5


def _rows(text: str) -> list[tuple[int, list[str]]]:
    """The body rows of the document's five-column tables, with their line numbers."""
    rows = []
    lines = text.splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        # A `\|` inside a cell is Markdown's escaped pipe, not a column.
        cells = [cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip()[1:-1])]
        previous = lines[number - 2] if number >= 2 else ""
        following = lines[number] if number < len(lines) else ""
        is_header = following.startswith("|") and set(following) <= set("|-: ")
        if is_header or not previous.startswith("|"):
            continue  # a header row (the next line is the rule)
        rows.append((number, cells))
    return rows


def _defined(node_id: str) -> bool:
    path, _, name = node_id.partition("::")
    name = name.split("[", 1)[0]
    file = ROOT / path
    if not file.is_file():
        return False
    return (
        re.search(rf"^\s*(?:async\s+)?def {re.escape(name)}\(", file.read_text(), re.M) is not None
    )


def _problems(document: Path) -> list[str]:
    rows = _rows(document.read_text(encoding="utf-8"))
    problems = [] if len(rows) >= 60 else [f"{document} has only {len(rows)} rows"]
    for number, cells in rows:
        if len(cells) != COLUMNS:
            problems.append(f"line {number}: {len(cells)} cells, not {COLUMNS}")
            continue
        named = NODE_ID.findall(cells[-1])
        if not named:
            problems.append(f"line {number} ({cells[0]}): names no test")
        problems += [
            f"line {number}: {node} does not exist" for node in named if not _defined(node)
        ]
        if not cells[3]:
            problems.append(f"line {number} ({cells[0]}): states no limits")
    return problems


def test_every_row_of_the_threat_model_names_a_test_that_exists() -> None:
    problems = _problems(SAFETY)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(
    ("row", "complaint"),
    [
        ("| a | b | c | d | none |", "names no test"),
        (f"| a | b | c | d | {CLI}::test_no_such_test |", "does not exist"),
        (f"| a | b | c | | {CLI}::test_pose_gives_the_papers_numbers |", "no limits"),
        (f"| a | b | c | {CLI}::test_pose_gives_the_papers_numbers |", "cells"),
    ],
)
def test_the_check_fails_a_row_without_a_real_test(
    row: str, complaint: str, tmp_path: Path
) -> None:
    table = "| boundary | arrives | does | limits | tests |\n|---|---|---|---|---|\n"
    good = f"| x | y | z | w | {CLI}::test_pose_gives_the_papers_numbers |\n"
    document = tmp_path / "safety.md"
    document.write_text(table + good * 60, encoding="utf-8")
    assert _problems(document) == []  # the good rows alone pass
    document.write_text(table + good * 60 + row + "\n", encoding="utf-8")
    problems = _problems(document)
    assert len(problems) == 1
    assert complaint in problems[0]
