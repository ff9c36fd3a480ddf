"""The primary host application's STATE, as an edge node reads it (Sparkplug 3.0): pure.

A host keeps a retained JSON ``{"online": <bool>, "timestamp": <ms since the epoch>}`` on
``spBv1.0/STATE/<host_id>``; its will says ``"online": false`` with the timestamp of its
birth. `parse_state` reads one payload, or gives None for anything else: larger than
`MAX_STATE_BYTES`, not UTF-8 JSON, not an object, ``online`` not a boolean, ``timestamp``
not a whole number of 0..2⁶³-1 ms (a boolean is not one), more keys than a host has a
use for. Before 3.0, hosts said ``ONLINE``/``OFFLINE`` on ``STATE/<host_id>``: not read.

`HostWatch` follows the STATEs of one session: a STATE older than the last one taken is
ignored (an old session's will, delivered after the host's new birth, must not take the
node down), so is one that is no STATE; the rest say the host is online or offline.
The ordering is per session (`HostWatch` is made anew at each connect): the first STATE
of a session is the broker's retained one, the host's latest word, so a host whose clock
went back is believed again at the next session rather than never.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from enum import StrEnum

MAX_STATE_BYTES = 1024
_MAX_KEYS = 8
_MAX_TIMESTAMP_MS = 2**63 - 1


@dataclass(frozen=True)
class HostState:
    online: bool
    timestamp_ms: int


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not JSON")


def parse_state(raw: bytes) -> HostState | None:
    """The STATE `raw` holds, or None when it is none (see the module docstring)."""
    if len(raw) > MAX_STATE_BYTES:
        return None
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or len(data) > _MAX_KEYS:
        return None
    online, stamp = data.get("online"), data.get("timestamp")
    if not isinstance(online, bool):
        return None
    if not isinstance(stamp, int) or isinstance(stamp, bool):
        return None
    if not 0 <= stamp <= _MAX_TIMESTAMP_MS:
        return None
    return HostState(online, stamp)


class HostVerdict(StrEnum):
    IGNORED = "ignored"  # no STATE, or older than the last one
    ONLINE = "online"
    OFFLINE = "offline"


class HostWatch:
    """The primary host's state as one session's STATEs tell it."""

    def __init__(self) -> None:
        self.online = False
        self.last_ms: int | None = None
        self.ignored = 0

    def observe(self, raw: bytes) -> HostVerdict:
        state = parse_state(raw)
        if state is None or (self.last_ms is not None and state.timestamp_ms < self.last_ms):
            self.ignored += 1
            return HostVerdict.IGNORED
        self.last_ms = state.timestamp_ms
        self.online = state.online
        return HostVerdict.ONLINE if state.online else HostVerdict.OFFLINE
