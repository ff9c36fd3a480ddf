"""The gateway service's composition root: `Gateway` builds everything from the
validated configuration and the links it is given, and owns one TaskGroup.

`Links.from_config` builds the real links (tests and the demo pass a virtual CAN port
or point the robot at the fake). `run()` owns one TaskGroup of named tasks:

    can            frames in: encoders, heartbeats, PLC requests, bus errors
    can-watch      NMT restarts of silent nodes
    robot-status   telegram updates → interlocks, pose, a stuck handshake settled
    mqtt           the MQTT connection (drivers.mqtt.MqttLink.run)
    mqtt-commands  commands from dashboards and operators (gateway.commands)
    feed-cycle     one request at a time (gateway.cycle)
    publisher      state (retained), health file and rate-limited sensors
    persistence    teaching rows, calibration records and refits, in order, durably
    watchdog       systemd watchdog, fed only while the loop keeps time

The state and why are derived by `gateway.state` from what the parts report. Errors:
every driver error becomes an answer to the PLC, an event and a state; only a CAN port
failure ends `run()` (with `GatewayFault`), so that systemd restarts the service. A
state file that cannot be read never stops it (interfaces §14): the service runs
degraded and refuses what needs the file.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from compensation.errors import CompensationError
from config.schema import SENSOR_NAMES, RodfeedConfig, SensorConfig, SensorName
from drivers.can import CanError
from drivers.can.bus import CanPort, PythonCanPort
from drivers.can.encoders import EncoderTracker
from drivers.can.frames import (
    BusErrorInfo,
    BusState,
    CanLayout,
    Frame,
    Heartbeat,
    Malformed,
    Outcome,
    PlcCommand,
    PlcRequest,
    TpdoPosition,
    classify,
    encode_nmt_start,
)
from drivers.can.plc import PlcRequestTracker, RequestKind, answer, answer_frame
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.files import FileStoreError, read_text
from drivers.mqtt import MqttLink
from drivers.mqtt.commands import Command
from drivers.systemd import Notifier
from gateway.commands import CommandContext, Commands
from gateway.cycle import FeedCycle, FeedRecord, FeedRequest
from gateway.errors import CommandError, GatewayFault
from gateway.feed import Decision, FeedPlanner, SensorValues
from gateway.offline import Predictor, load_predictor, pose_json, target_limits
from gateway.state import (
    Conditions,
    GatewayState,
    RobotView,
    StateView,
    derive_state,
    state_document,
)
from gateway.store import CalibrationRecords, StateStore, ZeroRecord

log = logging.getLogger("rodfeed.gateway")

_T = TypeVar("_T")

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


@dataclass
class _Health:
    can_state: BusState = BusState.ACTIVE
    can_failure: str | None = None
    malformed_frames: int = 0
    warnings: dict[str, str] = field(default_factory=dict)
    model_problem: str | None = "no compensation model loaded yet"
    calibration_problem: str | None = None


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
        self._layout = CanLayout.from_config(config.can, config.sensors)
        self.tracker = EncoderTracker(config.can, config.sensors)
        self._requests = PlcRequestTracker.from_config(config.can)
        self.store = StateStore(config.paths.state_dir, config.sensors)
        self.state_dir = self.store.state_dir
        self._model_path = Path(config.compensation.model)
        self._predictor: Predictor | None = None
        self._planner = FeedPlanner.from_config(config, None)
        self.model_info: dict[str, Any] | None = None
        self._writes: asyncio.Queue[tuple[Callable[[], Any], asyncio.Future[Any]]] = asyncio.Queue()
        self._stopping = False
        self._started = False
        self._health = _Health()
        self._zeroed_at: dict[str, str] = {}
        self._last_state: GatewayState | None = None
        self._last_why: tuple[str, ...] = ()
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
                persist=self._durably,
                event=self._event,
                publish_state=self._publish_state,
                reload=self.reload,
                zeroed=self._zeroed,
                clock=clock,
                wall=wall_clock,
            )
        )

    # --- what the cycle and the tests read ------------------------------------------------

    @property
    def history(self) -> deque[FeedRecord]:
        return self.cycle.history

    @property
    def latencies_s(self) -> deque[float]:
        return self.cycle.latencies_s

    async def teach(self, label: str = "", refit: bool = False) -> dict[str, Any]:
        return await self.commands.teach(label, refit)

    async def zero(self, sensor: SensorName, value: float) -> dict[str, Any]:
        return await self.commands.zero(sensor, value)

    async def refit(self) -> dict[str, Any]:
        return await self.commands.refit()

    # --- model and calibration --------------------------------------------------------------

    def _read_model(self) -> tuple[Predictor | None, dict[str, Any] | None, str | None]:
        """(predictor, info, problem) of the configured model: blocking, no state changed."""
        if not self._model_path.exists():
            return None, None, f"no compensation model at {self._model_path}"
        try:
            predictor = load_predictor(self.config, self._model_path)
            document = json.loads(read_text(self._model_path))
        except (CompensationError, FileStoreError, ValueError) as exc:
            return None, None, f"compensation model not used: {exc}"
        info = {
            "path": str(self._model_path),
            "method": document.get("method"),
            "id": str(document.get("content_sha256", ""))[:12],
            "created_at": document.get("created_at"),
        }
        return predictor, info, None

    def _use_model(
        self, predictor: Predictor | None, info: dict[str, Any] | None, problem: str | None
    ) -> None:
        self._predictor, self.model_info = predictor, info
        self._planner = FeedPlanner.from_config(self.config, predictor)
        self._health.model_problem = problem

    def _use_calibration(self, loaded: CalibrationRecords) -> None:
        """Zero points recorded by earlier `zero` commands override the configuration. A
        file that cannot be read blocks feeds (its zero points are unknown) and stays."""
        self._health.calibration_problem = loaded.problem
        if loaded.problem is not None:
            return
        for name, record in loaded.records.items():
            self._apply_zero(name, record)

    def load_model(self) -> None:
        """(Re)load the configured model; without a usable one every feed is refused (0x84)."""
        self._use_model(*self._read_model())

    def load_calibration(self) -> None:
        self._use_calibration(self.store.read_calibration())

    def _apply_zero(self, name: SensorName, record: ZeroRecord) -> None:
        sensor = self.tracker.calibration(name).model_copy(
            update={"zero_count": record.zero_count, "zero_value": record.zero_value}
        )
        self.tracker.set_calibration(name, sensor)
        self._zeroed_at[name] = record.zeroed_at

    def _zeroed(self, name: SensorName, record: ZeroRecord) -> None:
        self._apply_zero(name, record)

    async def reload(self) -> dict[str, Any]:
        """Read the model and the calibration records again, off the event loop (a large
        model takes a while to check, and CAN frames keep coming meanwhile)."""
        self._use_model(*await asyncio.to_thread(self._read_model))
        self._use_calibration(await asyncio.to_thread(self.store.read_calibration))
        return {
            "model": self.model_info,
            "model_problem": self._health.model_problem,
            "calibration_problem": self._health.calibration_problem,
        }

    def calibration_problems(self) -> tuple[dict[str, str], dict[str, str]]:
        """(warnings, blocking) per sensor: old zero points; replaced and never zeroed; an
        unreadable calibration file blocks every sensor."""
        warnings: dict[str, str] = {}
        blocking: dict[str, str] = {}
        if self._health.calibration_problem is not None:
            blocking["calibration"] = self._health.calibration_problem
        today = self._wall().date()
        maintenance = self.config.maintenance
        for name in SENSOR_NAMES:
            sensor: SensorConfig = getattr(self.config.sensors, name)
            zeroed = self._zeroed_at.get(name)
            last = _date_of(zeroed) or sensor.last_calibrated
            if sensor.replaced_at is not None and (last is None or last < sensor.replaced_at):
                blocking[name] = (
                    f"{name} sensor was replaced on {sensor.replaced_at} and has "
                    "not been zeroed since"
                )
            elif last is None:
                warnings[name] = f"{name} sensor: no calibration date recorded"
            elif maintenance.last_reassembly is not None and last < maintenance.last_reassembly:
                warnings[name] = (
                    f"{name} sensor zeroed {last}, before the rig was reassembled "
                    f"on {maintenance.last_reassembly}: zero it again"
                )
            elif (today - last).days > maintenance.calibration_max_age_days:
                warnings[name] = f"{name} sensor calibration is {(today - last).days} days old"
        return warnings, blocking

    def _decide(self) -> Decision:
        snapshot = self.tracker.snapshot(self._clock())
        _, blocking = self.calibration_problems()
        if blocking:
            values = SensorValues.from_snapshot(snapshot)
            return Decision(values, int(Outcome.IMPLAUSIBLE), "; ".join(blocking.values()))
        return self._planner.decide(snapshot)

    # --- state --------------------------------------------------------------------------------

    def robot_ready_reason(self) -> str | None:
        return self.cycle.robot_ready_reason()

    def _conditions(self) -> Conditions:
        refusal = self.tracker.snapshot(self._clock()).refusal()
        _, blocking = self.calibration_problems()
        stuck = self.cycle.stuck_sequence
        return Conditions(
            started=self._started,
            stopping=self._stopping,
            can_failure=self._health.can_failure,
            bus_off=self._health.can_state is BusState.BUS_OFF,
            feeding=self.cycle.current is not None,
            sensors=None if refusal is None else refusal.message,
            robot=self.robot_ready_reason(),
            model=self._health.model_problem,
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
        return state_document(
            StateView(
                state=state,
                why=why,
                time=self._now_text(),
                snapshot=self.tracker.snapshot(self._clock()),
                zeroed_at=self._zeroed_at,
                robot=RobotView(
                    self.links.status.connected, self.links.status.latest, self.robot_ready_reason()
                ),
                can={
                    "bus": self._health.can_state.name.lower(),
                    "failure": self._health.can_failure,
                    "malformed_frames": self._health.malformed_frames,
                },
                model=self.model_info,
                warnings={**self._health.warnings, **warnings, **blocking},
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

    def _now_text(self) -> str:
        return self._wall().isoformat(timespec="milliseconds")

    # --- publishing (the cycle's Reporter) ------------------------------------------------------

    def event(self, kind: str, **fields: Any) -> None:
        self._event(kind, **fields)

    def _event(self, kind: str, **fields: Any) -> None:
        payload = {"event": kind, "time": self._now_text(), **fields}
        text = json.dumps(payload, default=str)
        log.info("%s", text)
        if self.links.mqtt is not None:
            self.links.mqtt.publish_event(text)

    def state_changed(self) -> None:
        self._publish_state()

    def _publish_state(self) -> None:
        state, why = derive_state(self._conditions())
        if state is not self._last_state or why != self._last_why:
            if state is not self._last_state and self._last_state is not None:
                self._event("state", previous=self._last_state.value, state=state.value, why=why)
            self._last_state, self._last_why = state, why
            self._notifier.status(_status_line(state, why))
        if self.links.mqtt is not None:
            self.links.mqtt.publish_retained("state", json.dumps(self.state_json(), default=str))

    def target_chosen(self, record: FeedRecord, decision: Decision) -> None:
        if self.links.mqtt is None:
            return
        assert decision.theoretical is not None
        assert decision.target is not None
        payload = {
            "time": self._now_text(),
            "query": decision.sensors.as_json(),
            "theoretical": pose_json(decision.theoretical),
            "corrected": pose_json(decision.target),
            "method": decision.method,
            **record.request.fields(),
        }
        self.links.mqtt.publish_retained("target", json.dumps(payload))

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

    def _publish_sensors(self) -> None:
        if self.links.mqtt is None:
            return
        snapshot = self.tracker.snapshot(self._clock())
        payload: dict[str, Any] = {
            "time": self._now_text(),
            **{
                r.name: {
                    "value": r.value,
                    "count": r.count,
                    "age_ms": r.age_ms,
                    "health": r.health.value,
                }
                for r in snapshot.readings
            },
        }
        self.links.mqtt.publish("sensors", json.dumps(payload))

    # --- CAN ----------------------------------------------------------------------------------

    async def _send_answer(self, request: PlcRequest, outcome: Outcome) -> None:
        self._requests.record_answer(answer(request, outcome), self._clock())
        try:
            await self.links.can.send(answer_frame(request, outcome, self._layout))
        except CanError as exc:  # never lose the cycle for a frame that did not go out
            self._event("fault", what="can-send", message=str(exc))

    async def _send_nmt(self, node_id: int) -> None:
        try:
            await self.links.can.send(encode_nmt_start(node_id, self._layout))
        except CanError as exc:
            self._event("fault", what="nmt", node=node_id, message=str(exc))

    async def _can_task(self) -> None:
        for action in self.tracker.initial_actions(self._clock()):
            await self._send_nmt(action.node_id)
        try:
            async for frame in self.links.can.frames():
                await self._on_frame(frame)
        except CanError as exc:
            self._health.can_failure = f"{type(exc).__name__}: {exc}"
            self._event("fault", what="can", message=self._health.can_failure)
            self._publish_state()
            raise GatewayFault(f"CAN link failed: {exc}") from exc

    async def _on_frame(self, frame: Frame) -> None:
        now = self._clock()
        event = classify(frame, self._layout)
        if isinstance(event, TpdoPosition | Heartbeat):
            for action in self.tracker.observe(event, now):
                await self._send_nmt(action.node_id)
        elif isinstance(event, PlcRequest):
            await self._on_plc_request(event, now)
        elif isinstance(event, BusErrorInfo):
            state = event.state
            if state is not None and state is not self._health.can_state:
                self._health.can_state = state
                self._event("can-bus", state=state.name.lower(), detail=event.describe())
                self._publish_state()
        elif isinstance(event, Malformed):
            self._health.malformed_frames += 1

    async def _on_plc_request(self, request: PlcRequest, now: float) -> None:
        decision = self._requests.decide(request, now)
        if decision.kind is RequestKind.RETRANSMISSION:
            for previous in decision.answers:
                await self._send_answer(request, previous.outcome)
            self._event(
                "retransmission",
                sequence=request.sequence,
                answers=[int(a.outcome) for a in decision.answers],
            )
            return
        if request.command is PlcCommand.ABORT:
            self._event("abort", source="plc", sequence=request.sequence)
            await self.cycle.abort("plc")
            await self._send_answer(request, Outcome.ABORTED)
            return
        queued = self.cycle.submit(
            request.command, request.rod_index, received_s=now, plc_sequence=request.sequence
        )
        if queued is None:
            await self._send_answer(request, Outcome.BUSY)
            self._event(
                "refused",
                reason=int(Outcome.BUSY),
                reason_name=Outcome.BUSY.name.lower(),
                message=f"busy: {self.config.service.max_queued_requests} requests are "
                "already waiting",
                sequence=request.sequence,
                source="plc",
            )

    async def _can_watch_task(self) -> None:
        period_s = self.config.service.nmt_poll_period_ms / 1e3
        while True:
            await asyncio.sleep(period_s)
            for action in self.tracker.poll(self._clock()):
                await self._send_nmt(action.node_id)

    # --- persistence --------------------------------------------------------------------------

    async def _durably(self, job: Callable[[], _T]) -> _T:
        done: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        await self._writes.put((job, done))
        result: _T = await done
        return result

    async def _persistence_task(self) -> None:
        while True:
            job, done = await self._writes.get()
            try:
                result = await asyncio.to_thread(job)
            except Exception as exc:  # handed to the waiting command, which answers it
                if not done.done():
                    done.set_exception(exc)
            else:
                if not done.done():
                    done.set_result(result)
            finally:
                self._writes.task_done()

    # --- MQTT commands ------------------------------------------------------------------------

    async def _mqtt_commands_task(self) -> None:
        assert self.links.mqtt is not None
        async for command in self.links.mqtt.commands():
            await self._on_mqtt_command(command)

    async def _on_mqtt_command(self, command: Command) -> None:
        link = self.links.mqtt
        assert link is not None
        reply = await self.commands.handle(command)
        if reply is not None:
            await link.answer(command, ok=reply.ok, result=reply.result, error=reply.error)

    # --- the rest -----------------------------------------------------------------------------

    def _write_health(self) -> None:
        state, why = derive_state(self._conditions())
        with contextlib.suppress(OSError):
            self.store.write_health(state.value, "; ".join(why) or None)

    async def _publisher_task(self) -> None:
        sensors_period_s = 1.0 / self.config.service.sensors_rate_hz
        state_period_s = self.config.service.state_period_ms / 1e3
        next_state = 0.0
        while True:
            now = self._clock()
            if now >= next_state:
                self._publish_state()
                self._write_health()
                next_state = now + state_period_s
            self._publish_sensors()
            await asyncio.sleep(sensors_period_s)

    async def _robot_status_task(self) -> None:
        connected: bool | None = None
        interlock: str | None = None
        async for snap in self.links.status.updates():
            self.cycle.settle()
            reason = self.robot_ready_reason()
            if snap.connected != connected or reason != interlock:
                connected, interlock = snap.connected, reason
                self._event("robot", connected=snap.connected, not_ready=reason)
                self._publish_state()

    async def _watchdog_task(self) -> None:
        interval_s = self._notifier.watchdog_interval_s
        if interval_s is None:
            return
        period_s = interval_s / 3.0
        max_lag_s = self.config.service.max_loop_lag_ms / 1e3
        while True:
            before = time.monotonic()
            await asyncio.sleep(period_s)
            lag_s = time.monotonic() - before - period_s
            # A loop that cannot keep its own timers gets no ping: systemd restarts it.
            if lag_s < max_lag_s:
                self._notifier.watchdog()

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until `stop` is set (SIGTERM); raise GatewayFault if CAN fails."""
        self.store.prepare()
        self.load_calibration()
        self.load_model()
        warnings, blocking = self.calibration_problems()
        for name, message in {**warnings, **blocking}.items():
            self._event("calibration-warning", sensor=name, message=message)
        if self._health.model_problem is not None:
            self._event("model-warning", message=self._health.model_problem)
        async with contextlib.AsyncExitStack() as stack:
            await stack.enter_async_context(self.links.can)
            await stack.enter_async_context(self.links.status)
            await stack.enter_async_context(self.links.mailbox)
            try:
                async with asyncio.TaskGroup() as group:
                    tasks: list[asyncio.Task[Any]] = [
                        group.create_task(self._can_task(), name="can"),
                        group.create_task(self._can_watch_task(), name="can-watch"),
                        group.create_task(self._robot_status_task(), name="robot-status"),
                        group.create_task(self.cycle.run(), name="feed-cycle"),
                        group.create_task(self._publisher_task(), name="publisher"),
                        group.create_task(self._persistence_task(), name="persistence"),
                        group.create_task(self._watchdog_task(), name="watchdog"),
                    ]
                    if self.links.mqtt is not None:
                        tasks.append(group.create_task(self.links.mqtt.run(), name="mqtt"))
                        tasks.append(
                            group.create_task(self._mqtt_commands_task(), name="mqtt-commands")
                        )
                    self._started = True
                    self._publish_state()
                    state, why = derive_state(self._conditions())
                    self._notifier.ready(_status_line(state, why))
                    stopper = group.create_task(stop.wait(), name="stop")
                    tasks.append(stopper)
                    await stopper
                    self._stopping = True
                    self._notifier.stopping()
                    self._event("stopping")
                    # Let queued teaching rows and calibration records reach the disk.
                    async with asyncio.timeout(5.0):
                        await self._writes.join()
                    self._write_health()
                    if self.links.mqtt is not None:
                        await self.links.mqtt.close()
                    for task in tasks:
                        task.cancel()
            except* GatewayFault as group_error:
                raise group_error.exceptions[0] from None


def _status_line(state: GatewayState, why: tuple[str, ...]) -> str:
    return f"rodfeed {state.value}" + (f": {'; '.join(why)}" if why else "")


def _date_of(text: str | None) -> dt.date | None:
    if not text:
        return None
    try:
        return dt.date.fromisoformat(text[:10])
    except ValueError:
        return None
