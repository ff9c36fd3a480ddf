"""The gateway's CAN side: the frames of the bus through the reducer
(`drivers.can.reducer`), and what its outputs mean for the rest of the gateway.

    can          frames in; a failed port ends the gateway (GatewayFault)
    can-watch    time passes on a silent bus: NMT restarts of silent nodes
    can-devices  each node's SDO identification and configuration in a worker thread
                 (`drivers.can.master`), its report back to the reducer (interfaces §9);
                 what fails in one identification is that node's, never the task's

A feed or unload request goes to the feed cycle (or is refused busy), an abort ends the
cycle's requests, a retransmission gets the answers already given. Nothing here waits
for the robot or for an SDO transfer: a request is answered from the current state.
Every NMT start is logged (debug) with its reason.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any, Protocol, assert_never

from config.schema import RodfeedConfig
from drivers.can import CanError
from drivers.can.bus import CanPort
from drivers.can.devices import CheckErrors, DeviceReport, Identify, ObjectFailure
from drivers.can.frames import Frame
from drivers.can.master import CanopenMaster
from drivers.can.plc_frames import Outcome, PlcRequest
from drivers.can.reducer import (
    Abort,
    BusChanged,
    CanReducer,
    DeviceErrorsRead,
    DeviceJudged,
    ForMaster,
    Output,
    Repeat,
    Send,
    Serve,
)
from drivers.can.watch import EmergencyFlood, EmergencyReceived, SendersDoubted
from gateway.errors import GatewayFault
from gateway.service.cycle import FeedCycle
from gateway.service.device_events import (
    emergency_event,
    errors_event,
    judged_events,
    traffic_event,
)
from gateway.telemetry.metrics import GatewayMetrics

log = logging.getLogger("rodfeed.gateway")


class Announcer(Protocol):
    """What the CAN side tells the world (the gateway)."""

    def event(self, kind: str, **fields: Any) -> None: ...

    def state_changed(self) -> None: ...


class CanSide:
    def __init__(
        self,
        config: RodfeedConfig,
        *,
        port: CanPort,
        devices: CanopenMaster | None,
        reducer: CanReducer,
        cycle: FeedCycle,
        metrics: GatewayMetrics,
        announcer: Announcer,
        clock: Callable[[], float],
    ) -> None:
        self._config = config
        self._port = port
        self._devices = devices
        self._reducer = reducer
        self._cycle = cycle
        self._metrics = metrics
        self._say = announcer
        self._clock = clock
        self._identify_queue: asyncio.Queue[Identify | CheckErrors] = asyncio.Queue()
        self.failure: str | None = None  # why the port failed, once it has

    async def send(self, frame: Frame, what: str) -> None:
        try:
            await self._port.send(frame)
        except CanError as exc:  # never lose the cycle for a frame that did not go out
            self._say.event("fault", what=what, message=str(exc))

    async def send_answer(self, request: PlcRequest, outcome: Outcome) -> None:
        await self.send(self._reducer.answer(request, outcome, self._clock()), "can-send")

    # --- the tasks ------------------------------------------------------------------------

    async def frames_task(self) -> None:
        await self._act(self._reducer.start(self._clock()))
        try:
            async for frame in self._port.frames():
                await self._act(self._reducer.step(frame, self._clock()))
        except CanError as exc:
            self.failure = f"{type(exc).__name__}: {exc}"
            self._say.event("fault", what="can", message=self.failure)
            self._say.state_changed()
            raise GatewayFault(f"CAN link failed: {exc}") from exc

    async def watch_task(self) -> None:
        """Time passes on a silent bus too: nodes that send nothing get started again."""
        period_s = self._config.service.nmt_poll_period_ms / 1e3
        while True:
            await asyncio.sleep(period_s)
            await self._act(self._reducer.tick(self._clock()))

    async def devices_task(self) -> None:
        """Each Identify of the reducer runs here, nodes side by side, never on the CAN
        task: a feed request during a transfer is answered from the current state."""
        master = self._devices
        assert master is not None

        async def identify(request: Identify | CheckErrors) -> None:
            try:
                if isinstance(request, Identify):
                    report = await master.identify(request)
                    outputs = self._reducer.identified(report, self._clock())
                else:
                    checked = await master.check_errors(request)
                    outputs = self._reducer.errors_checked(checked, self._clock())
                await self._act(outputs)
            except Exception as exc:
                # The master answers with a report, never an exception: one all the same
                # is a bug, and costs this node's identification, not the service.
                await self._device_fault(request, exc)

        async with asyncio.TaskGroup() as group:
            while True:
                request = await self._identify_queue.get()
                group.create_task(identify(request), name=f"identify-{request.node_id:#04x}")

    async def _device_fault(self, request: Identify | CheckErrors, exc: Exception) -> None:
        """An identification that raised: logged with its traceback, a `fault` event, and
        the node judged as one that could not be identified (so it is not left pending)."""
        what = f"identification of node {request.node_id:#04x} ({request.reason})"
        message = f"{what} failed: {type(exc).__name__}: {exc}"
        log.error("%s", message, exc_info=exc)
        self._say.event("fault", what="can-devices", message=message)
        if isinstance(request, Identify):
            failure = ObjectFailure(None, 0, f"internal error: {type(exc).__name__}: {exc}")
            report = DeviceReport(request.node_id, request.generation, None, failure=failure)
            try:
                await self._act(self._reducer.identified(report, self._clock()))
            except Exception:
                log.exception("judging node %#04x after its failed identification", request.node_id)
        self._say.state_changed()

    # --- the reducer's outputs ------------------------------------------------------------

    async def _act(self, outputs: list[Output]) -> None:
        for output in outputs:
            match output:
                case Send():
                    log.debug("NMT start of node %#04x: %s", output.frame.data[1], output.why)
                    await self.send(output.frame, "nmt")
                case Serve():
                    await self._on_serve(output)
                case Abort():
                    await self._on_abort(output)
                case Repeat():
                    await self._on_repeat(output)
                case BusChanged():
                    self._say.event(
                        "can-bus", state=output.state.name.lower(), detail=output.detail
                    )
                    self._say.state_changed()
                case EmergencyReceived():
                    kind, fields = emergency_event(output)
                    self._say.event(kind, **fields)
                    self._say.state_changed()
                case EmergencyFlood() | SendersDoubted():
                    kind, fields = traffic_event(output)
                    self._say.event(kind, **fields)
                    self._say.state_changed()
                case Identify() | CheckErrors():
                    # Never awaited here: the transfers run on the can-devices task.
                    self._identify_queue.put_nowait(output)
                case ForMaster():
                    if self._devices is not None:
                        self._devices.notify(output.frame)
                case DeviceJudged():
                    self._on_device_judged(output)
                case DeviceErrorsRead():
                    kind, fields = errors_event(output)
                    self._say.event(kind, **fields)
                    self._say.state_changed()
                case _:
                    assert_never(output)

    async def _on_serve(self, output: Serve) -> None:
        request = output.request
        queued = self._cycle.submit(
            request.command,
            request.rod_index,
            received_s=self._clock(),
            plc_sequence=request.sequence,
        )
        if queued is None:
            self._metrics.plc_request(request.command.name.lower(), Outcome.BUSY.name.lower())
            await self.send_answer(request, Outcome.BUSY)
            self._say.event(
                "refused",
                reason=int(Outcome.BUSY),
                reason_name=Outcome.BUSY.name.lower(),
                message=f"busy: {self._config.service.max_queued_requests} requests are "
                "already waiting",
                sequence=request.sequence,
                source="plc",
            )

    async def _on_abort(self, output: Abort) -> None:
        self._say.event("abort", source="plc", sequence=output.request.sequence)
        await self._cycle.abort("plc")
        self._metrics.plc_request("abort", Outcome.ABORTED.name.lower())
        await self.send_answer(output.request, Outcome.ABORTED)

    async def _on_repeat(self, output: Repeat) -> None:
        for previous in output.answers:
            await self.send_answer(output.request, previous.outcome)
        self._say.event(
            "retransmission",
            sequence=output.request.sequence,
            answers=[int(a.outcome) for a in output.answers],
        )

    def _on_device_judged(self, output: DeviceJudged) -> None:
        expected = getattr(self._config.sensors, output.sensor).serial_number
        for kind, fields in judged_events(output, expected):
            self._say.event(kind, **fields)
        self._say.state_changed()
