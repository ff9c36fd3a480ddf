"""What the dashboard's tests share: an operator's password and its hash (cheap to check:
a test of the format, not of the cost), and a progress message of the commissioning guide
as `rodfeed commission` retains it."""

from __future__ import annotations

import json
from typing import Any

from gateway.dashboard import auth

FAST = {"n": 2**4, "r": 8, "p": 1}  # a cheap hash for tests of the format, not the cost
PASSWORD = "correct horse battery"
HASH = auth.hash_password(PASSWORD, **FAST)


def guide(k: int, n: int, at: tuple[float, float, float], **more: Any) -> bytes:
    """A progress message as `rodfeed commission` retains it (gateway/commissioning/session.py)."""
    pose = dict(zip(("height_mm", "translation_mm", "angle_deg"), at, strict=True))
    body = {
        "plan_id": "3fa2c1d0",
        "plan": "plan.csv",
        "n": n,
        "k": k,
        "phase": "teaching",
        "next": {"index": k + 1, "label": f"plan-3fa2c1d0-{k + 1}", "kind": "teach", **pose},
        "within_tolerance": False,
        "tolerance": {"height_mm": 1.0, "translation_mm": 1.0, "angle_deg": 0.2},
        "auto": False,
        "verdict": None,
        **more,
    }
    return json.dumps(body).encode()
