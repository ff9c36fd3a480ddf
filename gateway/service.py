"""The gateway service's composition root: `Gateway` builds everything from the
validated configuration and the links it is given, and owns one TaskGroup.

`Links.from_config` builds the real links (tests and the demo pass a virtual CAN port
or point the robot at the fake). They are async context managers on one exit stack:
the CAN port, the robot's status client and mailbox, the MQTT link. `run()` owns one
TaskGroup of named tasks:

    can            frames in, through the CAN reducer (drivers.can.reducer)
    can-watch      time passes on a silent bus: NMT restarts of silent nodes
    robot-status   telegram updates: interlocks, pose, a stuck handshake settled
    mqtt-commands  commands from dashboards and operators (gateway.commands)
    feed-cycle     one request at a time (gateway.cycle)
    publisher      state (retained), health file and rate-limited sensors
    persistence    teaching rows, calibration records and refits, in order, durably
    watchdog       systemd watchdog, fed only while the loop keeps time

The rooms: the state and why are derived by `gateway.state` from what the parts report;
what the service says is `gateway.publish`; the model and the zero points in use are
`gateway.knowledge`; the files are `gateway.store`. Errors: every driver error becomes
an answer to the PLC, an event and a state; only a CAN port failure ends `run()` (with
`GatewayFault`), so that systemd restarts the service. A state file that cannot be read
never stops it (interfaces §14): the service runs degraded and refuses what needs it.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import time
from collections import deque
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Any, assert_never

from config.schema import RodfeedConfig, SensorName
from drivers.can import CanError
from drivers.can.bus import CanPort, PythonCanPort
from drivers.can.frames import BusState, Frame, Outcome, PlcRequest
from drivers.can.reducer import Abort, BusChanged, CanReducer, Output, Repeat, Send, Serve
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.mqtt import MqttLink
from drivers.systemd import Notifier
from gateway.commands import CommandContext, Commands
from gateway.cycle import FeedCycle, FeedRecord, FeedRequest
from gateway.errors import CommandError, GatewayFault
from gateway.feed import Decision, FeedPlanner, SensorValues
from gateway.knowledge import LoadedModel, ZeroPoints, read_model
from gateway.offline import pose_json, target_limits
from gateway.publish import Publisher, status_line
from gateway.state import (
    Conditions,
    GatewayState,
    RobotView,
    StateView,
    derive_state,
    state_document,
)
from gateway.store import Persistence, StateStore

log = logging.getLogger("rodfeed.gateway")

# Kept for callers of the first version (tests, the demo): the names moved to their rooms.
GatewayCommandError = CommandError
__all__ = [
    "FeedRecord",
    "FeedRequest",
    "Gateway",
    "GatewayCommandError",
    "GatewayFault",
    "GatewayState",
    "Links",
]


@dataclass
class Links:
    """The gateway's links to the world (the MQTT one optional)."""

    can: CanPort
    status: StatusClient
    mailbox: MailboxClient
    mqtt: MqttLink | None = None

    @classmethod
    def from_config(cls, config: RodfeedConfig) -> Links:
        status = StatusClient(config.robot)
        mqtt = MqttLink(config.mqtt, config.rig_id) if config.mqtt.enabled else None
        return cls(PythonCanPort(config.can), status, MailboxClient(config.robot, status), mqtt)


class Gateway:
    def __init__(
        self,
        config: RodfeedConfig,
        links: Links,
        *,
        clock: Callable[[], float] = time.monotonic,
        notifier: Notifier | None = None,
        wall_clock: Callable[[], dt.datetime] = lambda: dt.datetime.now(dt.UTC),
    ) -> None:
        self.config = config
        self.links = links
        self._clock = clock
        self._wall = wall_clock
        self._notifier = notifier or Notifier()
        self.reducer = CanReducer(
            config.can, config.sensors, nmt_poll_period_s=config.service.nmt_poll_period_ms / 1e3
        )
        self.tracker = self.reducer.tracker
        self.store = StateStore(config.paths.state_dir, config.sensors)
        self.state_dir = self.store.state_dir
        self.publisher = Publisher(links.mqtt, self._notifier, wall_clock)
        self.persist = Persistence()
        self.zeros = ZeroPoints(config, self.tracker)
        self.model = LoadedModel.none_yet()
        self._planner = FeedPlanner.from_config(config, None)
        self._can_failure: str | None = None
        self._stopping = False
        self._started = False
        self.cycle = FeedCycle(
            decide=self._decide,
            mailbox=links.mailbox,
            status=links.status,
            limits=target_limits(config),
            reporter=self,
            max_queued=config.service.max_queued_requests,
            acknowledge_timeout_s=config.robot.acknowledge_timeout_ms / 1e3,
            clock=clock,
        )
        self.commands = Commands(
            CommandContext(
                config=config,
                tracker=self.tracker,
                status=links.status,
                store=self.store,
                cycle=self.cycle,
                persist=self.persist,
                event=self.event,
                publish_state=self.state_changed,
                reload=self.reload,
                zeroed=self.zeros.apply,
                clock=clock,
                wall=wall_clock,
            )
        )

    # --- what the cycle, the commands and the tests read ------------------------------------

    @property
    def history(self) -> deque[FeedRecord]:
        return self.cycle.history

    @property
    def latencies_s(self) -> deque[float]:
        return self.cycle.latencies_s

    @property
    def model_info(self) -> dict[str, Any] | None:
        return self.model.info

    async def teach(self, label: str = "", refit: bool = False) -> dict[str, Any]:
        return await self.commands.teach(label, refit)

    async def zero(self, sensor: SensorName, value: float) -> dict[str, Any]:
        return await self.commands.zero(sensor, value)

    def robot_ready_reason(self) -> str | None:
        return self.cycle.robot_ready_reason()

    def calibration_problems(self) -> tuple[dict[str, str], dict[str, str]]:
        """(warnings, blocking) per sensor (see `gateway.knowledge.ZeroPoints`)."""
        return self.zeros.problems(self._wall().date())

    # --- the model and the zero points ------------------------------------------------------

    def _use_model(self, model: LoadedModel) -> None:
        self.model = model
        self._planner = FeedPlanner.from_config(self.config, model.predictor)

    async def reload(self) -> dict[str, Any]:
        """Read the model and the calibration records again, off the event loop (a large
        model takes a while to check, and CAN frames keep coming meanwhile)."""
        self._use_model(await asyncio.to_thread(read_model, self.config))
        self.zeros.use(await asyncio.to_thread(self.store.read_calibration))
        return {
            "model": self.model.info,
            "model_problem": self.model.problem,
            "calibration_problem": self.zeros.problem,
        }

    def _decide(self) -> Decision:
        snapshot = self.tracker.snapshot(self._clock())
        _, blocking = self.calibration_problems()
        if blocking:
            values = SensorValues.from_snapshot(snapshot)
            return Decision(values, int(Outcome.IMPLAUSIBLE), "; ".join(blocking.values()))
        return self._planner.decide(snapshot)

    # --- state ------------------------------------------------------------------------------

    def _conditions(self) -> Conditions:
        refusal = self.tracker.snapshot(self._clock()).refusal()
        _, blocking = self.calibration_problems()
        stuck = self.cycle.stuck_sequence
        return Conditions(
            started=self._started,
            stopping=self._stopping,
            can_failure=self._can_failure,
            bus_off=self.reducer.bus_state is BusState.BUS_OFF,
            feeding=self.cycle.current is not None,
            sensors=None if refusal is None else refusal.message,
            robot=self.robot_ready_reason(),
            model=self.model.problem,
            calibration=tuple(blocking.values()),
            handshake=None
            if stuck is None
            else f"target sequence {stuck} was never acknowledged; waiting for the robot "
            "to be idle",
        )

    @property
    def state(self) -> GatewayState:
        return derive_state(self._conditions())[0]

    def state_json(self) -> dict[str, Any]:
        state, why = derive_state(self._conditions())
        warnings, blocking = self.calibration_problems()
        last = self.history[-1] if self.history else None
        status = self.links.status
        return state_document(
            StateView(
                state=state,
                why=why,
                time=self.publisher.now_text(),
                snapshot=self.tracker.snapshot(self._clock()),
                zeroed_at=self.zeros.zeroed_at,
                robot=RobotView(status.connected, status.latest, self.robot_ready_reason()),
                can={
                    "bus": self.reducer.bus_state.name.lower(),
                    "failure": self._can_failure,
                    "malformed_frames": self.reducer.malformed,
                },
                model=self.model.info,
                warnings={**warnings, **blocking},
                last_feed=None if last is None else self.record_json(last),
            )
        )

    def record_json(self, record: FeedRecord) -> dict[str, Any]:
        decision = record.decision
        return {
            **record.request.fields(),
            "outcome": None if record.outcome is None else record.outcome.name.lower(),
            "code": None if record.outcome is None else int(record.outcome),
            "message": record.message,
            "sensors": None if decision is None else decision.sensors.as_json(),
            "target": None if record.target is None else pose_json(record.target.as_tuple()),
        }

    # --- what the cycle reports (gateway.cycle.Reporter) -------------------------------------

    def event(self, kind: str, **fields: Any) -> None:
        self.publisher.event(kind, **fields)

    def state_changed(self) -> None:
        state, why = derive_state(self._conditions())
        self.publisher.state(state, why, self.state_json())

    def target_chosen(self, record: FeedRecord, decision: Decision) -> None:
        assert decision.theoretical is not None
        assert decision.target is not None
        self.publisher.target(
            {
                "query": decision.sensors.as_json(),
                "theoretical": pose_json(decision.theoretical),
                "corrected": pose_json(decision.target),
                "method": decision.method,
                **record.request.fields(),
            }
        )

    async def answer(self, record: FeedRecord, outcome: Outcome, message: str = "") -> None:
        record.outcome, record.message = outcome, message or record.message
        request = record.request
        if request.plc_sequence is not None:
            plc = PlcRequest(request.command, request.plc_sequence, request.rod, 0.0)
            await self._send_answer(plc, outcome)

    async def finished(self, record: FeedRecord) -> None:
        command = record.request.mqtt
        if command is None or self.links.mqtt is None:
            return
        ok = record.outcome is Outcome.PLACED
        await self.links.mqtt.answer(
            command, ok=ok, result=self.record_json(record), error=None if ok else record.message
        )

    # --- CAN ----------------------------------------------------------------------------------

    async def _send(self, frame: Frame, what: str) -> None:
        try:
            await self.links.can.send(frame)
        except CanError as exc:  # never lose the cycle for a frame that did not go out
            self.event("fault", what=what, message=str(exc))

    async def _send_answer(self, request: PlcRequest, outcome: Outcome) -> None:
        await self._send(self.reducer.answer(request, outcome, self._clock()), "can-send")

    async def _can_task(self) -> None:
        await self._act(self.reducer.start(self._clock()))
        try:
            async for frame in self.links.can.frames():
                await self._act(self.reducer.step(frame, self._clock()))
        except CanError as exc:
            self._can_failure = f"{type(exc).__name__}: {exc}"
            self.event("fault", what="can", message=self._can_failure)
            self.state_changed()
            raise GatewayFault(f"CAN link failed: {exc}") from exc

    async def _can_watch_task(self) -> None:
        """Time passes on a silent bus too: nodes that send nothing get started again."""
        period_s = self.config.service.nmt_poll_period_ms / 1e3
        while True:
            await asyncio.sleep(period_s)
            await self._act(self.reducer.tick(self._clock()))

    async def _act(self, outputs: list[Output]) -> None:
        for output in outputs:
            match output:
                case Send():
                    await self._on_send(output)
                case Serve():
                    await self._on_serve(output)
                case Abort():
                    await self._on_abort(output)
                case Repeat():
                    await self._on_repeat(output)
                case BusChanged():
                    await self._on_bus_changed(output)
                case _:
                    assert_never(output)

    async def _on_send(self, output: Send) -> None:
        await self._send(output.frame, "nmt")

    async def _on_serve(self, output: Serve) -> None:
        request = output.request
        queued = self.cycle.submit(
            request.command,
            request.rod_index,
            received_s=self._clock(),
            plc_sequence=request.sequence,
        )
        if queued is None:
            await self._send_answer(request, Outcome.BUSY)
            self.event(
                "refused",
                reason=int(Outcome.BUSY),
                reason_name=Outcome.BUSY.name.lower(),
                message=f"busy: {self.config.service.max_queued_requests} requests are "
                "already waiting",
                sequence=request.sequence,
                source="plc",
            )

    async def _on_abort(self, output: Abort) -> None:
        self.event("abort", source="plc", sequence=output.request.sequence)
        await self.cycle.abort("plc")
        await self._send_answer(output.request, Outcome.ABORTED)

    async def _on_repeat(self, output: Repeat) -> None:
        for previous in output.answers:
            await self._send_answer(output.request, previous.outcome)
        self.event(
            "retransmission",
            sequence=output.request.sequence,
            answers=[int(a.outcome) for a in output.answers],
        )

    async def _on_bus_changed(self, output: BusChanged) -> None:
        self.event("can-bus", state=output.state.name.lower(), detail=output.detail)
        self.state_changed()

    # --- the other tasks ------------------------------------------------------------------------

    async def _mqtt_commands_task(self) -> None:
        link = self.links.mqtt
        assert link is not None
        async for command in link.commands():
            reply = await self.commands.handle(command)
            if reply is not None:
                await link.answer(command, ok=reply.ok, result=reply.result, error=reply.error)

    def _write_health(self, state: str | None = None) -> None:
        derived, why = derive_state(self._conditions())
        with contextlib.suppress(OSError):
            self.store.write_health(state or derived.value, "; ".join(why) or None)

    async def _publisher_task(self) -> None:
        sensors_period_s = 1.0 / self.config.service.sensors_rate_hz
        state_period_s = self.config.service.state_period_ms / 1e3
        next_state = 0.0
        while True:
            now = self._clock()
            if now >= next_state:
                self.state_changed()
                self._write_health()
                next_state = now + state_period_s
            if self.links.mqtt is not None:
                self.publisher.sensors(self.tracker.snapshot(self._clock()))
            await asyncio.sleep(sensors_period_s)

    async def _robot_status_task(self) -> None:
        connected: bool | None = None
        interlock: str | None = None
        async for snap in self.links.status.updates():
            self.cycle.settle()
            reason = self.robot_ready_reason()
            if snap.connected != connected or reason != interlock:
                connected, interlock = snap.connected, reason
                self.event("robot", connected=snap.connected, not_ready=reason)
                self.state_changed()

    def _start_up(self) -> None:
        """Before serving: the state directory, the zero points, the model (blocking; the
        links are not open yet)."""
        self.store.prepare()
        self.zeros.use(self.store.read_calibration())
        self._use_model(read_model(self.config))
        warnings, blocking = self.calibration_problems()
        for name, message in {**warnings, **blocking}.items():
            self.event("calibration-warning", sensor=name, message=message)
        if self.model.problem is not None:
            self.event("model-warning", message=self.model.problem)

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until `stop` is set (SIGTERM); raise GatewayFault if CAN fails."""
        self._start_up()
        async with contextlib.AsyncExitStack() as stack:
            await stack.enter_async_context(self.links.can)
            await stack.enter_async_context(self.links.status)
            await stack.enter_async_context(self.links.mailbox)
            if self.links.mqtt is not None:
                # Left first: `offline` goes out after the last events of the stop.
                await stack.enter_async_context(self.links.mqtt)
            try:
                async with asyncio.TaskGroup() as group:
                    tasks = self._start_tasks(group)
                    self._started = True
                    self.state_changed()
                    self._notifier.ready(status_line(*derive_state(self._conditions())))
                    await stop.wait()
                    await self._stop()
                    for task in tasks:
                        task.cancel()
            except* GatewayFault as group_error:
                raise group_error.exceptions[0] from None

    def _start_tasks(self, group: asyncio.TaskGroup) -> list[asyncio.Task[None]]:
        named: dict[str, Callable[[], Coroutine[Any, Any, None]]] = {
            "can": self._can_task,
            "can-watch": self._can_watch_task,
            "robot-status": self._robot_status_task,
            "feed-cycle": self.cycle.run,
            "publisher": self._publisher_task,
            "persistence": self.persist.run,
            "watchdog": lambda: self._notifier.keep_watchdog(
                self.config.service.max_loop_lag_ms / 1e3
            ),
        }
        if self.links.mqtt is not None:
            named["mqtt-commands"] = self._mqtt_commands_task
        return [group.create_task(start(), name=name) for name, start in named.items()]

    async def _stop(self) -> None:
        self._stopping = True
        self._notifier.stopping()
        self.event("stopping")
        self.state_changed()
        # Let queued teaching rows and calibration records reach the disk.
        await self.persist.drain(5.0)
        self._write_health()
