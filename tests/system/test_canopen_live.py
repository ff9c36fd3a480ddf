"""CANopen device management (interfaces §9) live, end to end: the gateway against the
simulated rig's encoders as real CANopen slaves (canopen's LocalNode on the shipped
EDS), on python-can `virtual` here and on SocketCAN vcan0 in user-mode Linux
(tests/uml/run-vcan-tests.sh). The pure parts (EDS, framing, the reducer's cycle) are
tests/drivers/can/test_canopen_devices.py.

What each part of §9 is shown by:

* identity read, configuration written and read back (visible on the bus), NMT start,
  feeds served: `test_a_node_is_identified_configured_started_and_served`;
* a swapped node → 0x81 naming both serials, event `device-mismatch`:
  `test_a_swapped_node_is_refused_naming_both_serials`;
* an EMCY → `emergency`, 0x81 until the reset: `test_an_emergency_refuses_until_reset`;
* an abort → `device-config-failed` with the code, used as it is:
  `test_an_aborted_write_is_reported_and_the_node_used_as_it_is`;
* a feed during a transfer answered at once: `test_a_feed_during_an_sdo_transfer_...`;
* identity in `state` and with each zeroing, another serial than at the last zeroing
  refused until zeroed: `test_zeroing_records_the_identity_and_a_new_serial_blocks`.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import pytest

from drivers.can.devices import (
    ABORT_TIMED_OUT,
)
from drivers.can.encoders import SensorHealth
from drivers.sim.faults import (
    AbortWrites,
    ClearEmergency,
    DelaySdo,
    RaiseEmergency,
    SwapNode,
)
from tests.support.can_buses import INTERFACES, channel_for
from tests.support.canopen_tap import (
    ANGLE,
    SERIAL_CONFIG,
    SERIALS,
    BusTap,
    assert_configured_then_started,
)
from tests.support.gateway_harness import System, finished, running_system, wait_for


def _channel(interface: str) -> str:
    return channel_for(interface, "canopen")


# ----------------------------------------------------------------- live, end to end


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_node_is_identified_configured_started_and_served(
    tmp_path: Path, model: Path, interface: str
) -> None:
    channel = _channel(interface)
    extra = SERIAL_CONFIG + "heartbeat_ms = 150\n"  # for the angle sensor

    async with (
        BusTap(interface, channel) as tap,
        running_system(
            tmp_path, model=model, interface=interface, channel=channel, extra_config=extra
        ) as system,
    ):
        assert await system.feed() == [0x00, 0x01, 0x02]
        identified = system.events_of("device-identified")
        state = system.gateway.state_json()
        reports = list(system.gateway.links.devices.reports)  # type: ignore[union-attr]
        await asyncio.sleep(0.5)  # heartbeats at the new time
    by_sensor = {e["sensor"]: e for e in identified}
    assert set(by_sensor) == set(SERIALS)
    for name, serial in SERIALS.items():
        assert by_sensor[name]["identity"]["serial_number"] == serial
        assert by_sensor[name]["identity"]["device_type"] == 0x00080196
        assert state["sensors"][name]["identity"]["serial_number"] == serial
    assert [c["ok"] for c in by_sensor["angle"]["configured"]] == [True, True]
    # On the bus: the angle node's writes of 0x1017 = 150 and 0x1800 sub 5 = 20,
    # each read back with that value, then its NMT start.
    assert_configured_then_started(
        tap, ANGLE, [(0x1017, 0, 150), (0x1800, 5, 20)], SERIALS["angle"]
    )
    # The node now sends heartbeats every 150 ms.
    gaps = tap.heartbeat_gaps_s(ANGLE)
    assert gaps
    assert 0.1 < sorted(gaps)[len(gaps) // 2] < 0.2
    for report in reports:
        assert report.duration_s < 1.0
        print(
            f"SDO start-up {interface} node {report.node_id:#04x}: "
            f"{report.duration_s * 1000:.1f} ms ({len(report.configured)} writes)"
        )


async def _until_health(system: System, sensor: str, health: SensorHealth) -> None:
    def reached() -> bool:
        snapshot = system.gateway.tracker.snapshot(time.monotonic())
        return bool(getattr(snapshot, sensor).health is health)

    await wait_for(reached, 3.0, f"{sensor} {health.value}")


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_swapped_node_is_refused_naming_both_serials(
    tmp_path: Path, model: Path, interface: str
) -> None:
    async with running_system(
        tmp_path,
        model=model,
        interface=interface,
        channel=_channel(interface),
        extra_config=SERIAL_CONFIG,
    ) as system:
        assert await system.feed() == [0x00, 0x01, 0x02]
        await system.rig_commands.put(SwapNode("lift", 4242))
        await wait_for(lambda: system.events_of("device-mismatch"), 3.0, "mismatch")
        (mismatch,) = system.events_of("device-mismatch")
        assert (mismatch["expected_serial"], mismatch["found_serial"]) == (1001, 4242)
        assert await system.feed() == [0x81]
        message = system.gateway.history[-1].message
        assert "expected serial 1001" in message
        assert "found serial 4242" in message
        assert system.gateway.state_json()["sensors"]["lift"]["health"] == "wrong_device"
        assert not system.robot.received[1:]  # nothing moved for it
        # The right encoder back: identified, started, served.
        await system.rig_commands.put(SwapNode("lift", 1001))
        await _until_health(system, "lift", SensorHealth.OK)
        assert await system.feed() == [0x00, 0x01, 0x02]


@pytest.mark.parametrize("interface", INTERFACES)
async def test_an_emergency_refuses_until_reset(
    tmp_path: Path, model: Path, interface: str
) -> None:
    async with running_system(
        tmp_path, model=model, interface=interface, channel=_channel(interface)
    ) as system:
        await system.rig_commands.put(RaiseEmergency("translation", 0x4210, 0x09))
        await _until_health(system, "translation", SensorHealth.EMERGENCY)
        (emcy,) = system.events_of("emergency")
        assert (emcy["error_code"], emcy["error_register"], emcy["active"]) == (
            0x4210,
            0x09,
            True,
        )
        assert await system.feed() == [0x81]
        assert "0x4210" in system.gateway.history[-1].message
        assert await system.feed() == [0x81]  # still, until the reset
        await system.rig_commands.put(ClearEmergency("translation"))
        await _until_health(system, "translation", SensorHealth.OK)
        assert system.events_of("emergency")[-1]["active"] is False
        assert await system.feed() == [0x00, 0x01, 0x02]


@pytest.mark.parametrize("interface", INTERFACES)
async def test_an_aborted_write_is_reported_and_the_node_used_as_it_is(
    tmp_path: Path, model: Path, interface: str
) -> None:
    async with running_system(
        tmp_path,
        model=model,
        interface=interface,
        channel=_channel(interface),
        extra_config="[sensors.lift]\nheartbeat_ms = 100\n",
        wait_ready=False,
    ) as system:
        # Told before the nodes boot: the lift encoder refuses writes of 0x1017.
        await system.rig_commands.put(AbortWrites("lift", 0x0800_0020, index=0x1017))
        await wait_for(
            lambda: system.gateway.tracker.snapshot(time.monotonic()).all_ok, 5.0, "sensors"
        )
        failed = system.events_of("device-config-failed")
        assert failed
        assert {(e["sensor"], e["object"], e["abort_code"]) for e in failed} == {
            ("lift", "0x1017", 0x0800_0020)
        }
        assert "0x08000020" in failed[0]["abort"]
        assert "used as it is" in failed[0]["message"]
        lift = [e for e in system.events_of("device-identified") if e["sensor"] == "lift"][-1]
        assert [(c["object"], c["ok"]) for c in lift["configured"]] == [
            ("0x1017", False),
            ("0x1800sub5", True),  # the next write still made
        ]
        await wait_for(lambda: system.gateway.links.status.connected, 3.0, "robot")
        assert await system.feed() == [0x00, 0x01, 0x02]


@pytest.mark.parametrize("interface", INTERFACES)
async def test_a_feed_during_an_sdo_transfer_is_answered_at_once(
    tmp_path: Path, model: Path, interface: str
) -> None:
    async with running_system(
        tmp_path,
        model=model,
        interface=interface,
        channel=_channel(interface),
        can_extra="sdo_timeout_ms = 2000",
    ) as system:
        master = system.gateway.links.devices
        assert master is not None
        # The lift encoder is replaced by a slow one: each SDO answer 300 ms late.
        await system.rig_commands.put(SwapNode("lift", 5555))
        await system.rig_commands.put(DelaySdo("lift", 0.3))
        await wait_for(lambda: master.in_flight > 0, 3.0, "a transfer running")
        sent_s = time.monotonic()
        seq = await system.request()
        answers = await system.wait_answer(seq, finished, timeout_s=1.0)
        answered_ms = (time.monotonic() - sent_s) * 1000
        assert master.in_flight > 0, "the transfer ended before the answer"
        assert answers == [0x81]  # the lift encoder is not started yet: current state
        assert answered_ms < 150, answered_ms
        print(f"feed answered during an SDO transfer ({interface}): {answered_ms:.1f} ms")
        await _until_health(system, "lift", SensorHealth.OK)  # slow, but it gets there


async def test_zeroing_records_the_identity_and_a_new_serial_blocks(
    tmp_path: Path, model: Path
) -> None:
    async with running_system(tmp_path, model=model) as system:
        gateway = system.gateway
        reading = gateway.tracker.snapshot(time.monotonic()).lift
        assert reading.identity is not None
        zeroed = await gateway.zero("lift", float(reading.value or 0.0))
        assert zeroed["serial_number"] == reading.identity.serial_number
        stored = json.loads(gateway.store.calibration_path.read_text())
        assert stored["lift"]["serial_number"] == reading.identity.serial_number
        assert stored["lift"]["vendor_id"] == reading.identity.vendor_id
        # Another encoder (no serial configured: it is used), so a replaced sensor.
        await system.rig_commands.put(SwapNode("lift", 31337))
        await wait_for(
            lambda: (
                (identity := gateway.tracker.identity("lift")) is not None
                and identity.serial_number == 31337
            ),
            3.0,
            "the new encoder identified",
        )
        await _until_health(system, "lift", SensorHealth.OK)
        assert await system.feed() == [0x85]
        assert "31337" in gateway.history[-1].message
        reading = gateway.tracker.snapshot(time.monotonic()).lift
        await gateway.zero("lift", float(reading.value or 0.0))
        assert await system.feed() == [0x00, 0x01, 0x02]


async def test_a_node_that_answers_no_sdo_is_reported_and_started_as_it_is(
    tmp_path: Path, model: Path
) -> None:
    async with running_system(
        tmp_path, model=model, can_extra="sdo_timeout_ms = 100", wait_ready=False
    ) as system:
        await system.rig_commands.put(DelaySdo("angle", 5.0))  # as good as none
        await wait_for(
            lambda: system.gateway.tracker.snapshot(time.monotonic()).all_ok, 5.0, "sensors"
        )
        failed = system.events_of("device-config-failed")
        assert failed
        assert {e["sensor"] for e in failed} == {"angle"}
        assert "no SDO answer" in failed[-1]["message"]
        assert "used as it is" in failed[-1]["message"]
        assert system.gateway.tracker.identity("angle") is None
        assert ABORT_TIMED_OUT == 0x0504_0000
