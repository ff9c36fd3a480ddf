"""One contract for every CAN port: python-can `virtual` here, SocketCAN on vcan0 in UML.

The socketcan variant is marked `vcan` and skips when no vcan0 exists; the runner
`tests/uml/run-vcan-tests.sh` boots a user-mode Linux kernel with CAN to run it.
Faults are injected by constructing the port with a wrapping bus, not by patching.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import can
import pytest

from config.links import CanConfig
from drivers.can import (
    CanBusOffError,
    CanClosedError,
    CanOpenError,
    CanReaderError,
    CanSendError,
    CanTxFullError,
)
from drivers.can.bus import BusLike, PythonCanPort
from drivers.can.canopen_frames import NmtState, TpdoPosition, encode_heartbeat, encode_tpdo
from drivers.can.error_frames import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_RESTARTED,
    BusErrorInfo,
    BusState,
    encode_error_frame,
)
from drivers.can.events import classify
from drivers.can.frames import CanLayout, Frame, Malformed
from tests.support import deadline
from tests.support.can_buses import INTERFACES, channel_for

# A hang is a failure, not a stuck CI job: every test of the contract within this.
DEADLINE_S = 5.0
pytestmark = pytest.mark.timeout(DEADLINE_S)


@pytest.fixture(params=INTERFACES)
def config(request: pytest.FixtureRequest) -> CanConfig:
    interface: str = request.param
    # Each virtual test gets its own channel, so no test hears another's frames.
    channel = channel_for(interface, "contract")
    return CanConfig(interface=interface, channel=channel, receive_queue_frames=4096)


def real_bus(config: CanConfig) -> Any:
    return can.Bus(interface=config.interface, channel=config.channel, ignore_config=True)


async def wait_until(condition: Callable[[], bool], timeout_s: float = 2.0) -> None:
    await deadline.eventually(condition, timeout_s, "condition")


def same_frame(received: Frame, sent: Frame) -> bool:
    return (received.arbitration_id, received.data, received.is_remote) == (
        sent.arbitration_id,
        sent.data,
        sent.is_remote,
    )


class FaultyBus:
    """Wraps a real bus; fails after some frames received or some sends."""

    def __init__(
        self,
        inner: Any,
        *,
        fail_after_rx_frames: int | None = None,
        tx_full_times: int = 0,
        tx_error: Exception | None = None,
    ) -> None:
        self.inner = inner
        self.fail_after_rx_frames = fail_after_rx_frames
        self.rx_frames = 0
        self.tx_full_left = tx_full_times
        self.tx_error = tx_error
        self.send_calls = 0

    def recv(self, timeout: float | None = None) -> Any:
        msg = self.inner.recv(timeout)
        if msg is not None:
            self.rx_frames += 1
            if self.fail_after_rx_frames is not None and self.rx_frames > self.fail_after_rx_frames:
                raise RuntimeError("reader blew up")
        return msg

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.send_calls += 1
        if self.tx_error is not None:
            raise self.tx_error
        if self.tx_full_left != 0:
            self.tx_full_left -= 1
            raise can.CanOperationError("Transmit buffer full")
        self.inner.send(msg, timeout)

    def shutdown(self) -> None:
        self.inner.shutdown()

    def fileno(self) -> int:
        return int(self.inner.fileno())


def faulty_port(config: CanConfig, **faults: Any) -> tuple[PythonCanPort, list[FaultyBus]]:
    made: list[FaultyBus] = []

    def factory() -> BusLike:
        bus = FaultyBus(real_bus(config), **faults)
        made.append(bus)
        return bus

    return PythonCanPort(config, bus_factory=factory, send_timeout_s=0.2), made


# --- the contract ----------------------------------------------------------------------


async def test_round_trip(config: CanConfig) -> None:
    async with PythonCanPort(config) as tx, PythonCanPort(config) as rx:
        before_s = time.time()
        sent = encode_tpdo(0x11, 4151)
        await tx.send(sent)
        got = await rx.recv()
        assert same_frame(got, sent)
        assert not got.is_error_frame
        assert not got.is_extended_id
        assert before_s - 1.0 <= got.timestamp_s <= time.time() + 1.0
        assert classify(got, CanLayout()) == TpdoPosition(0x11, 4151, got.timestamp_s)
        assert tx.health.tx_frames == 1
        assert rx.health.rx_frames == 1


async def test_order_is_kept(config: CanConfig) -> None:
    sent = [Frame(0x100 + (i % 0x80), i.to_bytes(2, "little")) for i in range(300)]

    async with PythonCanPort(config) as tx, PythonCanPort(config) as rx:
        for i, frame in enumerate(sent):
            await tx.send(frame)
            if i % 20 == 19:
                # Read while sending, as on a live bus: a SocketCAN receive buffer
                # holds only a few hundred frames and the kernel drops the rest.
                await asyncio.sleep(0.001)
        got = [await rx.recv() for _ in sent]
        assert [(f.arbitration_id, f.data) for f in got] == [
            (f.arbitration_id, f.data) for f in sent
        ]
        assert rx.health.rx_dropped_frames == 0


async def test_frames_iterator_ends_when_the_port_closes(config: CanConfig) -> None:
    async with PythonCanPort(config) as tx:
        rx = PythonCanPort(config)
        await rx.open()
        got: list[Frame] = []

        async def consume() -> None:
            async for frame in rx.frames():
                got.append(frame)

        consumer = asyncio.create_task(consume())
        for count in range(3):
            await tx.send(encode_tpdo(0x12, count))
        await wait_until(lambda: len(got) == 3)
        await rx.close()
        await asyncio.wait_for(consumer, 1.0)
        assert [classify(f, CanLayout()) for f in got] == [
            TpdoPosition(0x12, c, f.timestamp_s) for c, f in enumerate(got)
        ]
        assert not rx.health.is_open
        with pytest.raises(CanClosedError):
            await rx.recv()
        await rx.close()  # idempotent


async def test_send_on_a_closed_port_raises(config: CanConfig) -> None:
    port = PythonCanPort(config)
    with pytest.raises(CanClosedError):
        await port.send(encode_tpdo(0x11, 1))
    with pytest.raises(CanClosedError):
        await port.recv()


async def test_reader_exception_reaches_the_consumer(config: CanConfig) -> None:
    rx, _ = faulty_port(config, fail_after_rx_frames=2)
    async with PythonCanPort(config) as tx, rx:
        for count in range(3):
            await tx.send(encode_tpdo(0x13, count))
        # The two frames before the failure still arrive, then the failure.
        assert (await rx.recv()).data == (0).to_bytes(4, "little")
        assert (await rx.recv()).data == (1).to_bytes(4, "little")
        with pytest.raises(CanReaderError) as caught:
            await asyncio.wait_for(rx.recv(), 2.0)
        assert isinstance(caught.value.__cause__, RuntimeError)
        assert rx.health.reader_failure is not None
        # frames() raises too instead of hanging or ending quietly.
        with pytest.raises(CanReaderError):
            async for _ in rx.frames():
                pass


async def test_bounded_queue_drops_oldest_and_counts(config: CanConfig) -> None:
    small = config.model_copy(update={"receive_queue_frames": 16})
    total = 200

    async with PythonCanPort(config) as tx, PythonCanPort(small) as rx:
        for i in range(total):
            await tx.send(Frame(0x300, i.to_bytes(2, "little")))
            if i % 20 == 19:
                # Let an in-loop reader drain the kernel socket as on a live bus.
                await asyncio.sleep(0.001)
        await wait_until(lambda: rx.health.rx_frames == total)
        assert rx.health.rx_dropped_frames == total - 16
        kept = [int.from_bytes((await rx.recv()).data, "little") for _ in range(16)]
        assert kept == list(range(total - 16, total))


async def test_tx_full_is_retried_then_succeeds(config: CanConfig) -> None:
    tx, buses = faulty_port(config, tx_full_times=3)
    async with tx, PythonCanPort(config) as rx:
        await tx.send(encode_tpdo(0x11, 7))
        assert same_frame(await rx.recv(), encode_tpdo(0x11, 7))
        assert buses[0].send_calls == 4
        assert tx.health.tx_retries == 3
        assert tx.health.tx_frames == 1


async def test_tx_full_for_good_raises_after_a_bounded_wait(config: CanConfig) -> None:
    tx, _ = faulty_port(config, tx_full_times=-1)
    async with tx:
        started_s = time.monotonic()
        with pytest.raises(CanTxFullError) as caught:
            await tx.send(encode_tpdo(0x11, 7))
        waited_s = time.monotonic() - started_s
        assert 0.2 <= waited_s < 1.0
        assert isinstance(caught.value.__cause__, can.CanOperationError)
        assert tx.health.tx_failures == 1


async def test_other_send_errors_are_not_retried(config: CanConfig) -> None:
    tx, buses = faulty_port(config, tx_error=can.CanOperationError("Failed to transmit"))
    async with tx:
        with pytest.raises(CanSendError) as caught:
            await tx.send(encode_tpdo(0x11, 7))
        assert not isinstance(caught.value, CanTxFullError)
        assert buses[0].send_calls == 1
        assert tx.health.tx_retries == 0


async def test_malformed_frames_are_classified_not_raised(config: CanConfig) -> None:
    bad = [
        Frame(0x191, bytes([1, 2])),
        Frame(0x711, bytes([0x33])),
        Frame(0x210, bytes([0x09, 1, 0, 0])),
        Frame(0x210, b"", is_remote=True),
    ]

    async with PythonCanPort(config) as tx, PythonCanPort(config) as rx:
        for frame in [*bad, encode_heartbeat(0x11, NmtState.OPERATIONAL)]:
            await tx.send(frame)
        events = [classify(await rx.recv(), CanLayout()) for _ in range(len(bad) + 1)]
        assert all(isinstance(e, Malformed) for e in events[:-1]), events
        assert not isinstance(events[-1], Malformed)


async def test_error_frames_set_the_bus_state(config: CanConfig) -> None:
    passive = bytes([0, CAN_ERR_CRTL_RX_PASSIVE, 0, 0, 0, 0, 0, 0])

    async with PythonCanPort(config) as tx, PythonCanPort(config) as rx:
        initial = rx.health
        assert initial.state is BusState.ACTIVE
        await tx.send(encode_error_frame(CAN_ERR_CRTL, passive))
        first = await rx.recv()
        assert first.is_error_frame
        info = classify(first, CanLayout())
        assert isinstance(info, BusErrorInfo)
        assert info.error_passive
        states = [rx.health.state]
        await tx.send(encode_error_frame(CAN_ERR_BUSOFF))
        bus_off = classify(await rx.recv(), CanLayout())
        assert isinstance(bus_off, BusErrorInfo)
        assert (bus_off.class_bits, bus_off.data) == (CAN_ERR_BUSOFF, bytes(8))
        states.append(rx.health.state)
        await tx.send(encode_error_frame(CAN_ERR_RESTARTED))
        await rx.recv()
        states.append(rx.health.state)
        assert states == [BusState.PASSIVE, BusState.BUS_OFF, BusState.ACTIVE]
        assert rx.health.error_frames == 3


async def test_open_failure_is_translated() -> None:
    port = PythonCanPort(CanConfig(interface="no-such-interface", channel="x"))
    with pytest.raises(CanOpenError) as caught:
        await port.open()
    assert caught.value.__cause__ is not None


async def test_virtual_preserves_timestamps_when_asked() -> None:
    config = CanConfig(interface="virtual", channel=channel_for("virtual", "contract"))

    async with (
        PythonCanPort(config, preserve_timestamps=True) as tx,
        PythonCanPort(config) as rx,
    ):
        await tx.send(encode_tpdo(0x11, 1, timestamp_s=1234.5))
        assert (await rx.recv()).timestamp_s == 1234.5


async def test_send_failure_while_bus_off_says_so(config: CanConfig) -> None:
    port, _ = faulty_port(config, tx_error=can.CanOperationError("Network is down"))
    async with PythonCanPort(config) as peer, port:
        await peer.send(encode_error_frame(CAN_ERR_BUSOFF))
        await port.recv()
        assert port.health.state is BusState.BUS_OFF
        with pytest.raises(CanBusOffError, match="bus-off"):
            await port.send(encode_tpdo(0x11, 1))
