"""The CANopen master's transfers against whatever a node answers (interfaces §9, §14):
the bounded SDO client (`drivers.can.sdo`, pure), the one place canopen's errors are
translated (`canopen_link.canopen_errors`), canopen's own log lines, and the master
against a scripted node (tests/support/sdo_responder.py): a value of the wrong size, a segmented
upload that never ends, a deadline, another device type, the node's error register, a
flood of answers between transfers. Last, the envelope suite: any answers at all, to
every request of an identification, end within the bound with a report.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from collections.abc import Sequence
from typing import Any

import canopen
import pytest
from canopen.objectdictionary import ObjectDictionaryError
from hypothesis import event, given
from hypothesis import strategies as st

from config import RodfeedConfig
from drivers.can import (
    CanSendError,
    SdoAbortError,
    SdoError,
    SdoProtocolError,
    SdoTimeoutError,
)
from drivers.can.canopen_link import (
    CANOPEN_SDO_CLIENT_LOGGER,
    canopen_errors,
    quiet_canopen_logs,
)
from drivers.can.devices import (
    MAX_TRANSFERS,
    CheckErrors,
    DeviceReport,
    Identify,
    VerdictKind,
    assess,
)
from drivers.can.sdo import (
    ABORT_LENGTH_HIGH,
    ABORT_TIMED_OUT,
    ABORT_TOGGLE,
    MAX_EXCHANGES,
    SdoDownload,
    SdoFault,
    SdoNext,
    SdoNodeAbort,
    SdoUpload,
    SdoValue,
    abort_request,
)
from tests.envelope import envelope
from tests.support import deadline
from tests.support.canopen_tap import LIFT, TRANSLATION
from tests.support.hostile_node import abort, command, expedited, multiplexer
from tests.support.sdo_responder import LIFT_OD, encoder_answer, scripted_master

ENCODER = 0x0008_0196  # the EDS's device type: CiA 406, absolute linear


def _encoder(node_id: int, request: bytes) -> Sequence[bytes]:
    return encoder_answer(request)


# ------------------------------------------------------------ the transfer, pure


def test_an_expedited_upload_gives_the_bytes_its_size_says() -> None:
    upload = SdoUpload(0x1018, 4)
    assert upload.request() == bytes((0x40, 0x18, 0x10, 4, 0, 0, 0, 0))
    assert upload.take(expedited(0x1018, 4, b"\x01\x02")) == SdoValue(b"\x01\x02")
    # Size not indicated: all four bytes.
    assert SdoUpload(0x1000, 0).take(bytes((0x42, 0, 0x10, 0, 1, 2, 3, 4))) == SdoValue(
        b"\x01\x02\x03\x04"
    )


def test_every_broken_answer_is_a_fault_with_the_abort_to_send() -> None:
    def first(answer: bytes) -> object:
        return SdoUpload(0x1000, 0).take(answer)

    assert first(abort(0x1000, 0, 0x0602_0000)) == SdoNodeAbort(0x0602_0000)
    # A short frame, a download answer to an upload, another object.
    for answer, why in (
        (b"\x43\x00", "2 bytes"),
        (bytes((0x60, 0, 0x10, 0, 0, 0, 0, 0)), "unexpected answer 0x60"),
        (expedited(0x1001, 0, b"\x01"), "0x1001 instead"),
    ):
        step = first(answer)
        assert isinstance(step, SdoFault), answer
        assert why in step.reason
        assert step.abort_code is not None
        assert not step.bound


def test_a_segmented_upload_is_bounded_in_bytes_and_segments() -> None:
    # Announced too large: aborted at once.
    step = SdoUpload(0x1000, 0).take(bytes((0x41, 0, 0x10, 0)) + (9).to_bytes(4, "little"))
    assert step == SdoFault("a segmented upload of 9 bytes (at most 8)", ABORT_LENGTH_HIGH, True)

    # Never the last segment: aborted when more than 8 bytes came.
    upload = SdoUpload(0x1000, 0)
    step = upload.take(bytes((0x40, 0, 0x10, 0, 0, 0, 0, 0)))
    assert step == SdoNext(bytes((0x60,)) + bytes(7))
    step = upload.take(bytes((0x00,)) + bytes(range(1, 8)))
    assert step == SdoNext(bytes((0x70,)) + bytes(7))  # toggled
    step = upload.take(bytes((0x10,)) + bytes(range(1, 8)))
    assert isinstance(step, SdoFault)
    assert (step.abort_code, step.bound) == (ABORT_LENGTH_HIGH, True)

    # Empty segments for ever: aborted after two.
    upload = SdoUpload(0x1000, 0)
    upload.take(bytes((0x40, 0, 0x10, 0, 0, 0, 0, 0)))
    upload.take(bytes((0x0E,)) + bytes(7))
    step = upload.take(bytes((0x1E,)) + bytes(7))
    assert isinstance(step, SdoFault)
    assert step.bound
    assert "2 segments" in step.reason

    # The toggle bit not alternated.
    upload = SdoUpload(0x1000, 0)
    upload.take(bytes((0x40, 0, 0x10, 0, 0, 0, 0, 0)))
    step = upload.take(bytes((0x10,)) + bytes(7))
    assert isinstance(step, SdoFault)
    assert step.abort_code == ABORT_TOGGLE

    # A good one: 7 + 1 bytes, size indicated.
    upload = SdoUpload(0x1000, 0)
    upload.take(bytes((0x41, 0, 0x10, 0)) + (8).to_bytes(4, "little"))
    upload.take(bytes((0x00,)) + bytes(range(1, 8)))
    assert upload.take(bytes((0x1D, 8)) + bytes(6)) == SdoValue(bytes(range(1, 9)))


def test_a_download_is_expedited_and_checked() -> None:
    write = SdoDownload(0x1017, 0, b"\x96\x00")
    assert write.request() == bytes((0x2B, 0x17, 0x10, 0, 0x96, 0, 0, 0))
    assert write.take(bytes((0x60, 0x17, 0x10, 0)) + bytes(4)) == SdoValue(b"")
    assert isinstance(write.take(bytes((0x60, 0x18, 0x10, 0)) + bytes(4)), SdoFault)
    assert write.take(abort(0x1017, 0, 0x0800_0020)) == SdoNodeAbort(0x0800_0020)
    with pytest.raises(ValueError, match="1 to 4"):
        SdoDownload(0x1017, 0, bytes(5))


def test_an_abort_names_the_object() -> None:
    assert abort_request(0x1000, 0, ABORT_TIMED_OUT) == bytes(
        (0x80, 0x00, 0x10, 0x00, 0x00, 0x00, 0x04, 0x05)
    )


# ---------------------------------------------- canopen's errors, canopen's logs


@pytest.mark.parametrize(
    ("raised", "expected"),
    [
        (canopen.SdoAbortedError(0x0602_0000), SdoAbortError),
        (canopen.SdoCommunicationError("No SDO response received"), SdoTimeoutError),
        (canopen.SdoCommunicationError("Unexpected response 0x60"), SdoProtocolError),
        (ObjectDictionaryError("Mismatch between expected and actual data size"), SdoProtocolError),
        (struct.error("unpack_from requires a buffer of at least 1 bytes"), SdoProtocolError),
        (IndexError("index out of range"), SdoProtocolError),
        (ValueError("Value does not fit in specified type"), SdoProtocolError),
        (AssertionError("More data received than expected"), SdoProtocolError),
        (RuntimeError("All expected data has already been transmitted"), SdoProtocolError),
        (TypeError("Do not know how to encode"), SdoProtocolError),
        (CanSendError("not sent"), CanSendError),  # ours, through canopen: as it is
    ],
)
def test_whatever_canopen_raises_leaves_as_one_of_ours(
    raised: Exception, expected: type[Exception]
) -> None:
    with pytest.raises(expected) as caught, canopen_errors("SDO read of 0x1000", timeout_s=0.5):
        raise raised
    if expected is not CanSendError:
        assert caught.value.__cause__ is raised
        assert "SDO read of 0x1000" in str(caught.value)
    if isinstance(caught.value, SdoAbortError):
        assert caught.value.abort_code == 0x0602_0000


class _NoBus(canopen.Network):
    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        return None


def test_canopen_logs_no_error_for_an_abort_rodfeed_reports_itself(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """canopen's SDO client logs each abort it sends at ERROR ("Transfer aborted by
    client", three such lines at each start with a node not powered yet): lowered to
    DEBUG, and gone at INFO."""
    quiet_canopen_logs()
    quiet_canopen_logs()  # once is enough: no second filter
    logger = logging.getLogger(CANOPEN_SDO_CLIENT_LOGGER)
    assert len(logger.filters) == 1
    client = canopen.sdo.SdoClient(0x611, 0x591, LIFT_OD)
    client.network = _NoBus()
    with caplog.at_level(logging.INFO):
        client.abort(0x0504_0000)
    assert not [r for r in caplog.records if r.name.startswith("canopen")]
    with caplog.at_level(logging.DEBUG):
        client.abort(0x0504_0000)
    (record,) = [r for r in caplog.records if r.name.startswith("canopen")]
    assert record.levelno == logging.DEBUG
    # Anything else canopen says is left as it is.
    with caplog.at_level(logging.INFO):
        logging.getLogger(CANOPEN_SDO_CLIENT_LOGGER).error("Block transfer was not finished")
    assert caplog.records[-1].levelno == logging.ERROR


# ------------------------------------------------- the master against one node


async def test_a_one_byte_value_is_a_failure_of_that_node_not_an_exception(
    config: RodfeedConfig,
) -> None:
    def one_byte(node_id: int, request: bytes) -> Sequence[bytes]:
        if node_id == LIFT and command(request) == 0x40:
            return [expedited(*multiplexer(request), b"\x01")]
        return encoder_answer(request)

    async with scripted_master(config, one_byte) as (master, _):
        lift, translation = await asyncio.gather(
            master.identify(Identify(LIFT, 1, "test")),
            master.identify(Identify(TRANSLATION, 1, "test")),
        )
    assert lift.identity is None
    assert lift.failure is not None
    assert lift.failure.object == "0x1000"
    assert "an answer of 1 byte does not decode" in lift.failure.message
    assert lift.configured == ()  # nothing more asked of it
    assert translation.identity is not None
    assert translation.identity.device_type == ENCODER


def _endless(node_id: int, request: bytes) -> Sequence[bytes]:
    if node_id != LIFT:
        return encoder_answer(request)
    if command(request) == 0x40:
        return [bytes((0x40,)) + request[1:4] + bytes(4)]
    if command(request) == 0x60:
        return [bytes((request[0] & 0x10,)) + bytes(range(1, 8))]
    return []


async def test_an_endless_segmented_upload_is_aborted_at_its_bound(config: RodfeedConfig) -> None:
    async with scripted_master(config, _endless) as (master, port):
        started_s = time.monotonic()
        report = await master.identify(Identify(LIFT, 1, "test"))
        took_s = time.monotonic() - started_s
    assert report.failure is not None
    assert report.failure.abort_code == ABORT_LENGTH_HIGH
    assert "more than 8 bytes" in report.failure.message
    lift = [data for node, data in port.requests if node == LIFT]
    # Initiate, two segment requests, the abort naming 0x1000; nothing after it.
    assert [data[0] & 0xE0 for data in lift] == [0x40, 0x60, 0x60, 0x80]
    assert lift[-1] == abort_request(0x1000, 0, ABORT_LENGTH_HIGH)
    assert took_s < master.transfer_bound_s


async def test_a_transfer_that_outlasts_its_deadline_is_aborted(config: RodfeedConfig) -> None:
    """Each answer in time, the whole transfer not: aborted with 0x05040000 when the
    deadline comes, whatever the next answer would have been."""

    def slow(node_id: int, request: bytes) -> Sequence[bytes]:
        time.sleep(0.03)  # on the loop: the answer comes 30 ms late
        return _endless(node_id, request)

    async with scripted_master(config, slow, sdo_timeout_ms=1000) as (master, port):
        master.transfer_bound_s = 0.05
        report = await master.identify(Identify(LIFT, 1, "test"))
    assert report.failure is not None
    assert report.failure.abort_code == ABORT_TIMED_OUT
    assert "not done within 50 ms" in report.failure.message
    lift = [data for node, data in port.requests if node == LIFT]
    assert lift[-1] == abort_request(0x1000, 0, ABORT_TIMED_OUT)
    assert len(lift) <= MAX_EXCHANGES + 1


async def test_a_node_of_another_profile_is_not_configured(config: RodfeedConfig) -> None:
    def inclinometer(node_id: int, request: bytes) -> Sequence[bytes]:
        if command(request) == 0x40 and multiplexer(request) == (0x1000, 0):
            return [expedited(0x1000, 0, (0x0002_019A).to_bytes(4, "little"))]  # CiA 410
        return encoder_answer(request)

    async with scripted_master(config, inclinometer) as (master, port):
        report = await master.identify(Identify(LIFT, 1, "test"))
    assert report.identity is not None
    assert report.expected_device_type == ENCODER
    assert report.configured == ()
    assert not [data for _, data in port.requests if command(data) == 0x20]  # no write
    verdict = assess(report.identity, None, expected_device_type=ENCODER)
    assert verdict.kind is VerdictKind.WRONG_DEVICE
    assert "expected device type 0x00080196 (CiA 406 profile)" in verdict.message
    assert "found 0x0002019a (CiA 410 profile)" in verdict.message


async def test_the_error_register_and_the_newest_error_are_read(config: RodfeedConfig) -> None:
    def erring(node_id: int, request: bytes) -> Sequence[bytes]:
        if command(request) == 0x40:
            values = {(0x1001, 0): b"\x01", (0x1003, 0): b"\x02", (0x1003, 1): b"\x00\x50\x00\x00"}
            value = values.get(multiplexer(request))
            if value is not None:
                return [expedited(*multiplexer(request), value)]
        return encoder_answer(request)

    async with scripted_master(config, erring) as (master, _):
        report = await master.identify(Identify(LIFT, 1, "test"))
        checked = await master.check_errors(CheckErrors(LIFT, 1, "stays pre-operational"))
    assert report.errors is not None
    assert report.errors.error_register == 0x01
    assert report.errors.error_field == (0x5000,)
    assert report.errors.describe(LIFT) == (
        "node 0x11 reports error register 0x01 (generic error), newest error code "
        "0x5000: it will not start until that clears"
    )
    assert checked.errors == report.errors


async def test_answers_between_transfers_reach_no_queue(config: RodfeedConfig) -> None:
    """A node flooding its response id while no transfer of it runs: dropped, counted."""

    async with scripted_master(config, _encoder) as (master, _):
        junk = expedited(0x1000, 0, b"\x01")
        for _ in range(1000):
            master.notify(canopen_frame(LIFT, junk))
        assert master.dropped_responses == 1000
        report = await master.identify(Identify(LIFT, 1, "test"))
    assert report.identity is not None
    assert report.identity.device_type == ENCODER


def canopen_frame(node_id: int, data: bytes) -> Any:
    from drivers.can.frames import Frame  # noqa: PLC0415

    return Frame(0x580 + node_id, data)


# --------------------------------------------------------- the envelope suite

# Mostly the object asked for and the right toggle: the answers that get furthest.
_MUX_CHOICE = st.sampled_from(["right", "right", "right", "other"])
_TEMPLATE = st.one_of(
    st.just(("right",)),
    st.tuples(
        st.just("expedited"),
        st.integers(0, 3),  # bytes without data (n)
        st.booleans(),  # size indicated
        st.binary(min_size=4, max_size=4),
        _MUX_CHOICE,
    ),
    st.tuples(st.just("segmented"), st.one_of(st.none(), st.integers(0, 2**32 - 1)), _MUX_CHOICE),
    st.tuples(
        st.just("segment"),
        _MUX_CHOICE,  # "right": the toggle bit the master expects
        st.integers(0, 7),
        st.booleans(),
        st.binary(min_size=7, max_size=7),
    ),
    st.tuples(st.just("abort"), st.integers(0, 2**32 - 1), _MUX_CHOICE),
    st.tuples(st.just("command"), st.integers(0, 255), st.binary(min_size=7, max_size=7)),
    st.tuples(st.just("raw"), st.binary(min_size=0, max_size=12)),
)
# Per request: what the node sends back (nothing: silence; several: a chatty node).
_ANSWER = st.lists(_TEMPLATE, min_size=0, max_size=3)
_ENDLESS = [("segmented", None, "right"), ("segment", "right", 0, False, bytes(range(7)))]


def _frame(template: tuple[Any, ...], request: bytes) -> bytes:
    kind = template[0]
    mux = request[1:4]
    if kind == "right":
        if command(request) == 0x60:  # a segment asked for: the last, 4 bytes
            return bytes((request[0] & 0x10 | 0x07,)) + b"\x96\x01\x08\x00" + bytes(3)
        return encoder_answer(request)[0]
    if kind == "expedited":
        _, unused, sized, value, which = template
        flags = 0x42 | (unused << 2 | 0x01 if sized else 0)
        return bytes((flags,)) + (mux if which == "right" else b"\x00\x60\x00") + value
    if kind == "segmented":
        _, size, which = template
        flags = 0x40 if size is None else 0x41
        body = bytes(4) if size is None else size.to_bytes(4, "little")
        return bytes((flags,)) + (mux if which == "right" else b"\x17\x10\x00") + body
    if kind == "segment":
        _, which, unused, last, data = template
        toggle = request[0] & 0x10 if which == "right" else (request[0] & 0x10) ^ 0x10
        return bytes((toggle | unused << 1 | int(last),)) + data
    if kind == "abort":
        _, code, which = template
        return bytes((0x80,)) + (mux if which == "right" else bytes(3)) + code.to_bytes(4, "little")
    if kind == "command":
        _, first, rest = template
        return bytes((first,)) + rest
    return bytes(template[1])


@envelope(60)
@given(
    script=st.lists(_ANSWER, min_size=0, max_size=30),
    then=st.sampled_from(["right", "the last again", "silence", "endless segments"]),
    errors_too=st.booleans(),
)
def test_any_answers_end_in_a_report_within_the_bound(
    config: RodfeedConfig, script: list[list[tuple[Any, ...]]], then: str, errors_too: bool
) -> None:
    """Whatever a node sends for each request (any length, any command specifier,
    toggles, segmented, sizes, aborts, silence, several frames, garbage), and after the
    script `then` (right answers, the last answer for ever, nothing, or an endless
    segmented upload), an identification (and an errors check) ends with a report, never an
    exception, within MAX_TRANSFERS transfers each within its bound; the requests it
    makes are bounded too."""
    answers = list(script)
    last: list[tuple[Any, ...]] = answers[-1] if answers else [("right",)]

    def node(node_id: int, request: bytes) -> Sequence[bytes]:
        if command(request) == 0x80:  # the master's abort: nothing to answer
            return []
        if answers:
            templates = answers.pop(0)
        elif then == "endless segments":
            templates = [_ENDLESS[1] if command(request) == 0x60 else _ENDLESS[0]]
        else:
            templates = {"right": [("right",)], "the last again": last, "silence": []}[then]
        return [_frame(t, request) for t in templates]

    timeout_ms = 20.0

    async def body() -> None:
        async with scripted_master(config, node, sdo_timeout_ms=timeout_ms) as (master, port):
            bound_s = MAX_TRANSFERS * master.transfer_bound_s + 1.0
            report = await asyncio.wait_for(master.identify(Identify(LIFT, 1, "any")), bound_s)
            assert isinstance(report, DeviceReport)
            assert report.identity is not None or report.unanswered or report.failure
            event(
                "identified and configured"
                if report.configured
                else "identified"
                if report.identity
                else "failure"
                if report.failure
                else "unanswered"
            )
            if errors_too:
                checked = await asyncio.wait_for(
                    master.check_errors(CheckErrors(LIFT, 1, "any")), bound_s
                )
                assert checked.errors is not None or checked.problem
            requests = [data for _, data in port.requests if command(data) != 0x80]
            assert len(requests) <= 2 * MAX_TRANSFERS * MAX_EXCHANGES

    deadline.run(body(), 30.0)


def test_the_error_tree_holds_what_the_master_raises() -> None:
    assert issubclass(SdoProtocolError, SdoError)
    assert issubclass(SdoTimeoutError, SdoError)
