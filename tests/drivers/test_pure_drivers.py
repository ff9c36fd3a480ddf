"""The pure driver modules stay pure: the CAN framing and the simulated rig's traffic
generator load no event loop, no python-can and no canopen (the live rig, the port and
the log reader are the modules that do); nor do the Sparkplug payloads and STATE
(the session, `drivers.sparkplug.edge`, does)."""

from __future__ import annotations

import subprocess
import sys

import pytest

PURE = (
    "drivers.can.frames",
    "drivers.can.canopen_frames",
    "drivers.can.plc_frames",
    "drivers.can.error_frames",
    "drivers.can.events",
    "drivers.sim.traffic",
    "drivers.sparkplug.topics",
    "drivers.sparkplug.payloads",
    "drivers.sparkplug.host",
)


@pytest.mark.parametrize("module", PURE)
def test_a_pure_module_loads_no_event_loop_and_no_bus_library(module: str) -> None:
    probe = (
        f"import sys, {module}\n"
        "print(' '.join(m for m in ('asyncio', 'can', 'canopen') if m in sys.modules))\n"
    )
    loaded = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True
    ).stdout.split()
    assert loaded == [], f"{module} loads {loaded}"
