"""CANopen device management (interfaces §9), the pure parts: the shipped EDS, EMCY
and SDO framing, the reducer's identify-then-start cycle, zero records with the node's
identity. The gateway against live CANopen slaves is tests/system/test_canopen_live.py.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import canopen
import pytest

from config import RodfeedConfig
from drivers.can.canopen_frames import (
    Emergency,
    NmtState,
    SdoRequest,
    SdoResponse,
    encode_emcy,
    encode_heartbeat,
    encode_tpdo,
)
from drivers.can.devices import (
    DeviceIdentity,
    DeviceReport,
    Identify,
    VerdictKind,
    assess,
    eds_path,
)
from drivers.can.encoders import SensorHealth
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame, Malformed
from drivers.can.plc_frames import Outcome
from drivers.can.reducer import CanReducer, DeviceJudged, EmergencyReceived, ForMaster, Send
from drivers.can.sdo import SdoKind, decode_sdo
from drivers.sim.faults import (
    ClearEmergency,
    SwapNode,
    rig_command_from_json,
)
from gateway.service.knowledge import ZeroPoints
from gateway.service.store import CalibrationRecords, StateStore, ZeroRecord
from tests.support.canopen_tap import ANGLE, LIFT, NODES, SERIALS, TRANSLATION
from tests.support.paths import ROOT

# ------------------------------------------------------------------------- the EDS


def test_the_eds_describes_the_cia406_objects_and_ships_in_the_package() -> None:
    from canopen.objectdictionary import (  # noqa: PLC0415
        INTEGER32,
        UNSIGNED8,
        UNSIGNED16,
        UNSIGNED32,
        ODRecord,
        ODVariable,
    )

    path = eds_path()
    assert path.parent.name == "eds"
    assert path.parent.parent == ROOT / "drivers" / "can"
    od = canopen.import_od(str(path), LIFT)

    def var(index: int, sub: int = 0) -> ODVariable:
        found = od.get_variable(index, sub)
        assert found is not None, (hex(index), sub)
        return found

    assert var(0x1000).data_type == UNSIGNED32
    assert var(0x1000).default & 0xFFFF == 406  # the CiA 406 profile
    # The node's own errors: 0x1001 (CiA 301 requires it), 0x1003 newest first.
    assert var(0x1001).data_type == UNSIGNED8
    assert var(0x1003, 0).data_type == UNSIGNED8
    assert var(0x1003, 1).data_type == UNSIGNED32
    assert var(0x1017).data_type == UNSIGNED16
    assert var(0x1017).writable
    assert isinstance(od[0x1018], ODRecord)
    for sub in (1, 2, 3, 4):
        assert var(0x1018, sub).data_type == UNSIGNED32
        assert not var(0x1018, sub).writable
    assert var(0x1800, 1).default == 0x180 + LIFT  # $NODEID
    assert var(0x1800, 5).data_type == UNSIGNED16
    assert var(0x1A00, 1).default == 0x6004_0020  # TPDO1 = 0x6004, 32 bits
    assert var(0x6004).data_type == INTEGER32
    assert var(0x6003).data_type == INTEGER32
    assert var(0x6003).writable


# ------------------------------------------------------------------- frames, pure


def test_emcy_and_sdo_frames_are_classified_and_decoded() -> None:
    layout = CanLayout()
    frame = encode_emcy(LIFT, 0x5000, 0x01, b"\x01\x02")
    assert frame.arbitration_id == 0x091
    assert len(frame.data) == 8
    event = classify(frame, layout)
    assert event == Emergency(LIFT, 0x5000, 0x01, b"\x01\x02\x00\x00\x00")
    assert not event.is_reset
    reset = classify(encode_emcy(LIFT, 0), layout)
    assert isinstance(reset, Emergency)
    assert reset.is_reset
    assert isinstance(classify(Frame(0x091, b"\x00\x50\x01"), layout), Malformed)

    # A write of 0x1017 = 150 and its answer; a read of 0x1018 sub 4 and the value.
    write = Frame(0x611, bytes([0x2B, 0x17, 0x10, 0x00, 150, 0, 0, 0]))
    assert classify(write, layout) == SdoRequest(LIFT, write.data)
    message = decode_sdo(write.data, from_server=False)
    assert (message.kind, message.index, message.subindex, message.value) == (
        SdoKind.DOWNLOAD_REQUEST,
        0x1017,
        0,
        (150).to_bytes(2, "little"),
    )
    answer = Frame(0x591, bytes([0x43, 0x18, 0x10, 0x04]) + (1001).to_bytes(4, "little"))
    assert classify(answer, layout) == SdoResponse(LIFT, answer.data)
    message = decode_sdo(answer.data, from_server=True)
    assert message.kind is SdoKind.UPLOAD_RESPONSE
    assert int.from_bytes(message.value, "little") == 1001
    abort = decode_sdo(bytes([0x80, 0x17, 0x10, 0, 0x02, 0x00, 0x01, 0x06]), from_server=True)
    assert (abort.kind, abort.abort_code) == (SdoKind.ABORT, 0x0601_0002)
    assert isinstance(classify(Frame(0x591, b"\x43\x18"), layout), Malformed)


def test_assess_names_both_serials_and_uses_an_unidentified_node_only_without_one() -> None:
    found = DeviceIdentity(0x00080196, 0, 0x406, 0x10000, 777)
    assert assess(found, None).kind is VerdictKind.USED
    assert assess(found, 777).kind is VerdictKind.USED
    wrong = assess(found, 1001)
    assert wrong.kind is VerdictKind.WRONG_DEVICE
    assert "expected serial 1001" in wrong.message
    assert "found serial 777" in wrong.message
    assert assess(None, None, "timeout").kind is VerdictKind.USED_AS_IS
    assert assess(None, 1001, "timeout").kind is VerdictKind.NOT_IDENTIFIED
    no_serial = DeviceIdentity(0x00080196, 0)
    assert assess(no_serial, 1001).kind is VerdictKind.NOT_IDENTIFIED


def test_rig_commands_parse_from_json_and_say_what_is_wrong() -> None:
    assert rig_command_from_json(
        {"command": "swap", "sensor": "lift", "serial_number": 5}
    ) == SwapNode("lift", 5)
    assert rig_command_from_json({"command": "clear-emcy", "sensor": "angle"}) == ClearEmergency(
        "angle"
    )
    for bad, why in (
        ({"command": "swap", "sensor": "lift"}, "serial_number"),
        ({"command": "swap", "sensor": "boom", "serial_number": 5}, "sensor"),
        ({"command": "emcy", "sensor": "lift", "error_code": 0}, "error_code"),
        ({"command": "nope", "sensor": "lift"}, "unknown command"),
        ({"command": "emcy", "sensor": "lift", "colour": 1}, "unknown fields"),
        ([1, 2], "JSON object"),
    ):
        with pytest.raises(ValueError, match=why):
            rig_command_from_json(bad)


# ----------------------------------------------------------------- the reducer, pure


def _reducer(config: RodfeedConfig, *, serials: bool = False) -> CanReducer:
    sensors = config.sensors
    if serials:
        sensors = sensors.model_copy(
            update={
                name: getattr(sensors, name).model_copy(update={"serial_number": serial})
                for name, serial in SERIALS.items()
            }
        )
    return CanReducer(config.can, sensors, device_management=True, identify_retry_s=1.0)


def _identity(serial: int) -> DeviceIdentity:
    return DeviceIdentity(0x00080196, 0, 0x406, 0x10000, serial)


def _operational(reducer: CanReducer, now_s: float) -> None:
    for node in NODES:
        reducer.step(encode_heartbeat(node, NmtState.OPERATIONAL), now_s)
        reducer.step(encode_tpdo(node, 0), now_s)


def test_the_reducer_identifies_a_node_before_it_starts_it(config: RodfeedConfig) -> None:
    reducer = _reducer(config)
    asked = reducer.start(0.0)
    assert [type(o) for o in asked] == [Identify] * 3
    assert {o.node_id for o in asked if isinstance(o, Identify)} == set(NODES)

    booted = reducer.step(encode_heartbeat(LIFT, NmtState.BOOT_UP), 0.1)
    assert [type(o) for o in booted] == [Identify]  # no NMT start yet
    (again,) = booted
    assert isinstance(again, Identify)
    # While it runs, a pre-operational heartbeat starts nothing either.
    assert reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 1.5) == []
    # The SDO response goes to the master.
    response = Frame(0x591, bytes(8))
    assert reducer.step(response, 0.2) == [ForMaster(response)]

    # The start-up request's report is older than the boot-up's: dropped.
    first = next(o for o in asked if isinstance(o, Identify) and o.node_id == LIFT)
    stale = DeviceReport(LIFT, first.generation, _identity(1))
    assert reducer.identified(stale, 0.3) == []
    report = DeviceReport(LIFT, again.generation, _identity(1))
    judged, start = reducer.identified(report, 0.3)
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.USED
    assert isinstance(start, Send)
    assert start.frame.data == bytes((0x01, LIFT))
    assert reducer.snapshot(0.3).lift.identity == _identity(1)


def test_a_wrong_serial_is_never_started_and_refused_naming_both(config: RodfeedConfig) -> None:
    reducer = _reducer(config, serials=True)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    for node, serial in ((TRANSLATION, 1002), (ANGLE, 1003), (LIFT, 4242)):
        reducer.identified(DeviceReport(node, asked[node].generation, _identity(serial)), 0.1)
    _operational(reducer, 0.2)
    snapshot = reducer.snapshot(0.2)
    assert snapshot.lift.health is SensorHealth.WRONG_DEVICE
    assert snapshot.translation.health is SensorHealth.OK
    refusal = snapshot.refusal()
    assert refusal is not None
    assert refusal.outcome is Outcome.SENSOR_STALE
    assert "expected serial 1001, found serial 4242" in refusal.message
    # Silent or pre-operational, it is never started; its next boot-up asks again.
    later = reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 5.0)
    later += reducer.tick(10.0)
    assert not [o for o in later if isinstance(o, Send) and o.frame.data[1] == LIFT]
    booted = reducer.step(encode_heartbeat(LIFT, NmtState.BOOT_UP), 11.0)
    assert [o.node_id for o in booted if isinstance(o, Identify)] == [LIFT]
    assert not [o for o in booted if isinstance(o, Send) and o.frame.data[1] == LIFT]


def test_with_a_serial_a_node_is_not_believed_until_identified(config: RodfeedConfig) -> None:
    """After a restart of the gateway the nodes are already operational: their PDOs do
    not make them usable before their serial is checked."""
    reducer = _reducer(config, serials=True)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    _operational(reducer, 0.1)
    assert reducer.snapshot(0.1).lift.health is SensorHealth.NOT_IDENTIFIED
    reducer.identified(DeviceReport(LIFT, asked[LIFT].generation, _identity(1001)), 0.2)
    reducer.step(encode_tpdo(LIFT, 0), 0.2)
    assert reducer.snapshot(0.2).lift.health is SensorHealth.OK


def test_a_node_that_does_not_answer(config: RodfeedConfig) -> None:
    """No SDO answer from a node heard on the bus (its heartbeat): without a serial it is
    started as it is; with one it is not used, and it is asked again when it is next
    heard of (at most once per retry time). A node never heard of is not started at all:
    tests/drivers/can/test_canopen_boundaries.py."""
    plain = _reducer(config)
    asked = {o.node_id: o for o in plain.start(0.0) if isinstance(o, Identify)}
    assert plain.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.1) == []
    silent = DeviceReport(LIFT, asked[LIFT].generation, None, unanswered="timeout")
    judged, start = plain.identified(silent, 0.5)
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.USED_AS_IS
    assert isinstance(start, Send)

    strict = _reducer(config, serials=True)
    asked = {o.node_id: o for o in strict.start(0.0) if isinstance(o, Identify)}
    strict.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.1)
    silent = DeviceReport(LIFT, asked[LIFT].generation, None, unanswered="timeout")
    (judged,) = strict.identified(silent, 0.5)
    assert isinstance(judged, DeviceJudged)
    assert judged.verdict.kind is VerdictKind.NOT_IDENTIFIED
    assert strict.snapshot(0.6).lift.health is SensorHealth.NOT_IDENTIFIED
    assert strict.step(encode_tpdo(LIFT, 0), 0.6) == []  # asked within the retry time
    (first_seen,) = strict.step(encode_tpdo(LIFT, 0), 1.1)
    assert isinstance(first_seen, Identify)
    assert first_seen.reason == "first seen"


def test_no_nmt_start_goes_to_a_node_never_heard_of(config: RodfeedConfig) -> None:
    """The attack pass: 97 NMT frames, some to 0x12/0x13 that never existed. Only the
    lift node is on the bus here; in 30 s of polling, starts go to it alone, never to a
    configured node never heard of, never to node 0 (all); one of them that boots later
    is identified, then started."""
    reducer = _reducer(config)
    asked = {o.node_id: o for o in reducer.start(0.0) if isinstance(o, Identify)}
    reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.05)
    out = reducer.identified(DeviceReport(LIFT, asked[LIFT].generation, _identity(1)), 0.1)
    for node in (TRANSLATION, ANGLE):
        silent = DeviceReport(node, asked[node].generation, None, unanswered="no answer")
        out += reducer.identified(silent, 0.6)
    for k in range(1, 300):
        out += reducer.tick(0.6 + 0.1 * k)
        if k % 2 == 0:  # the lift node stays pre-operational: it is started again
            out += reducer.step(encode_heartbeat(LIFT, NmtState.PRE_OPERATIONAL), 0.6 + 0.1 * k)
    started = [o.frame.data[1] for o in out if isinstance(o, Send)]
    assert set(started) == {LIFT}
    assert 25 <= len(started) <= 32  # once a second
    booted = reducer.step(encode_heartbeat(TRANSLATION, NmtState.BOOT_UP), 31.0)
    assert [type(o) for o in booted] == [Identify]


def test_an_emcy_refuses_until_the_error_reset_also_in_replay(config: RodfeedConfig) -> None:
    """EMCY is decoding, not SDO: the reducer without device management (replay) sees it."""
    reducer = CanReducer(config.can, config.sensors)
    reducer.start(0.0)
    _operational(reducer, 0.1)
    assert reducer.snapshot(0.1).all_ok
    (raised,) = reducer.step(encode_emcy(ANGLE, 0x4210, 0x09), 0.2)
    assert isinstance(raised, EmergencyReceived)
    assert raised.sensor == "angle"
    _operational(reducer, 0.3)
    snapshot = reducer.snapshot(0.3)
    assert snapshot.angle.health is SensorHealth.EMERGENCY
    assert snapshot.angle.emergency == (0x4210, 0x09)
    refusal = snapshot.refusal()
    assert refusal is not None
    assert refusal.outcome is Outcome.SENSOR_STALE
    assert "0x4210" in refusal.message
    reducer.step(encode_emcy(ANGLE, 0), 0.4)
    _operational(reducer, 0.5)
    assert reducer.snapshot(0.5).all_ok


def test_without_device_management_a_boot_up_is_started_at_once(config: RodfeedConfig) -> None:
    reducer = CanReducer(config.can, config.sensors)
    assert all(isinstance(o, Send) for o in reducer.start(0.0))
    (start,) = reducer.step(encode_heartbeat(LIFT, NmtState.BOOT_UP), 0.1)
    assert isinstance(start, Send)
    assert reducer.step(Frame(0x591, bytes(8)), 0.2) == []  # no master to hand it to


# ----------------------------------------------------- the zero points and identity


def test_zero_records_keep_old_files_readable_and_a_new_serial_blocks(
    tmp_path: Path, config: RodfeedConfig
) -> None:
    store = StateStore(tmp_path, config.sensors)
    store.prepare()
    # A file written before identities were recorded.
    store.calibration_path.write_text(
        json.dumps({"lift": {"zero_count": 5, "zero_value": 100.0, "zeroed_at": "2026-03-01"}})
    )
    old = store.read_calibration()
    assert old.problem is None
    assert old.records["lift"].serial_number is None

    reducer = _reducer(config)
    zeros = ZeroPoints(config, reducer.tracker)
    record = ZeroRecord(zero_count=5, zero_value=100.0, zeroed_at="2026-03-02", serial_number=1001)
    store.record_zero("lift", record)
    zeros.use(store.read_calibration())
    today = dt.date(2026, 3, 3)
    assert "lift" not in zeros.problems(today)[1]  # nothing identified yet
    reducer.tracker.set_device(LIFT, identity=_identity(1001))
    assert "lift" not in zeros.problems(today)[1]
    reducer.tracker.set_device(LIFT, identity=_identity(2002))
    blocking = zeros.problems(today)[1]
    assert "serial number is 2002" in blocking["lift"]
    assert "1001" in blocking["lift"]
    zeros.use(CalibrationRecords({"lift": record.model_copy(update={"serial_number": 2002})}))
    assert "lift" not in zeros.problems(today)[1]
