"""Progress of the long commands: a bar on a terminal, nothing when piped, and
the number of steps a fit reports is the number the bar expects."""

from __future__ import annotations

import io
import os
import pty
import select
import subprocess
from pathlib import Path

import pytest

from compensation import registry
from compensation.teaching import parse_teaching_csv
from config import RodfeedConfig
from gateway.cli.progress import bar
from gateway.shared import fitting
from tests.support.cli import RODFEED

PLANNED = 40  # above AUTO_MIN_POSES: auto cross-validates


@pytest.fixture(scope="module")
def teaching_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A planned set (for the fitted methods) and the paper's grid (for the paper's)."""
    root = tmp_path_factory.mktemp("progress")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    files = {}
    for name, how in (("planned", ["--budget", str(PLANNED)]), ("grid", ["--grid"])):
        plan_csv, teach_csv = root / f"{name}-plan.csv", root / f"{name}.csv"
        for argv in (
            ["plan", *how, "--seed", "3", "--out", str(plan_csv)],
            ["simulate", str(plan_csv), "--seed", "3", "--out", str(teach_csv)],
        ):
            subprocess.run([RODFEED, *argv], check=True, capture_output=True, env=env, timeout=120)
        files[name] = teach_csv
    return files


@pytest.mark.parametrize(
    "method", ["paper", "kinematic", "kinematic+gp", "kinematic+local", "auto"]
)
def test_a_fit_reports_as_many_steps_as_it_announced(
    config: RodfeedConfig, teaching_files: dict[str, Path], method: str
) -> None:
    path = teaching_files["grid" if method == "paper" else "planned"]
    teaching = parse_teaching_csv(path.read_text(), str(path), config.sensors)
    said: list[str] = []
    fitting.fit_model(config, teaching, method, str(path), said.append)
    assert len(said) == registry.fit_steps(method, len(teaching)), said
    assert all(said)
    assert len(set(said)) == len(said)  # each step says what it is


def test_the_bar_shows_each_step_and_ends_full() -> None:
    stream = io.StringIO()
    with bar("fit auto", show=True, stream=stream) as start:
        step = start(3)
        for what in ("identification", "position GP", "orientation GP"):
            step(what)
    drawn = stream.getvalue()
    assert "fit auto" in drawn
    assert "orientation GP" in drawn
    assert "3/3" in drawn


def test_without_a_terminal_nothing_is_drawn() -> None:
    stream = io.StringIO()
    with bar("fit", show=False, stream=stream) as start:
        start(5)("identification")
    assert stream.getvalue() == ""


def _on_a_terminal(argv: list[str], timeout_s: float = 120.0) -> tuple[int, str]:
    """Run with stdout and stderr on a pseudo-terminal: (status, what it drew)."""
    main, child = pty.openpty()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    env |= {"COLUMNS": "120", "TERM": "xterm"}
    process = subprocess.Popen([RODFEED, *argv], stdout=child, stderr=child, env=env)
    os.close(child)
    out = b""
    while True:
        ready, _, _ = select.select([main], [], [], timeout_s)
        if not ready:
            process.kill()
            break
        try:
            chunk = os.read(main, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(main)
    return process.wait(timeout=10), out.decode(errors="replace")


def test_fit_on_a_terminal_draws_a_bar_and_piped_prints_only_json(
    teaching_files: dict[str, Path], tmp_path: Path
) -> None:
    planned_teaching = teaching_files["planned"]
    status, drawn = _on_a_terminal(
        ["fit", str(planned_teaching), "--method", "auto", "--out", str(tmp_path / "a.json")]
    )
    assert status == 0, drawn
    assert "fit auto" in drawn
    assert "cross-validation, fold" in drawn
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    piped = subprocess.run(
        [RODFEED, "fit", str(planned_teaching), "--method", "auto", "--out", str(tmp_path / "b")],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert piped.stderr == ""
    assert len(piped.stdout.splitlines()) == 1
    assert "cross-validation, fold" not in piped.stdout
