"""Pure framing of interfaces §4: expected bytes written out by hand, round trips by hypothesis."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from config.links import CanConfig
from config.schema import SensorConfig, SensorsConfig
from drivers.can.canopen_frames import (
    Heartbeat,
    NmtCommand,
    NmtState,
    TpdoPosition,
    encode_heartbeat,
    encode_nmt_start,
    encode_tpdo,
)
from drivers.can.error_frames import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_WARNING,
    CAN_ERR_RESTARTED,
    BusErrorInfo,
    BusState,
    encode_error_frame,
)
from drivers.can.events import Unrelated, classify
from drivers.can.frames import CanLayout, Frame, Malformed
from drivers.can.plc_frames import (
    Outcome,
    PlcAnswer,
    PlcCommand,
    PlcRequest,
    encode_plc_answer,
    encode_plc_request,
)

LAYOUT = CanLayout()
NODES = st.sampled_from([0x11, 0x12, 0x13])


# --- expected bytes, written from interfaces §4 ------------------------------------


def test_tpdo_bytes_are_int32_little_endian_on_0x180_plus_node() -> None:
    assert encode_tpdo(0x11, 4151) == Frame(0x191, bytes([0x37, 0x10, 0x00, 0x00]))
    assert encode_tpdo(0x13, -2) == Frame(0x193, bytes([0xFE, 0xFF, 0xFF, 0xFF]))


def test_tpdo_decodes_count_and_ignores_further_bytes() -> None:
    frame = Frame(0x192, bytes([0x14, 0x08, 0x00, 0x00, 0xAA, 0xBB]), timestamp_s=3.5)
    assert classify(frame, LAYOUT) == TpdoPosition(0x12, 2068, 3.5)
    frame = Frame(0x191, bytes([0x00, 0x00, 0x00, 0x80]))
    assert classify(frame, LAYOUT) == TpdoPosition(0x11, -(2**31), 0.0)


@pytest.mark.parametrize(
    ("byte", "state"),
    [
        (0x00, NmtState.BOOT_UP),
        (0x04, NmtState.STOPPED),
        (0x05, NmtState.OPERATIONAL),
        (0x7F, NmtState.PRE_OPERATIONAL),
    ],
)
def test_heartbeat_states(byte: int, state: NmtState) -> None:
    assert classify(Frame(0x711, bytes([byte])), LAYOUT) == Heartbeat(0x11, state)
    assert encode_heartbeat(0x11, state) == Frame(0x711, bytes([byte]))


def test_nmt_start_is_0x01_node_on_0x000() -> None:
    assert encode_nmt_start(0x12) == Frame(0x000, bytes([0x01, 0x12]))
    assert encode_nmt_start(0) == Frame(0x000, bytes([0x01, 0x00]))
    assert classify(Frame(0x000, bytes([0x01, 0x12])), LAYOUT) == NmtCommand(0x01, 0x12)


def test_plc_request_bytes() -> None:
    # feed, sequence 7, rod 0x0102 = 258
    frame = Frame(0x210, bytes([0x01, 0x07, 0x02, 0x01]))
    assert classify(frame, LAYOUT) == PlcRequest(PlcCommand.FEED, 7, 258)
    assert encode_plc_request(PlcCommand.FEED, 7, 258) == frame
    abort = Frame(0x210, bytes([0x03, 0xFF, 0xFF, 0xFF, 0x00]))
    assert classify(abort, LAYOUT) == PlcRequest(PlcCommand.ABORT, 255, 65535)


def test_plc_answer_bytes() -> None:
    assert encode_plc_answer(PlcCommand.UNLOAD, 9, Outcome.IMPLAUSIBLE) == Frame(
        0x290, bytes([0x02, 0x09, 0x85])
    )
    assert classify(Frame(0x290, bytes([0x01, 0x00, 0x02])), LAYOUT) == PlcAnswer(
        PlcCommand.FEED, 0, Outcome.PLACED
    )


def test_outcome_codes_are_those_of_the_spec() -> None:
    assert {o.name: o.value for o in Outcome} == {
        "TARGET_SENT": 0x00,
        "ACCEPTED": 0x01,
        "PLACED": 0x02,
        "SENSOR_STALE": 0x81,
        "OUT_OF_RANGE": 0x82,
        "ROBOT_NOT_READY": 0x83,
        "NO_COMPENSATION": 0x84,
        "IMPLAUSIBLE": 0x85,
        "ROBOT_TIMEOUT": 0x86,
        "ABORTED": 0x87,
        # rodfeed's documented extension (docs/interfaces.md §4): the request queue is full.
        "BUSY": 0x88,
    }
    assert [o for o in Outcome if o.is_failure] == [o for o in Outcome if o >= 0x81]


def test_layout_from_config_uses_configured_ids() -> None:
    def sensor(node_id: int) -> SensorConfig:
        return SensorConfig(
            coefficient=0.05,
            factory_coefficient=0.05,
            min_value=-1.0,
            max_value=1.0,
            node_id=node_id,
            unit="mm",
            max_rate_per_s=100.0,
        )

    sensors = SensorsConfig(lift=sensor(0x21), translation=sensor(0x22), angle=sensor(0x23))
    can = CanConfig(tpdo1_base=0x200, heartbeat_base=0x680, plc_request_id=0x300)
    layout = CanLayout.from_config(can, sensors)
    assert dict(layout.sensor_nodes) == {0x21: "lift", 0x22: "translation", 0x23: "angle"}
    assert classify(Frame(0x221, bytes(4)), layout) == TpdoPosition(0x21, 0, 0.0)
    assert isinstance(classify(Frame(0x191, bytes(4)), layout), Unrelated)
    assert isinstance(classify(Frame(0x221 - 0x10, bytes(4)), layout), Unrelated)
    assert classify(Frame(0x6A3, bytes([0x05])), layout) == Heartbeat(0x23, NmtState.OPERATIONAL)
    assert isinstance(classify(Frame(0x300, bytes([1, 2, 3, 0])), layout), PlcRequest)


# --- malformed and unrelated frames are data, never exceptions -------------------------


@pytest.mark.parametrize(
    ("frame", "reason_part"),
    [
        (Frame(0x191, bytes([1, 2, 3])), "3 bytes"),
        (Frame(0x191, b""), "0 bytes"),
        (Frame(0x191, b"", is_remote=True), "remote"),
        (Frame(0x712, b""), "0 bytes"),
        (Frame(0x712, bytes([5, 5])), "2 bytes"),
        (Frame(0x712, bytes([0x01])), "unknown state"),
        (Frame(0x712, b"", is_remote=True), "remote"),
        (Frame(0x210, bytes([0x04, 1, 0, 0])), "unknown command"),
        (Frame(0x210, bytes([0x00, 1, 0, 0])), "unknown command"),
        (Frame(0x210, bytes([0x01, 1, 0])), "3 bytes"),
        (Frame(0x210, b"", is_remote=True), "remote"),
        (Frame(0x290, bytes([0x01, 1, 0x80])), "unknown outcome"),
        (Frame(0x000, bytes([0x01])), "1 bytes"),
    ],
)
def test_malformed_frames_are_reported(frame: Frame, reason_part: str) -> None:
    event = classify(frame, LAYOUT)
    assert isinstance(event, Malformed)
    assert reason_part in event.reason
    assert event.frame == frame


def test_frames_of_other_nodes_and_extended_ids_are_unrelated() -> None:
    for frame in (
        Frame(0x194, bytes(4)),  # TPDO1 of node 0x14, not an encoder of ours
        Frame(0x714, bytes([0x05])),
        Frame(0x123, b"\x01"),
        Frame(0x191, bytes(4), is_extended_id=True),
    ):
        assert classify(frame, LAYOUT) == Unrelated(frame)


@given(
    arbitration_id=st.integers(0, 0x7FF),
    data=st.binary(max_size=8),
    is_remote=st.booleans(),
    is_error_frame=st.booleans(),
)
def test_classify_never_raises(
    arbitration_id: int, data: bytes, is_remote: bool, is_error_frame: bool
) -> None:
    frame = Frame(arbitration_id, data, 1.0, is_error_frame=is_error_frame, is_remote=is_remote)
    event = classify(frame, LAYOUT)
    if is_error_frame:
        assert isinstance(event, BusErrorInfo)
    elif is_remote:
        assert isinstance(event, Malformed | Unrelated)


# --- round trips ---------------------------------------------------------------------


@given(NODES, st.integers(-(2**31), 2**31 - 1), st.floats(0, 1e9))
def test_tpdo_round_trip(node_id: int, count: int, timestamp_s: float) -> None:
    frame = encode_tpdo(node_id, count, timestamp_s=timestamp_s)
    assert classify(frame, LAYOUT) == TpdoPosition(node_id, count, timestamp_s)


@given(NODES, st.sampled_from(NmtState))
def test_heartbeat_round_trip(node_id: int, state: NmtState) -> None:
    assert classify(encode_heartbeat(node_id, state), LAYOUT) == Heartbeat(node_id, state)


@given(st.integers(0, 127))
def test_nmt_round_trip(node_id: int) -> None:
    assert classify(encode_nmt_start(node_id), LAYOUT) == NmtCommand(0x01, node_id)


@given(st.sampled_from(PlcCommand), st.integers(0, 255), st.integers(0, 0xFFFF))
def test_plc_request_round_trip(command: PlcCommand, sequence: int, rod_index: int) -> None:
    frame = encode_plc_request(command, sequence, rod_index)
    assert classify(frame, LAYOUT) == PlcRequest(command, sequence, rod_index)


@given(st.sampled_from(PlcCommand), st.integers(0, 255), st.sampled_from(Outcome))
def test_plc_answer_round_trip(command: PlcCommand, sequence: int, outcome: Outcome) -> None:
    frame = encode_plc_answer(command, sequence, outcome)
    assert classify(frame, LAYOUT) == PlcAnswer(command, sequence, outcome)


@given(st.integers(0, 0x3FF), st.binary(min_size=8, max_size=8))
def test_error_frame_round_trip(class_bits: int, data: bytes) -> None:
    assert classify(encode_error_frame(class_bits, data), LAYOUT) == BusErrorInfo(class_bits, data)


def test_encoders_refuse_values_outside_the_contract() -> None:
    with pytest.raises(ValueError, match="signed 32-bit"):
        encode_tpdo(0x11, 2**31)
    with pytest.raises(ValueError, match="sequence"):
        encode_plc_request(PlcCommand.FEED, 256, 0)
    with pytest.raises(ValueError, match="rod index"):
        encode_plc_request(PlcCommand.FEED, 0, 65536)
    with pytest.raises(ValueError, match="node id"):
        encode_nmt_start(128)
    with pytest.raises(ValueError, match="node id"):
        encode_heartbeat(0, NmtState.OPERATIONAL)


# --- error frames: SocketCAN error class bits ------------------------------------------


def test_bus_off_error_frame() -> None:
    info = classify(encode_error_frame(CAN_ERR_BUSOFF), LAYOUT)
    assert isinstance(info, BusErrorInfo)
    assert info.bus_off
    assert info.state is BusState.BUS_OFF
    assert info.describe() == "bus-off"


def test_controller_status_in_data_byte_1() -> None:
    passive = BusErrorInfo(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0]))
    assert passive.error_passive
    assert passive.state is BusState.PASSIVE
    warning = BusErrorInfo(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_TX_WARNING, 0, 0, 0, 0, 0, 0]))
    assert warning.state is BusState.WARNING
    active = BusErrorInfo(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_ACTIVE, 0, 0, 0, 0, 0, 0]))
    assert active.state is BusState.ACTIVE
    # Byte 1 means nothing without the controller class bit.
    assert BusErrorInfo(0, bytes([0, CAN_ERR_CRTL_RX_PASSIVE] + [0] * 6)).state is None


def test_restarted_and_counters() -> None:
    info = BusErrorInfo(CAN_ERR_RESTARTED | CAN_ERR_CNT, bytes([0, 0, 0, 0, 0, 0, 130, 7]))
    assert info.restarted
    assert info.state is BusState.ACTIVE
    assert info.error_counts == (130, 7)
    assert info.describe() == "restarted,counters"
    # The most severe state wins when a frame carries several.
    both = BusErrorInfo(
        CAN_ERR_BUSOFF | CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_RX_PASSIVE] + [0] * 6)
    )
    assert both.state is BusState.BUS_OFF
