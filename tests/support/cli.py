"""The command line as a user runs it: the installed `rodfeed` script, in a process of its own.

`rodfeed(*args)` runs it (without the caller's RODFEED_ environment) and, unless told
otherwise, asserts it exited 0; `lines(result)` reads its JSON lines; `at(h, t, a)` gives
one query's options. `RODFEED` is the script's path, for the tests that start it as a
longer-lived process (the daemon, the fake robot, the dashboard).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

RODFEED = shutil.which("rodfeed", path=str(Path(sys.executable).parent)) or "rodfeed"


def rodfeed(
    *args: str | Path,
    check: bool = True,
    timeout: float = 60,
    env: dict[str, str] | None = None,
) -> subprocess.CompletedProcess[str]:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    result = subprocess.run(
        [RODFEED, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=environ | (env or {}),
        check=False,
    )
    if check:
        assert result.returncode == 0, result.stderr
    return result


def lines(result: subprocess.CompletedProcess[str]) -> list[dict]:  # type: ignore[type-arg]
    return [json.loads(line) for line in result.stdout.splitlines()]


def at(height: str, translation: str, angle: str) -> list[str]:
    """One query's options: `--height H --translation T --angle A`."""
    return ["--height", height, "--translation", translation, "--angle", angle]


INTERIOR = at("183.03", "280.51", "17.05")  # the interior query of the paper's worked example
