"""Where the tests find the repository and the data committed for them (tests/fixtures)."""

from __future__ import annotations

from pathlib import Path

# The repository's root: tests/support/paths.py is two folders below it.
ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
# The simulated rig's recorded CAN logs, each with its expected outcomes (README.md there).
CAN_LOGS = FIXTURES / "can"
# The paper's Table 4: the 16 poses taught on the boundary lines of one sector.
PAPER_TABLE4 = FIXTURES / "paper-table4-taught.csv"
