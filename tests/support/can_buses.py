"""The CAN buses the contract and end-to-end tests run on: python-can `virtual` here, and
SocketCAN vcan0 where it exists (inside user-mode Linux: tests/uml/run-vcan-tests.sh)."""

from __future__ import annotations

import itertools

import pytest

from drivers.can.vcan import vcan_available

VIRTUAL = pytest.param("virtual", id="virtual")
VCAN0 = pytest.param(
    "socketcan",
    id="socketcan-vcan0",
    marks=[
        pytest.mark.vcan,
        pytest.mark.skipif(
            not vcan_available("vcan0"),
            reason="no vcan0 here; tests/uml/run-vcan-tests.sh runs these in user-mode Linux",
        ),
    ],
)
INTERFACES = [VIRTUAL, VCAN0]

_channels = itertools.count()


def channel_for(interface: str, prefix: str) -> str:
    """vcan0 on SocketCAN; a channel of its own on `virtual`, so that no test hears
    another's frames."""
    return "vcan0" if interface == "socketcan" else f"{prefix}-{next(_channels)}"
