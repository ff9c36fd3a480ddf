"""The device's own truth (interfaces §9): its error register and error field, its
profile, whether it is on the bus at all, as the reducer judges them (pure) and as the
events say them; the simulated rig's nodes behaving as CANopenNode does (an error from
power-up in its boot EMCY, no NMT start while the error register is set); and the
gateway, started after such a node, saying why it stays pre-operational.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import canopen

from config import RodfeedConfig
from drivers.can.canopen_frames import NmtState, encode_emcy, encode_heartbeat, encode_tpdo
from drivers.can.devices import (
    CheckErrors,
    DeviceErrors,
    DeviceIdentity,
    DeviceReport,
    ErrorsReport,
    Identify,
    ObjectFailure,
    VerdictKind,
)
from drivers.can.encoders import SensorHealth
from drivers.can.reducer import CanReducer, DeviceErrorsRead, DeviceJudged, Output, Send
from drivers.sim.canopen_nodes import EncoderSlave
from drivers.sim.faults import ClearEmergency
from gateway.service.device_events import errors_event, judged_events
from tests.support.canopen_tap import ANGLE, LIFT, NODES, TRANSLATION, BusTap
from tests.support.gateway_harness import running_system, wait_for

ENCODER = 0x0008_0196
ERROR = DeviceErrors(0x01, (0x5000,))
CLEAR = DeviceErrors(0x00, (0x5000,))
STAYS = (
    "node 0x11 reports error register 0x01 (generic error), newest error code 0x5000: "
    "it will not start until that clears"
)


def _reducer(config: RodfeedConfig) -> CanReducer:
    return CanReducer(config.can, config.sensors, device_management=True, identify_retry_s=5.0)


def _report(
    node: int, generation: int, *, errors: DeviceErrors | None = None, device_type: int = ENCODER
) -> DeviceReport:
    identity = DeviceIdentity(device_type, 0, 0x406, 0x10000, 1000 + node)
    return DeviceReport(node, generation, identity, errors=errors, expected_device_type=ENCODER)


def _sends(outputs: list[Output], node: int) -> list[Send]:
    return [o for o in outputs if isinstance(o, Send) and o.frame.data[1] == node]


def _started(config: RodfeedConfig, errors: DeviceErrors | None = None) -> CanReducer:
    """Every node heard, identified and started at 0.1 s; the lift's errors as given."""
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    for node in NODES:
        reducer.step(encode_heartbeat(node, NmtState.PRE_OPERATIONAL), 0.05)
        report = _report(node, asked[node].generation, errors=errors if node == LIFT else None)
        assert _sends(reducer.identified(report, 0.1), node)
    return reducer


# ------------------------------------------------------------- the reducer, pure


def test_an_error_register_read_at_identification_is_said_while_the_node_is_not_ok(
    config: RodfeedConfig,
) -> None:
    reducer = _started(config, ERROR)
    reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.3)
    lift = reducer.snapshot(0.3).lift
    assert lift.health is SensorHealth.NOT_OPERATIONAL
    assert lift.detail == f"heartbeat says pre_operational; {STAYS}"
    # Operational after all (a device that starts anyway): nothing more said.
    reducer.step(encode_tpdo(LIFT, 0), 0.4)
    reducer.step(encode_heartbeat(LIFT, NmtState.OPERATIONAL), 0.4)
    for node in (TRANSLATION, ANGLE):
        reducer.step(encode_tpdo(node, 0), 0.4)
    assert reducer.snapshot(0.4).lift.detail == "ok"


def test_a_node_that_stays_pre_operational_has_its_errors_read_again(
    config: RodfeedConfig,
) -> None:
    reducer = _started(config)
    # Still pre-operational a second after its start: started again, and asked why.
    out = reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 1.2)
    (check,) = [o for o in out if isinstance(o, CheckErrors) and o.node_id == LIFT]
    assert (check.node_id, check.reason) == (LIFT, "stays pre-operational")
    assert _sends(out, LIFT)
    # At most once per retry time, however often it is started again.
    again: list[Output] = []
    for k in range(1, 9):
        again += reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 1.2 + 0.5 * k)
    assert not [o for o in again if isinstance(o, CheckErrors) and o.node_id == LIFT]
    assert len(_sends(again, LIFT)) == 4  # once a second (the NMT retry time)

    # The register is set: said in the health, and once as a change.
    (read,) = reducer.errors_checked(ErrorsReport(LIFT, check.generation, ERROR), 1.3)
    assert read == DeviceErrorsRead("lift", LIFT, ERROR)
    assert STAYS in reducer.snapshot(1.3).lift.detail
    assert reducer.errors_checked(ErrorsReport(LIFT, check.generation, ERROR), 6.3) == []
    # It cleared: a change again, and the health says it is not that.
    (cleared,) = reducer.errors_checked(ErrorsReport(LIFT, check.generation, CLEAR), 11.3)
    assert cleared.errors == CLEAR
    assert reducer.snapshot(11.3).lift.detail.endswith(
        "node 0x11 reports error register 0x00, newest error code 0x5000: no error"
    )
    # A report of an older generation (it booted since) is dropped.
    reducer.step(encode_heartbeat(LIFT, NmtState.BOOT_UP), 12.0)
    assert reducer.errors_checked(ErrorsReport(LIFT, check.generation, ERROR), 12.1) == []


def test_an_emcy_says_the_error_register_as_it_is_now(config: RodfeedConfig) -> None:
    reducer = _started(config, ERROR)
    reducer.step(encode_emcy(LIFT, 0x0000, 0x00), 0.5)  # the error reset
    reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.6)
    assert reducer.snapshot(0.6).lift.detail == "heartbeat says pre_operational"
    reducer.step(encode_emcy(LIFT, 0x4210, 0x09), 0.7)
    assert "error register 0x09 (generic error, temperature)" in reducer.snapshot(0.7).lift.detail


def test_a_node_never_heard_of_is_absent_until_it_boots(config: RodfeedConfig) -> None:
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    silent = DeviceReport(ANGLE, asked[ANGLE].generation, None, unanswered="no answer")
    (judged,) = reducer.identified(silent, 0.5)
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.ABSENT
    ((kind, fields),) = judged_events(judged, None)
    assert kind == "device-absent"
    assert fields["message"] == (
        "angle sensor (node 0x13): not on the bus yet (no SDO answer, no boot-up, heartbeat "
        "or PDO): it will be identified when it boots"
    )
    assert "not on the bus yet" in reducer.snapshot(0.6).angle.detail
    # No start, no identification while it is silent, for a minute.
    out: list[Output] = []
    for k in range(1, 600):
        out += reducer.tick(0.5 + 0.1 * k)
    assert not _sends(out, ANGLE)
    assert not [o for o in out if isinstance(o, Identify | CheckErrors)]
    # It boots: identified at once, then started.
    (booted,) = reducer.step(encode_heartbeat(ANGLE, NmtState.BOOT_UP), 61.0)
    assert isinstance(booted, Identify)
    judged, start = reducer.identified(_report(ANGLE, booted.generation), 61.1)
    assert isinstance(start, Send)
    assert "not on the bus" not in reducer.snapshot(61.1).angle.detail


def test_a_node_heard_that_gives_no_identity_is_asked_less_and_less(
    config: RodfeedConfig,
) -> None:
    """Without an SDO server it is used as it is, and identified again when heard of:
    after 5 s, 10 s, 20 s, ... (each time an event), not every 5 s for ever."""
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.05)
    generation = asked[LIFT].generation
    now_s, asks = 0.0, []
    for _ in range(4):
        silent = DeviceReport(LIFT, generation, None, unanswered="no answer")
        reducer.identified(silent, now_s + 0.5)
        while True:
            now_s += 0.1
            out = reducer.step(encode_tpdo(LIFT, 0), now_s)
            identify = [o for o in out if isinstance(o, Identify)]
            if identify:
                asks.append(round(now_s, 1))
                generation = identify[0].generation
                break
    gaps = [round(b - a) for a, b in zip([0.0, *asks], asks, strict=False)]
    assert gaps == [5, 10, 20, 40]


def test_a_failure_is_reported_with_the_object_and_the_abort_sent(
    config: RodfeedConfig,
) -> None:
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    failure = ObjectFailure(
        0x1000,
        0,
        "SDO read of 0x1000 from node 0x11: more than 8 bytes in a segmented upload",
        0x0607_0012,
    )
    report = DeviceReport(LIFT, asked[LIFT].generation, None, failure=failure)
    judged, start = reducer.identified(report, 0.2)
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.USED_AS_IS  # it answered: it is on the bus
    assert isinstance(start, Send)
    ((kind, fields),) = judged_events(judged, None)
    assert kind == "device-config-failed"
    assert fields["object"] == "0x1000"
    assert fields["abort_code"] == 0x0607_0012
    assert fields["abort"].startswith("0x06070012 (data type does not match, length")
    assert fields["message"].endswith("in a segmented upload; used as it is")


def test_the_events_of_an_erring_node_and_of_another_profile(config: RodfeedConfig) -> None:
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    (judged, _) = reducer.identified(_report(LIFT, asked[LIFT].generation, errors=ERROR), 0.1)
    assert isinstance(judged, DeviceJudged)
    kinds = dict(judged_events(judged, None))
    assert kinds["device-identified"]["errors"] == {"error_register": 1, "error_field": [0x5000]}
    assert kinds["device-error"]["message"] == f"lift sensor: {STAYS}"
    kind, fields = errors_event(DeviceErrorsRead("lift", LIFT, CLEAR))
    assert (kind, fields["error_register"]) == ("device-error", 0)

    (judged,) = reducer.identified(
        _report(ANGLE, asked[ANGLE].generation, device_type=0x0002_019A), 0.1
    )
    assert isinstance(judged, DeviceJudged)
    kinds = dict(judged_events(judged, 1003))
    mismatch = kinds["device-mismatch"]
    assert (mismatch["expected_device_type"], mismatch["found_device_type"]) == (
        ENCODER,
        0x0002_019A,
    )
    assert mismatch["expected_serial"] == 1003
    assert reducer.snapshot(0.2).angle.health is SensorHealth.WRONG_DEVICE
    # The profile alone is compared: another encoder type (rotary, multi-turn) is used.
    (judged, start) = reducer.identified(
        _report(TRANSLATION, asked[TRANSLATION].generation, device_type=0x0002_0196), 0.1
    )
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.USED
    assert isinstance(start, Send)


# ------------------------------------------------- the simulated node, as CANopenNode


class _Recorder(canopen.Network):
    def __init__(self) -> None:
        super().__init__(bus=None)
        self.sent: list[tuple[int, bytes]] = []

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.sent.append((can_id, bytes(data)))


def test_the_simulated_node_keeps_its_errors_as_canopennode_does() -> None:
    slave = EncoderSlave(LIFT, 1001, heartbeat_ms=0, pdo_cycle_ms=20, position=lambda: 0)
    network = _Recorder()
    network.add_node(slave.node)
    assert (slave.error_register, slave.error_field, slave.refuses_start()) == (0, [], False)
    slave.boot_emergency()
    assert network.sent == []  # no error, no boot EMCY

    slave.power_up_with_error(0x5000, 0x01)
    assert network.sent == []  # not booted yet
    assert (slave.error_register, slave.error_field) == (0x01, [0x5000])
    assert slave.refuses_start()
    slave.boot_emergency()
    assert network.sent == [(0x091, bytes((0x00, 0x50, 0x01, 0, 0, 0, 0, 0)))]
    # What its SDO server answers: 0x1001, 0x1003 sub 0 and sub 1 (newest first).
    slave.raise_error(0x4210, 0x09)
    assert slave.node.get_data(0x1001, 0) == b"\x09"
    assert slave.node.get_data(0x1003, 0) == b"\x02"
    assert slave.node.get_data(0x1003, 1) == (0x4210).to_bytes(4, "little")
    assert slave.node.get_data(0x1003, 2) == (0x5000).to_bytes(4, "little")

    slave.clear_emergency()
    assert network.sent[-1] == (0x091, bytes(8))  # the error reset
    assert not slave.refuses_start()
    assert slave.error_field == [0x4210, 0x5000]  # the history stays
    slave.reset(1002)  # another device
    assert (slave.error_register, slave.error_field) == (0, [])


async def test_started_after_an_erring_node_the_gateway_says_why_and_starts_it_once_clear(
    tmp_path: Path, model: Path
) -> None:
    """The attack pass's run against CANopenNode, on the simulated rig: the lift node
    powers up with an error (boot EMCY, error register 0x01) before the gateway runs,
    and refuses every NMT start while the register is set. The gateway never saw the
    EMCY; it reads the register and says so; once the error clears the node starts."""

    async with (
        BusTap("virtual", "canopen-truth") as tap,
        running_system(
            tmp_path,
            model=model,
            channel="canopen-truth",
            wait_ready=False,
            rig_options={"boot_errors": {"lift": (0x5000, 0x01)}},
            rig_lead_s=0.3,
        ) as system,
    ):

        def lift() -> str:
            return system.gateway.tracker.snapshot(time.monotonic()).lift.detail

        await wait_for(lambda: STAYS in lift(), 5.0, "the lift's error register said")
        assert not system.events_of("emergency")  # the boot EMCY went unheard
        (error,) = [e for e in system.events_of("device-error") if e["sensor"] == "lift"]
        assert error["error_register"] == 0x01
        await asyncio.sleep(1.5)
        assert len(tap.nmt_start_s(LIFT)) >= 2  # started, and again: it refused
        assert STAYS in lift()
        await system.rig_commands.put(ClearEmergency("lift"))
        await wait_for(
            lambda: (
                system.gateway.tracker.snapshot(time.monotonic()).all_ok
                and system.gateway.links.status.connected
            ),
            5.0,
            "the lift started once clear",
        )
        assert await system.feed() == [0x00, 0x01, 0x02]
