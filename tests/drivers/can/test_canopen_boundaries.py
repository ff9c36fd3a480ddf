"""The CANopen boundary of the gateway against nodes that do not behave: SDO answers of
the wrong size, transfers that never end, a node that stays pre-operational on its error
register, another device type, a node not on the bus yet, NMT starts to nodes that were
never heard of. The gateway runs against the simulated rig on python-can `virtual` (and
SocketCAN vcan0 in user-mode Linux); a hostile node (tests/support/hostile_node.py) answers one
node's SDO requests with hand-made frames while the rig's own node on that id keeps
quiet on SDO.
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import Any

import pytest

from config import RodfeedConfig
from drivers.can.encoders import SensorHealth, SensorReading
from drivers.can.master import CanopenMaster
from drivers.sim.faults import DelaySdo, PreOperationalDrop
from tests.support.can_buses import INTERFACES, channel_for
from tests.support.canopen_tap import ANGLE, LIFT, TRANSLATION, BusTap
from tests.support.gateway_harness import System, running_system, wait_for
from tests.support.hostile_node import HostileNode, endless_segments, expedited, one_byte_answer

# The rig's own lift node answers SDO a minute late: as good as never (DelaySdo's most).
QUIET_LIFT = DelaySdo("lift", 60.0)


def _channel(interface: str) -> str:
    return channel_for(interface, "canopen-bounds")


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_one_byte_answer_to_an_unsigned32_read_never_stops_the_gateway(
    tmp_path: Path, model: Path, interface: str
) -> None:
    """The attack pass's node answers the 4-byte device type with 1 byte: canopen raised
    ObjectDictionaryError out of the device task and `rodfeed run` exited 1. Now that
    node gets `device-config-failed`, the others are identified and served, and the
    gateway runs on."""
    channel = _channel(interface)

    async with (
        HostileNode(interface, channel, LIFT, {(0x1000, 0): one_byte_answer}),
        running_system(
            tmp_path,
            model=model,
            interface=interface,
            channel=channel,
            wait_ready=False,
            rig_commands=[QUIET_LIFT],
        ) as system,
    ):
        await wait_for(
            lambda: (
                any(e["sensor"] == "lift" for e in system.events_of("device-config-failed"))
                or (system.gateway_task is not None and system.gateway_task.done())
            ),
            5.0,
            "the lift node's report",
        )
        assert system.gateway_task is not None
        assert not system.gateway_task.done(), system.gateway_task
        (failed,) = [e for e in system.events_of("device-config-failed") if e["sensor"] == "lift"]
        assert failed["object"] == "0x1000"
        assert "1 byte" in failed["message"]
        await wait_for(
            lambda: (
                {e["sensor"] for e in system.events_of("device-identified")}
                == {"translation", "angle"}
            ),
            5.0,
            "the others identified",
        )
        # Used as it is (no serial configured), the others served: a feed is placed.
        await wait_for(
            lambda: (
                system.gateway.tracker.snapshot(time.monotonic()).all_ok
                and system.gateway.links.status.connected
            ),
            5.0,
            "sensors and robot",
        )
        assert await system.feed() == [0x00, 0x01, 0x02]
        assert not system.gateway_task.done()


@pytest.mark.parametrize("interface", INTERFACES)
async def test_an_endless_segmented_upload_ends_at_its_bound_with_an_abort(
    tmp_path: Path, model: Path, interface: str
) -> None:
    """The node answers the device type segmented, 7 bytes a segment, toggles right,
    never the last: `can.sdo_timeout_ms` bounded each segment and the upload went on for
    ever. Now it is aborted towards the node (CiA 301, the object named) once it carries
    more than any object rodfeed reads, and the node gets `device-config-failed`."""
    channel = _channel(interface)

    async with (
        HostileNode(interface, channel, LIFT, {(0x1000, 0): endless_segments}) as node,
        running_system(
            tmp_path,
            model=model,
            interface=interface,
            channel=channel,
            wait_ready=False,
            rig_commands=[QUIET_LIFT],
        ) as system,
    ):
        await wait_for(lambda: bool(_lift_events(system, "device-config-failed")), 5.0)
        (failed,) = _lift_events(system, "device-config-failed")
        assert (failed["object"], failed["abort_code"]) == ("0x1000", 0x0607_0012)
        assert "more than 8 bytes" in failed["message"]
        await wait_for(lambda: bool(node.sent_aborts()), 1.0, "the abort on the bus")
        assert node.sent_aborts() == [(0x1000, 0, 0x0607_0012)]
        segments = [data for _, data in node.requests if data[0] & 0xE0 == 0x60]
        assert len(segments) == 2
        # Nothing more is asked of that node (until it is next identified).
        asked = len(node.requests)
        await asyncio.sleep(0.5)
        assert len(node.requests) == asked
        assert system.gateway_task is not None
        assert not system.gateway_task.done()


def _lift_events(system: System, kind: str) -> list[dict[str, Any]]:
    return [e for e in system.events_of(kind) if e["sensor"] == "lift"]


def _reading(system: System, name: str) -> SensorReading:
    reading: SensorReading = getattr(system.gateway.tracker.snapshot(time.monotonic()), name)
    return reading


# What the lift node says of itself, as the hostile node answers it.
ERROR_REGISTER_SET = {
    (0x1001, 0): lambda request: [expedited(0x1001, 0, b"\x01")],
    (0x1003, 0): lambda request: [expedited(0x1003, 0, b"\x01")],
    (0x1003, 1): lambda request: [expedited(0x1003, 1, (0x5000).to_bytes(4, "little"))],
}
STAYS = (
    "node 0x11 reports error register 0x01 (generic error), newest error code 0x5000: "
    "it will not start until that clears"
)


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_node_that_will_not_start_says_its_error_register(
    tmp_path: Path, model: Path, interface: str
) -> None:
    """The node's boot EMCY was missed (the gateway started after it), its error register
    is set and it ignores every NMT start, as CANopenNode does: health said only
    "heartbeat says pre_operational". Now 0x1001 and 0x1003 are read and said in the
    health, the state, the refusal and an event."""
    channel = _channel(interface)

    async with (
        HostileNode(interface, channel, LIFT, ERROR_REGISTER_SET),
        running_system(
            tmp_path,
            model=model,
            interface=interface,
            channel=channel,
            wait_ready=False,
            rig_commands=[QUIET_LIFT],
            # Pre-operational from the start, and deaf to every NMT start.
            rig_faults=[PreOperationalDrop("lift", at_s=0.01, restart_s=3600.0)],
        ) as system,
    ):
        await wait_for(
            lambda: (
                _reading(system, "lift").health is SensorHealth.NOT_OPERATIONAL
                and STAYS in _reading(system, "lift").detail
            ),
            5.0,
            "the lift sensor's health naming its error register",
        )
        assert _reading(system, "lift").detail.startswith("heartbeat says pre_operational")
        (error,) = _lift_events(system, "device-error")
        assert (error["error_register"], error["error_field"]) == (0x01, [0x5000])
        assert STAYS in error["message"]
        state = system.gateway.state_json()
        assert STAYS in state["sensors"]["lift"]["detail"]
        assert any(STAYS in why for why in state["why"])
        await wait_for(lambda: system.gateway.links.status.connected, 5.0, "robot")
        assert await system.feed() == [0x81]
        assert STAYS in system.gateway.history[-1].message


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_device_of_another_profile_is_a_wrong_device(
    tmp_path: Path, model: Path, interface: str
) -> None:
    """Device type 0x1000 was read and never compared with the EDS: any device at that
    id was used. A CiA 410 inclinometer on the lift encoder's id is now `wrong_device`,
    refused 0x81 naming both device types, `device-mismatch`, and never started."""
    channel = _channel(interface)
    inclinometer = (0x0002_019A).to_bytes(4, "little")  # CiA 410, 2 axes

    async with (
        BusTap(interface, channel) as tap,
        HostileNode(
            interface,
            channel,
            LIFT,
            {(0x1000, 0): lambda request: [expedited(0x1000, 0, inclinometer)]},
        ),
        running_system(
            tmp_path,
            model=model,
            interface=interface,
            channel=channel,
            wait_ready=False,
            rig_commands=[QUIET_LIFT],
        ) as system,
    ):
        await wait_for(lambda: bool(_lift_events(system, "device-mismatch")), 5.0)
        (mismatch,) = _lift_events(system, "device-mismatch")
        assert mismatch["expected_device_type"] == 0x0008_0196
        assert mismatch["found_device_type"] == 0x0002_019A
        wrong = (
            "wrong device: expected device type 0x00080196 (CiA 406 profile), "
            "found 0x0002019a (CiA 410 profile)"
        )
        assert wrong in mismatch["message"]
        assert _reading(system, "lift").health is SensorHealth.WRONG_DEVICE
        await wait_for(
            lambda: (
                _reading(system, "translation").health is SensorHealth.OK
                and system.gateway.links.status.connected
            ),
            5.0,
            "the others",
        )
        assert await system.feed() == [0x81]
        assert wrong in system.gateway.history[-1].message
        assert tap.nmt_start_s(LIFT) == []
        assert system.gateway.state_json()["sensors"]["lift"]["health"] == "wrong_device"


def _elsewhere(config: RodfeedConfig) -> RodfeedConfig:
    """The rig with its translation and angle encoders on other ids: the gateway's 0x12
    and 0x13 are configured and never on the bus."""
    sensors = config.sensors.model_copy(
        update={
            "translation": config.sensors.translation.model_copy(update={"node_id": 0x22}),
            "angle": config.sensors.angle.model_copy(update={"node_id": 0x23}),
        }
    )
    return config.model_copy(update={"sensors": sensors})


@pytest.mark.parametrize("interface", INTERFACES)
async def test_no_nmt_start_goes_to_a_node_never_heard_of_and_each_start_is_logged(
    tmp_path: Path, model: Path, interface: str, caplog: pytest.LogCaptureFixture
) -> None:
    """97 NMT frames went out, some to 0x12/0x13 that never existed, none logged even at
    debug. Now a start goes only to a configured node heard on the bus, never to node 0,
    and each is logged with its reason."""
    channel = _channel(interface)
    caplog.set_level(logging.DEBUG, logger="rodfeed.gateway")

    async with (
        BusTap(interface, channel) as tap,
        running_system(
            tmp_path,
            model=model,
            interface=interface,
            channel=channel,
            wait_ready=False,
            rig_config=_elsewhere,
        ) as system,
    ):
        await wait_for(lambda: _reading(system, "lift").health is SensorHealth.OK, 5.0)
        await asyncio.sleep(3.0)  # the NMT poll runs every 0.5 s
        assert not system.gateway_task.done()  # type: ignore[union-attr]
    starts = [frame.data for _, frame in tap.frames if frame.arbitration_id == 0x000]
    assert starts, "the lift node was started"
    assert {data[1] for data in starts} == {LIFT}  # never 0x12, 0x13 nor 0 (all)
    logged = [r.getMessage() for r in caplog.records if r.name == "rodfeed.gateway"]
    assert "NMT start of node 0x11: identified" in logged
    assert len([m for m in logged if m.startswith("NMT start of node")]) == len(starts)


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_node_not_on_the_bus_yet_says_so_and_canopen_logs_no_error(
    tmp_path: Path, model: Path, interface: str, caplog: pytest.LogCaptureFixture
) -> None:
    """A node not powered yet read "device-config-failed … no SDO answer … used as it
    is", and canopen logged "ERROR canopen.sdo.client: Transfer aborted by client with
    code 0x05040000" for each. Now: not on the bus yet, identified when it boots; no
    third-party warning or error for it (nor any line of canopen's SDO client)."""
    channel = _channel(interface)
    caplog.set_level(logging.INFO)

    async with running_system(
        tmp_path,
        model=model,
        interface=interface,
        channel=channel,
        wait_ready=False,
        rig_config=_elsewhere,
    ) as system:
        await wait_for(lambda: len(system.events_of("device-absent")) == 2, 5.0, "absent")
        absent = {e["sensor"]: e for e in system.events_of("device-absent")}
        assert set(absent) == {"translation", "angle"}
        for name, node in (("translation", TRANSLATION), ("angle", ANGLE)):
            message = absent[name]["message"]
            assert f"{name} sensor (node {node:#04x}): not on the bus yet" in message
            assert "it will be identified when it boots" in message
            assert "not on the bus yet" in _reading(system, name).detail
        assert not system.events_of("device-config-failed")
        await wait_for(lambda: system.gateway.links.status.connected, 5.0, "robot")
        assert await system.feed() == [0x81]
        assert "it will be identified when it boots" in system.gateway.history[-1].message
    # (The simulated rig's own SDO servers, canopen's too, log each upload at INFO.)
    third_party = [
        f"{r.levelname} {r.name}: {r.getMessage()}"
        for r in caplog.records
        if r.name.startswith("canopen")
        and (r.levelno >= logging.WARNING or r.name == "canopen.sdo.client")
    ]
    assert third_party == []


async def test_an_exception_in_one_identification_never_ends_the_device_task(
    tmp_path: Path, model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Defence in depth: an identification that raises all the same (a bug) is a `fault`
    event with the exception named; the node is judged as not identified, the others
    are served, the service runs on."""
    identify = CanopenMaster._identify_blocking

    def broken(self: CanopenMaster, plan: Any) -> Any:
        if plan.node_id == LIFT:
            raise RuntimeError("a bug in the identification")
        return identify(self, plan)

    monkeypatch.setattr(CanopenMaster, "_identify_blocking", broken)

    async with running_system(tmp_path, model=model, wait_ready=False) as system:
        await wait_for(
            lambda: (
                bool(system.events_of("fault"))
                or (system.gateway_task is not None and system.gateway_task.done())
            ),
            5.0,
            "the fault",
        )
        assert system.gateway_task is not None
        assert not system.gateway_task.done(), system.gateway_task
        fault = system.events_of("fault")[0]
        assert fault["what"] == "can-devices"
        assert "RuntimeError: a bug in the identification" in fault["message"]
        await wait_for(
            lambda: (
                system.gateway.tracker.snapshot(time.monotonic()).all_ok
                and system.gateway.links.status.connected
            ),
            5.0,
            "sensors and robot",
        )
        assert await system.feed() == [0x00, 0x01, 0x02]
