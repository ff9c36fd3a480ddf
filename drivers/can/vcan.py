"""Is a real SocketCAN virtual interface usable here? (tests marked `vcan` ask this).

The development and CI kernels have no CAN at all; `tests/uml/run-vcan-tests.sh` boots
a user-mode Linux kernel that has it and runs those tests inside.
"""

from __future__ import annotations

import socket
from pathlib import Path

DEFAULT_VCAN_CHANNEL = "vcan0"


def vcan_available(channel: str = DEFAULT_VCAN_CHANNEL) -> bool:
    """True when `channel` exists, is up and a raw CAN socket binds to it."""
    operstate = Path("/sys/class/net") / channel / "operstate"
    if not operstate.exists():
        return False
    # A vcan that is down reads "down"; one that is up reads "unknown" (no carrier).
    if operstate.read_text().strip() == "down":
        return False
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False
    try:
        with socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError:
        return False
    return True
