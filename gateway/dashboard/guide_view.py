"""The commissioning guide's progress, as the page shows it (pure).

`commissioning_view` reads the retained ``rodfeed/<rig>/commissioning`` payload of
`rodfeed commission` (gateway/commissioning/session.py: plan_id, n, k, next, distance,
within_tolerance, phase, message, verdict, …; also the names N and next_pose).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gateway.dashboard import words
from gateway.dashboard.fields import finite, first, integer, mapping, text


def commissioning_view(body: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The guide's progress for the page (`gateway.commissioning.session`'s retained payload:
    plan_id, n, k, next, distance, within_tolerance, phase, message, verdict, …, and
    the older names N, next_pose); None when there is no guide."""
    if body is None:
        return None
    nxt = mapping(first(body, "next", "next_pose"))
    distance = first(body, "distance")
    verdict = first(body, "verdict")
    tolerance = mapping(body.get("tolerance"))
    plan_id, plan = text(body.get("plan_id")), text(body.get("plan"))
    known = {
        "plan_id", "plan", "N", "n", "k", "next", "next_pose", "distance",
        "within_tolerance", "phase", "verdict", "time", "tolerance", "message", "auto",
        "still_s", "taught", "to_teach", "kept_back",
    }  # fmt: skip
    return {
        "plan": " ".join(x for x in (plan, f"({plan_id})" if plan and plan_id else plan_id) if x)
        or None,
        "n": integer(first(body, "n", "N")),
        "k": integer(body.get("k")),
        "taught": integer(body.get("taught")),
        "to_teach": integer(body.get("to_teach")),
        "kept_back": integer(body.get("kept_back")),
        "next": None if nxt is None else words.sensor_values(nxt),
        "next_label": None if nxt is None else text(nxt.get("label")),
        "next_kind": None if nxt is None else text(nxt.get("kind")),
        "distance": dict(distance) if isinstance(distance, Mapping) else finite(distance),
        "within_tolerance": body.get("within_tolerance") is True,
        "still_s": finite(body.get("still_s")),
        "tolerance": None if tolerance is None else dict(tolerance),
        "auto": body.get("auto") is True,
        "phase": text(body.get("phase")),
        "message": text(body.get("message")),
        "verdict": verdict if isinstance(verdict, Mapping | str) else None,
        "time": text(body.get("time")),
        "more": {
            k: v for k, v in body.items() if k not in known and not isinstance(v, dict | list)
        },
    }
