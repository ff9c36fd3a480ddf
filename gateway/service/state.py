"""The gateway's state and why, as pure functions of what it knows (no links, no clock).

    starting → ready ⇄ feeding
                ↘ degraded (something a feed needs is missing)
    fault (the CAN link failed: the service exits and systemd restarts it), stopping

`derive_state(conditions)` gives the state and, when it is not `ready` or `feeding`,
the reasons (what the retained `state` topic, the systemd STATUS= line and the
dashboards say). `state_document` builds the JSON of the retained `state` topic, at full
precision (`gateway.telemetry.publish` rounds what it publishes); a sensor's corrected value is
``value_mm`` or ``value_deg``, by its unit.

The document's JSON is at most `MAX_STATE_BYTES`, whatever the files, the devices and
the links hold, by construction: each part is fitted to a budget of its own
(`BUDGETS`, `gateway.service.bounded.fit`: long text ends in ``…``, long lists end early), so
that the state, the reasons and the robot's e-stop always fit, and the teaching summary
comes fitted by its maker (`gateway.service.taught.TEACHING_BYTES`). A dashboard drops a
message over 256 KiB: one that did would keep showing the last state it took.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.can.encoders import SensorSnapshot
from drivers.efort.telegram import RobotStatus
from gateway.service.bounded import fit, json_size
from gateway.service.taught import TEACHING_BYTES
from gateway.shared.rig_values import GatewayState, value_key

MAX_STATE_BYTES = 128 * 1024
"""The most the `state` document's JSON takes: half what a dashboard takes in."""
# The budget of each part, in bytes of JSON; an `extra` part not named here shares
# OTHER_EXTRA_BYTES with the others like it (their number is the code's, not the data's).
BUDGETS: dict[str, int] = {
    "state": 64,
    "why": 8 * 1024,
    "time": 64,
    "sensors": 3 * 2 * 1024,
    "robot": 2 * 1024,
    "can": 2 * 1024,
    "model": 4 * 1024,
    "warnings": 4 * 1024,
    "last_feed": 4 * 1024,
    "version": 128,
    "mqtt": 2 * 1024,
    "teaching": TEACHING_BYTES,
}
OTHER_EXTRA_BYTES = 4 * 1024
SENSOR_BYTES = 2 * 1024
# All but the teaching summary: what fits in this as it is needs no part cut.
REST_BYTES = sum(b for k, b in BUDGETS.items() if k != "teaching") + OTHER_EXTRA_BYTES


@dataclass(frozen=True)
class Conditions:
    """Everything the state depends on, at one moment."""

    started: bool = True
    stopping: bool = False
    can_failure: str | None = None
    bus_off: bool = False
    feeding: bool = False
    sensors: str | None = None  # why the sensors cannot be used, or None
    robot: str | None = None  # why the robot must not move, or None
    model: str | None = None  # why there is no compensation, or None
    calibration: tuple[str, ...] = ()  # zero points that block feeds
    handshake: str | None = None  # an unacknowledged target still held


def derive_state(c: Conditions) -> tuple[GatewayState, tuple[str, ...]]:
    """The state, and the reasons it is not ready (empty when ready or feeding)."""
    if c.stopping:
        return GatewayState.STOPPING, ("stopping",)
    if c.can_failure is not None:
        return GatewayState.FAULT, (f"CAN link failed: {c.can_failure}",)
    if c.bus_off:
        return GatewayState.FAULT, ("CAN controller is bus-off",)
    if not c.started:
        return GatewayState.STARTING, ("starting",)
    if c.feeding:
        return GatewayState.FEEDING, ()
    reasons = tuple(
        r for r in (c.sensors, c.robot, c.model, *c.calibration, c.handshake) if r is not None
    )
    if reasons:
        return GatewayState.DEGRADED, reasons
    return GatewayState.READY, ()


@dataclass(frozen=True)
class RobotView:
    connected: bool
    status: RobotStatus | None
    not_ready: str | None


@dataclass(frozen=True)
class StateView:
    """What the `state` document shows, gathered by the gateway."""

    state: GatewayState
    why: tuple[str, ...]
    time: str
    snapshot: SensorSnapshot
    zeroed_at: Mapping[str, str]
    robot: RobotView
    can: Mapping[str, Any]
    model: Mapping[str, Any] | None
    warnings: Mapping[str, str]
    last_feed: Mapping[str, Any] | None
    extra: Mapping[str, Any] = field(default_factory=dict)


def _fitted(document: dict[str, Any]) -> dict[str, Any]:
    rest = {k: v for k, v in document.items() if k != "teaching"}
    if fit(rest, REST_BYTES) is rest:  # the common case: all of it fits as it is
        if "teaching" not in document:
            return document
        teaching = fit(document["teaching"], BUDGETS["teaching"])
        return document if teaching is document["teaching"] else {**rest, "teaching": teaching}
    out: dict[str, Any] = {}
    others = OTHER_EXTRA_BYTES
    for key, value in document.items():
        if key == "sensors":
            out[key] = {
                name: fit(reading, SENSOR_BYTES, text_bytes=512) for name, reading in value.items()
            }
        elif key in BUDGETS:
            out[key] = fit(value, BUDGETS[key])
        else:
            out[key] = fit(value, min(others, BUDGETS["mqtt"]))
            others -= json_size(key) + 2 + json_size(out[key])
    return out


def state_document(view: StateView) -> dict[str, Any]:
    """The retained `state`; its JSON at most `MAX_STATE_BYTES` (see the module)."""
    return _fitted(_document(view))


def _document(view: StateView) -> dict[str, Any]:
    status = view.robot.status
    return {
        "state": view.state.value,
        "why": list(view.why),
        "time": view.time,
        "sensors": {
            r.name: {
                "count": r.count,
                value_key(r.name): r.value,
                "age_ms": r.age_ms,
                "health": r.health.value,
                "detail": r.detail,
                "zeroed_at": view.zeroed_at.get(r.name),
                # What CANopen device management read of the node (interfaces §9).
                "identity": None if r.identity is None else r.identity.as_json(),
                "emergency": None
                if r.emergency is None
                else {"error_code": r.emergency[0], "error_register": r.emergency[1]},
            }
            for r in view.snapshot.readings
        },
        "robot": {
            "connected": view.robot.connected,
            # What the robot's readiness is for every face (gateway.shared.rig_values).
            "ready": view.robot.connected and view.robot.not_ready is None,
            "mode": None if status is None else status.mode.name.lower(),
            "servo": None if status is None else status.servo_enabled,
            "estop": None if status is None else not status.estop_clear,
            "alarm": None if status is None else status.alarm_active,
            "not_ready": view.robot.not_ready,
        },
        "can": dict(view.can),
        "model": None if view.model is None else dict(view.model),
        "warnings": dict(view.warnings),
        "last_feed": None if view.last_feed is None else dict(view.last_feed),
        **view.extra,
    }
