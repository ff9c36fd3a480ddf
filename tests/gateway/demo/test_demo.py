"""`rodfeed demo` (gateway/demo): the paper's worked example, and the whole system on a
simulated rig, as a user runs them."""

from __future__ import annotations

import json

from tests.support.cli import rodfeed


def test_demo_runs_the_worked_example() -> None:
    result = rodfeed("demo", "--worked-example", "--non-interactive", "--seed", "3")
    assert "200.507" in result.stdout  # the corrected lift reading of method §2
    assert "916.250" in result.stdout  # the theoretical z of Table 4
    # Not a terminal: plain columns, no box drawing.
    assert not set(result.stdout) & set("│┃━─┏┗╭╰")
    rows = {line.split()[0]: line.split() for line in result.stdout.splitlines() if line.strip()}
    theoretical = float(rows["theoretical"][1])
    compensated = float(rows["compensated"][1])
    assert compensated < theoretical / 5


def test_demo_runs_the_whole_system() -> None:
    result = rodfeed("demo", "--non-interactive", "--duration", "10", "--seed", "2")
    summary = json.loads(result.stdout.strip().splitlines()[-1])["summary"]
    assert summary["requests"] >= 2
    assert summary["placed"] == summary["requests"]
    theoretical, compensated = summary["theoretical_targets"], summary["compensated_targets"]
    assert compensated["rms_mm"] < theoretical["rms_mm"] / 5
    assert compensated["success_rate"] == 1.0
    assert theoretical["success_rate"] == 0.0
    # The same stops asked of the paper's model on its full grid, side by side.
    paper = summary["paper_targets"]
    assert paper["rms_mm"] < theoretical["rms_mm"] / 5
    assert compensated["method"] in ("kinematic", "kinematic+gp")
    # Plain lines, and no model path named that is gone once the demo ends.
    assert not set(result.stdout) & set("│┃━─┏┗╭╰")
    assert "model.json" not in result.stdout
    table = [line.split() for line in result.stdout.splitlines()]
    assert [row[0] for row in table if row[:1] in (["theoretical"], ["paper"], ["auto"])] == [
        "theoretical",
        "paper",
        "auto",
    ]
