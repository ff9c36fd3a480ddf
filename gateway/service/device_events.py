"""What CANopen device management (interfaces §9) tells the world: the events of an
emergency and of a node's identification, as (kind, fields) pairs. Pure: the gateway
publishes them (`gateway.telemetry.publish`).

    emergency             an EMCY raised (active) or reset (not active); `repeats`: the same
                          EMCYs counted, not announced, before it
    emergency-flood       a node's EMCYs became a flood (active), or it is over: `frames`
    two-senders           an encoder's TPDO looks like two senders (active), or is clean
    device-identified     the identity and errors read, the verdict, what was written and
                          read back
    device-mismatch       not the node configured: both device types and serials named;
                          it is not used
    device-config-failed  no SDO answer from a node heard on the bus, an answer that is
                          not CiA 301's, a write aborted or not read back as written, or a
                          value the object cannot hold; the node is used as it is (unless
                          a serial is expected of it)
    device-absent         a configured node never heard on the bus: identified when it
                          boots, not started before
    device-error          the node's error register is set (it will not start until that
                          clears), or it changed, read when the node stays pre-operational
"""

from __future__ import annotations

from typing import Any

from drivers.can.devices import DeviceErrors, VerdictKind, describe_abort, report_json
from drivers.can.reducer import DeviceErrorsRead, DeviceJudged
from drivers.can.watch import EmergencyFlood, EmergencyReceived, SendersDoubted

Event = tuple[str, dict[str, Any]]


def emergency_event(output: EmergencyReceived) -> Event:
    emcy = output.emergency
    return (
        "emergency",
        {
            "sensor": output.sensor,
            "node": emcy.node_id,
            "error_code": emcy.error_code,
            "error_register": emcy.error_register,
            "manufacturer_data": emcy.manufacturer_data.hex(),
            "active": not emcy.is_reset,
            "repeats": output.repeats,
        },
    )


def traffic_event(output: EmergencyFlood | SendersDoubted) -> Event:
    """What a node's own traffic says (`drivers.can.watch`): a flood, two senders."""
    if isinstance(output, EmergencyFlood):
        return (
            "emergency-flood",
            {
                "sensor": output.sensor,
                "node": output.node_id,
                "active": output.active,
                "frames": output.frames,
                "seconds": round(output.seconds, 3),
                "message": output.message,
            },
        )
    return (
        "two-senders",
        {
            "sensor": output.sensor,
            "node": output.node_id,
            "cob_id": output.cob_id,
            "active": output.active,
            "message": output.message,
        },
    )


def _errors_fields(sensor: str, node: int, errors: DeviceErrors) -> dict[str, Any]:
    return {
        "sensor": sensor,
        "node": node,
        **errors.as_json(),
        "message": f"{sensor} sensor: {errors.describe(node)}",
    }


def errors_event(output: DeviceErrorsRead) -> Event:
    """The errors of a node that stays pre-operational after its start, read again."""
    return ("device-error", _errors_fields(output.sensor, output.node_id, output.errors))


def _used(usable: bool, message: str) -> str:
    return "used as it is" if usable else "not used: " + message


# Longer than a screen: one branch per verdict of an identification, in the order their events
# are published; a table would hide that order.
def judged_events(output: DeviceJudged, expected_serial: int | None) -> list[Event]:
    """The events of one finished identification, in the order they are published."""
    report, verdict, sensor = output.report, output.verdict, output.sensor
    node = report.node_id
    events: list[Event] = []
    failure = report.failure
    if verdict.kind is VerdictKind.ABSENT:
        events.append(
            (
                "device-absent",
                {
                    "sensor": sensor,
                    "node": node,
                    "message": f"{sensor} sensor (node {node:#04x}): {verdict.message}",
                },
            )
        )
    elif failure is not None:
        events.append(
            (
                "device-config-failed",
                {
                    "sensor": sensor,
                    "node": node,
                    "object": failure.object,
                    "abort_code": failure.abort_code,
                    "abort": None
                    if failure.abort_code is None
                    else describe_abort(failure.abort_code),
                    "message": f"{failure.message}; {_used(verdict.usable, verdict.message)}",
                },
            )
        )
    elif report.identity is None:
        events.append(
            (
                "device-config-failed",
                {
                    "sensor": sensor,
                    "node": node,
                    "object": None,
                    "abort_code": None,
                    "message": f"no SDO answer ({report.unanswered}); "
                    + _used(verdict.usable, verdict.message),
                },
            )
        )
    else:
        events.append(
            (
                "device-identified",
                {"sensor": sensor, "verdict": verdict.kind.value, **report_json(report)},
            )
        )
        if verdict.kind in (VerdictKind.WRONG_DEVICE, VerdictKind.NOT_IDENTIFIED):
            events.append(
                (
                    "device-mismatch",
                    {
                        "sensor": sensor,
                        "node": node,
                        "expected_serial": expected_serial,
                        "found_serial": report.identity.serial_number,
                        "expected_device_type": report.expected_device_type,
                        "found_device_type": report.identity.device_type,
                        "message": f"{sensor} sensor (node {node:#04x}): {verdict.message}; "
                        "not used",
                    },
                )
            )
        if report.errors is not None and report.errors.active:
            events.append(("device-error", _errors_fields(sensor, node, report.errors)))
    for result in report.config_failures:
        events.append(
            (
                "device-config-failed",
                {
                    "sensor": sensor,
                    "node": node,
                    "object": result.write.object,
                    "key": result.write.key,
                    "wrote": result.write.value,
                    "read_back": result.read_back,
                    "abort_code": result.abort_code,
                    "abort": None
                    if result.abort_code is None
                    else describe_abort(result.abort_code),
                    "message": result.message,
                },
            )
        )
    for note in report.unwritable:
        events.append(
            (
                "device-config-failed",
                {
                    "sensor": sensor,
                    "node": node,
                    "object": None,
                    "abort_code": None,
                    "message": f"{note}; used as it is",
                },
            )
        )
    return events
