"""What the gateway's messages mean, in words an operator reads (pure).

`reason_words` says why a feed was refused from its reason (interfaces §4's codes, by
name or number); `describe_event` makes one line of any event on ``rodfeed/<rig>/events``.
Unknown kinds and fields are shown as they come, never dropped: the gateway may say more
than this module knows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, TypeGuard

# The refusals of the PLC answer (drivers.can.plc_frames.Outcome), by their JSON names.
REASONS: dict[str, str] = {
    "sensor_stale": "a sensor is stale or not healthy",
    # Also 0x81 on the wire: an encoder reports an active EMCY (its health is `emergency`).
    "sensor_emergency": "a sensor reports an emergency",
    "out_of_range": "the rig is outside the working range",
    "robot_not_ready": "the robot is not ready",
    "no_compensation": "no usable compensation for this position",
    "implausible": "a sensor reading is implausible",
    "robot_timeout": "the robot did not answer or arrive in time",
    "aborted": "aborted",
    "busy": "the gateway is busy: too many requests waiting",
}
REASON_CODES: dict[int, str] = {
    0x81: "sensor_stale",
    0x82: "out_of_range",
    0x83: "robot_not_ready",
    0x84: "no_compensation",
    0x85: "implausible",
    0x86: "robot_timeout",
    0x87: "aborted",
    0x88: "busy",
}
# The steps of a feed that went well (outcome names of `state.last_feed` too).
STEPS: dict[str, str] = {
    "requested": "requested",
    "target_sent": "target sent to the robot",
    "sent": "target sent to the robot",
    "accepted": "accepted by the robot",
    "placed": "placed",
}
FEED_EVENTS = frozenset({"requested", "sent", "accepted", "placed", "refused"})
TAUGHT_EVENTS = frozenset({"taught", "teaching"})
# Events whose `message` says it all, in the gateway's words.
MESSAGE_EVENTS = frozenset(
    {
        "device-absent",
        "device-config-failed",
        "device-error",
        "device-mismatch",
        "emergency-flood",
        "teach-refused",
        "two-senders",
    }
)
_SHOWN_FIELDS = 4


def reason_name(reason: object, name: object = None) -> str | None:
    """The reason's name from a name or a code (0x81…)."""
    if isinstance(name, str) and name:
        return name
    if isinstance(reason, str):
        return reason
    if isinstance(reason, int) and not isinstance(reason, bool):
        return REASON_CODES.get(reason)
    return None


def reason_words(reason: object, name: object = None, message: object = None) -> str:
    """Why a feed was refused: the reason in words, then the gateway's own message."""
    key = reason_name(reason, name)
    words = REASONS.get(key or "", key.replace("_", " ") if key else "refused")
    if isinstance(message, str) and message and message.lower() != words.lower():
        return f"{words}: {message}"
    return words


def number(value: object, digits: int = 1) -> str:
    return f"{value:.{digits}f}" if _finite(value) else "?"


def feed_name(fields: Mapping[str, Any]) -> str:
    command = fields.get("command") or "request"
    sequence = fields.get("sequence")
    text = str(command) + (f" #{sequence}" if sequence is not None else "")
    rod = fields.get("rod")
    return text + (f" (rod {rod})" if rod is not None else "")


def _finite(value: object) -> TypeGuard[int | float]:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def sensor_values(fields: Mapping[str, Any]) -> dict[str, float] | None:
    """H, L, θ of a taught pose, wherever the event carries them."""
    for source in (fields.get("sensors"), fields.get("query"), fields):
        if not isinstance(source, Mapping):
            continue
        found: dict[str, float] = {}
        for key, names in (
            ("height_mm", ("height_mm", "height", "lift_mm", "lift")),
            ("translation_mm", ("translation_mm", "translation")),
            ("angle_deg", ("angle_deg", "angle")),
        ):
            for name in names:
                value = source.get(name)
                if isinstance(value, Mapping):
                    value = next(
                        (v for k, v in value.items() if k == "value" or k.startswith("value_")),
                        None,
                    )
                if _finite(value):
                    found[key] = float(value)
                    break
        if {"height_mm", "angle_deg"} <= found.keys():
            return found
    return None


def _fields_text(fields: Mapping[str, Any]) -> str:
    shown = [
        f"{k}={v}"
        for k, v in fields.items()
        if k not in {"event", "seq", "time"} and not isinstance(v, dict | list)
    ]
    return ", ".join(shown[:_SHOWN_FIELDS])


def describe_event(fields: Mapping[str, Any]) -> str:
    """One line for the event log."""
    kind = str(fields.get("event", "event"))
    if kind == "requested":
        return f"{feed_name(fields)} requested by {fields.get('source', '?')}"
    if kind in {"sent", "accepted", "placed"}:
        return f"{feed_name(fields)}: {STEPS[kind]}"
    if kind == "refused":
        why = reason_words(fields.get("reason"), fields.get("reason_name"), fields.get("message"))
        return f"{feed_name(fields)} refused: {why}"
    if kind == "state":
        reasons = fields.get("why") or []
        if not isinstance(reasons, list):
            reasons = [reasons]
        because = f" ({'; '.join(map(str, reasons))})" if reasons else ""
        return f"state {fields.get('previous', '?')} → {fields.get('state', '?')}{because}"
    if kind in TAUGHT_EVENTS:
        values = sensor_values(fields)
        label = fields.get("label")
        at = (
            f" at H {number(values['height_mm'])} mm, θ {number(values['angle_deg'])}°"
            if values
            else ""
        )
        return f"pose taught{at}" + (f" ({label})" if label else "")
    if kind == "abort":
        return f"abort from {fields.get('source', '?')}"
    if kind == "fault":
        return f"fault ({fields.get('what', '?')}): {fields.get('message', '')}"
    if kind == "robot":
        if fields.get("connected") is False:
            return "robot link lost"
        not_ready = fields.get("not_ready")
        return f"robot not ready: {not_ready}" if not_ready else "robot ready"
    if kind == "zeroed":
        return f"{fields.get('sensor', '?')} zeroed"
    if (kind in MESSAGE_EVENTS or kind.endswith("warning")) and "message" in fields:
        return f"{kind.replace('-', ' ')}: {fields['message']}"
    rest = _fields_text(fields)
    return kind.replace("-", " ") + (f": {rest}" if rest else "")
