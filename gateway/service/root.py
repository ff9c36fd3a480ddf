"""The gateway service's composition root: `Gateway` builds everything from the
validated configuration and the links it is given, and owns one TaskGroup.

`Links.from_config` (gateway.links) builds the real links (tests and the demo pass a
virtual CAN port or point the robot at the fake). They are async context managers on one
exit stack: the CAN port, the CANopen master, the robot's status client and mailbox, the
MQTT link, the Sparkplug edge node (with `[sparkplug] enabled`), the metrics endpoint
(with `[metrics] enabled`). `run()` owns one TaskGroup of named tasks:

    can            frames in, through the CAN reducer (gateway.can_side)
    can-watch      time passes on a silent bus: NMT restarts of silent nodes
    can-devices    CANopen device management: each node's SDO identification and
                   configuration in a worker thread, its report back to the reducer
    robot-status   telegram updates: interlocks, pose, a stuck handshake settled
    mqtt-commands  commands from dashboards and operators (gateway.commands)
    sparkplug      the Sparkplug face, with [sparkplug] enabled: the values at the sensors'
                   rate, the commands of NCMD (gateway.telemetry.sparkplug)
    feed-cycle     one request at a time (gateway.cycle)
    publisher      state (retained), health file and rate-limited sensors
    persistence    teaching rows, calibration records and refits, in order, durably
    watchdog       systemd watchdog, fed only while the loop keeps time
    opcua          the OPC UA server: up, its values from the state at the sensors'
                   rate, down (with `[opcua] enabled`; gateway.telemetry.opcua)

The rooms: the state and why are derived by `service.state` from what the parts report;
what the service says is `gateway.telemetry.publish`; the model and the zero points in
use are `service.knowledge`; the files are `service.store`. Errors: every driver error
becomes an answer to the PLC, an event and a state; only a CAN port failure ends `run()` (with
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
from collections.abc import Callable, Coroutine, Mapping
from typing import TYPE_CHECKING, Any, Protocol

from config.base import SensorName
from config.schema import RodfeedConfig
from drivers.can.error_frames import BusState
from drivers.can.plc_frames import Outcome, PlcRequest
from drivers.can.reducer import CanReducer
from drivers.http import HttpEndpoint, HttpError, HttpLimits
from drivers.mqtt.commands import MAX_CLOCK_SKEW_S, Command
from drivers.mqtt.nonces import NONCE_FILE, NonceFile
from drivers.repeats import LoopErrors
from drivers.systemd import Notifier
from gateway import __version__
from gateway.errors import CommandError, GatewayFault
from gateway.service.can_side import CanSide
from gateway.service.commands import CommandContext, Commands
from gateway.service.cycle import FeedCycle, FeedRecord, FeedRequest
from gateway.service.feed import Decision, FeedPlanner, SensorValues
from gateway.service.knowledge import LoadedModel, ZeroPoints, read_model
from gateway.service.links import Links
from gateway.service.state import (
    Conditions,
    RobotView,
    StateView,
    derive_state,
    state_document,
)
from gateway.service.store import HEALTH_STOPPED, Persistence, StateStore
from gateway.shared.models import target_limits
from gateway.shared.poses import pose_json
from gateway.shared.rig_values import GatewayState, rig_values
from gateway.telemetry.discovery import discovery_configs
from gateway.telemetry.logs import model_line
from gateway.telemetry.metrics import GatewayMetrics, MqttView
from gateway.telemetry.payloads import tidy
from gateway.telemetry.publish import Publisher, status_line

if TYPE_CHECKING:  # imported where they are built: protobuf and asyncua only when enabled
    from gateway.telemetry.opcua import OpcUaFace
    from gateway.telemetry.sparkplug import SparkplugFace

log = logging.getLogger("rodfeed.gateway")


class Answerer(Protocol):
    """A face's answer to one of its commands (`MqttLink.answer` for MQTT)."""

    async def __call__(
        self,
        command: Command,
        *,
        ok: bool,
        result: Mapping[str, Any] | None = None,
        error: str | None = None,
    ) -> None: ...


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


class Gateway:
    # Longer than a screen: the composition root builds every part here and nowhere else, so
    # that what depends on what reads in one place.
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
            config.can,
            config.sensors,
            nmt_poll_period_s=config.service.nmt_poll_period_ms / 1e3,
            device_management=links.devices is not None,
        )
        self.tracker = self.reducer.tracker
        self.store = StateStore(config.paths.state_dir, config.sensors)
        self.state_dir = self.store.state_dir
        self.publisher = Publisher(links.mqtt, self._notifier, wall_clock)
        self.persist = Persistence()
        self.zeros = ZeroPoints(config, self.tracker)
        self.model = LoadedModel.none_yet()
        self._planner = FeedPlanner.from_config(config, None)
        self._stopping = False
        self._started = False
        # Each face's answer to its commands (`add_answerer`): MQTT's, when it is on.
        self._answerers: dict[str, Answerer] = {}
        # The OPC UA face with `[opcua] enabled` (gateway.telemetry.opcua), and its URL
        # while it serves.
        self._opcua: OpcUaFace | None = None
        self.opcua_url: str | None = None
        if links.mqtt is not None:
            self._answerers["mqtt"] = links.mqtt.answer
        # The Sparkplug B face (interfaces §15): the edge node's values from the state
        # document, its commands through a gate of its own.
        self.sparkplug: SparkplugFace | None = None
        if links.sparkplug is not None:
            from gateway.telemetry.sparkplug import SparkplugFace, sparkplug_gate  # noqa: PLC0415

            self.sparkplug = SparkplugFace(
                config, links.sparkplug, sparkplug_gate(config), wall_clock=wall_clock
            )
            self.add_answerer("sparkplug", self.sparkplug.answer)
        # The series of interfaces §11; served only with `[metrics] enabled`, counted always
        # (a few hundred ns a request), so that turning the endpoint on changes nothing else.
        self.values = rig_values(config)
        self.metrics = GatewayMetrics(self, self.values)
        self.cycle = FeedCycle(
            decide=self._decide,
            mailbox=links.mailbox,
            status=links.status,
            limits=target_limits(config),
            reporter=self,
            max_queued=config.service.max_queued_requests,
            acknowledge_timeout_s=config.robot.acknowledge_timeout_ms / 1e3,
            clock=clock,
            on_written=self.metrics.feed_latency,
        )
        self.can_side = CanSide(
            config,
            port=links.can,
            devices=links.devices,
            reducer=self.reducer,
            cycle=self.cycle,
            metrics=self.metrics,
            announcer=self,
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
        """(warnings, blocking) per sensor (see `gateway.service.knowledge.ZeroPoints`)."""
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
            can_failure=self.can_side.failure,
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
                    "failure": self.can_side.failure,
                    "malformed_frames": self.reducer.malformed,
                },
                model=self.model.info,
                warnings={**warnings, **blocking},
                last_feed=None if last is None else self.record_json(last),
                extra={
                    "version": __version__,
                    "mqtt": None if self.links.mqtt is None else self.links.mqtt.stats().as_json(),
                    # What a commissioning guide recovers its progress from (gateway.guide).
                    "teaching": self.commands.teaching_summary(),
                }
                # The edge node's session, only where there is one (docs/sparkplug.md).
                | (
                    {}
                    if self.links.sparkplug is None
                    else {"sparkplug": self.links.sparkplug.stats().as_json()}
                ),
            )
        )

    def record_json(self, record: FeedRecord) -> dict[str, Any]:
        decision = record.decision
        return {
            **record.request.fields(),
            "outcome": record.outcome_name,
            "code": None if record.outcome is None else int(record.outcome),
            "message": record.message,
            "sensors": None if decision is None else decision.sensors.as_json(),
            "target": None if record.target is None else pose_json(record.target.as_tuple()),
        }

    # --- what a scrape of /metrics reads (gateway.metrics.MetricsSource) ----------------------

    def metrics_document(self) -> Mapping[str, Any]:
        return self.state_json()

    def metrics_can_frames(self) -> Mapping[str, int]:
        return self.reducer.frames

    def metrics_mqtt(self) -> MqttView | None:
        link = self.links.mqtt
        return None if link is None else MqttView(link.connected, link.pending)

    def _build_opcua(self) -> None:
        """The OPC UA face, if enabled (gateway.telemetry.opcua, imported only then: the
        daemon without it loads no asyncua). Built before the links open, so that a
        configuration it cannot take (`OpcUaConfigError`: a certificate unreadable, a hash
        beyond bounds) ends the start (exit 2); it is served by the task ``opcua``."""
        if not self.config.opcua.enabled:
            return
        from gateway.shared.rig_values import rig_commands  # noqa: PLC0415
        from gateway.telemetry.opcua import OpcUaFace  # noqa: PLC0415

        self._opcua = OpcUaFace(
            self.config,
            self.values,
            rig_commands(),
            handle=self.commands.handle,
            document=self.state_json,
            wall=self._wall,
        )

    async def _opcua_task(self) -> None:
        """The task ``opcua``: the server up (its standard address space takes a second or
        two to load: the other tasks serve the PLC meanwhile), its values pushed at the
        sensors' rate, the server closed when the task ends. An address that cannot be
        bound, or a server asyncua cannot build, is said (log, event) and the gateway
        serves on without it, as without its metrics."""
        from drivers.opcua import OpcUaBindError, OpcUaServerError  # noqa: PLC0415

        face = self._opcua
        assert face is not None
        try:
            async with face:
                self.add_answerer("opcua", face.answer)
                self.opcua_url = face.url
                log.info("opcua: %s", face.url)
                await face.run()
        except (OpcUaBindError, OpcUaServerError) as exc:
            log.error("opcua: %s; serving without it", exc)
            self.event("fault", what="opcua", message=str(exc))
        finally:
            self.opcua_url = None
            self._answerers.pop("opcua", None)

    async def _serve_metrics(self, stack: contextlib.AsyncExitStack) -> None:
        """The endpoint, if enabled. An address that cannot be bound is said (log, event)
        and the gateway serves on without it: metrics are never worth a stopped rig."""
        metrics = self.config.metrics
        if not metrics.enabled:
            return
        limits = HttpLimits(
            max_connections=metrics.max_connections,
            max_connections_per_address=metrics.max_connections_per_address,
            idle_timeout_s=metrics.idle_timeout_s,
        )
        endpoint = HttpEndpoint(
            metrics.host, metrics.port, {"/metrics": self.metrics.page}, limits, "metrics"
        )
        try:
            await stack.enter_async_context(endpoint)
        except HttpError as exc:
            log.error("metrics: %s; serving without them", exc)
            self.event("fault", what="metrics", message=str(exc))
            return
        log.info("metrics: http://%s:%d/metrics", metrics.host, endpoint.bound_port)

    # --- what the cycle reports (gateway.cycle.Reporter) -------------------------------------

    def event(self, kind: str, **fields: Any) -> None:
        self.publisher.event(kind, **fields)

    def state_changed(self) -> None:
        state, why = derive_state(self._conditions())
        self.publisher.state(state, why, self.state_json, link=self._mqtt_problem())

    def status_line(self) -> str:
        """systemd's STATUS= now."""
        return status_line(*derive_state(self._conditions()), self._mqtt_problem())

    def _mqtt_problem(self) -> str | None:
        """Why the broker cannot be reached, for STATUS= (interfaces §10): not a reason the
        gateway is not ready (CAN is served without MQTT), but what an operator asks."""
        link = self.links.mqtt
        if link is None or link.connected or link.last_error is None:
            return None
        return f"MQTT: {link.last_error}"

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
            await self.can_side.send_answer(plc, outcome)

    async def finished(self, record: FeedRecord) -> None:
        request = record.request
        if request.plc_sequence is not None and record.outcome is not None:
            self.metrics.plc_request(request.command.name.lower(), record.name_of(record.outcome))
        command = request.reply_to
        answer = None if command is None else self._answerers.get(command.source)
        if command is None or answer is None:
            return
        ok = record.outcome is Outcome.PLACED
        await answer(
            command,
            ok=ok,
            result=tidy(self.record_json(record)),
            error=None if ok else record.message,
        )

    def add_answerer(self, source: str, answer: Answerer) -> None:
        """Where the late answer (a feed's, an unload's) of a command from `source` goes:
        each face that takes commands adds its own, so that a command is answered where
        it came from."""
        self._answerers[source] = answer

    # --- the other tasks ------------------------------------------------------------------------

    async def _mqtt_commands_task(self) -> None:
        link = self.links.mqtt
        assert link is not None
        async for command in link.commands():
            reply = await self.commands.handle(command)
            if reply is not None:
                result = None if reply.result is None else tidy(reply.result)
                await link.answer(command, ok=reply.ok, result=result, error=reply.error)

    async def _sparkplug_task(self) -> None:
        """The Sparkplug face: the state document's values at the sensors' rate (the
        edge sends the changed ones), and the commands of NCMD."""
        face = self.sparkplug
        assert face is not None
        async with asyncio.TaskGroup() as group:
            group.create_task(self._sparkplug_values(face), name="sparkplug-values")
            group.create_task(self._sparkplug_commands(face), name="sparkplug-commands")

    async def _sparkplug_values(self, face: SparkplugFace) -> None:
        period_s = 1.0 / self.config.service.sensors_rate_hz
        said = False
        while True:
            try:
                face.update(self.state_json())
            except Exception:
                # A bug in a face must not stop the gateway: said once, tried again.
                if not said:
                    log.exception("sparkplug: the values could not be taken")
                    said = True
            await asyncio.sleep(period_s)

    async def _sparkplug_commands(self, face: SparkplugFace) -> None:
        async for command in face.commands():
            reply = await self.commands.handle(command)
            if reply is not None:
                result = None if reply.result is None else tidy(reply.result)
                await face.answer(command, ok=reply.ok, result=result, error=reply.error)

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
                # The teaching file is parsed off the loop (it can be many MB).
                await asyncio.to_thread(self.commands.refresh_teaching)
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
        self._build_opcua()
        if self.links.mqtt is not None:
            # Before any command can arrive: a signed one accepted before a restart is
            # refused after it (drivers.mqtt.nonces).
            lost = self.links.mqtt.keep_nonces(self.state_dir / NONCE_FILE)
            if lost is not None:
                log.warning(
                    "command nonces: %s; signed commands timed less than %g s from now "
                    "are refused (they could be replays)",
                    lost,
                    MAX_CLOCK_SKEW_S,
                )
        if self.sparkplug is not None and self.sparkplug.gate.key is not None:
            # One record of used nonces for every face: a command signed once is carried
            # out once, whichever face it came through.
            if self.links.mqtt is not None:
                self.sparkplug.gate.nonces = self.links.mqtt.nonces
            else:
                store = NonceFile.load(
                    self.state_dir / NONCE_FILE,
                    self._wall().timestamp(),
                    max_clock_skew_s=self.sparkplug.gate.max_clock_skew_s,
                )
                self.sparkplug.gate.nonces = store
                if store.problem is not None:
                    log.warning("command nonces: %s", store.problem)
        self.zeros.use(self.store.read_calibration())
        self._use_model(read_model(self.config))
        log.info("%s", model_line(self.model.info, self.model.problem))
        warnings, blocking = self.calibration_problems()
        for name, message in {**warnings, **blocking}.items():
            self.event("calibration-warning", sensor=name, message=message)
        if self.model.problem is not None:
            self.event("model-warning", message=self.model.problem)

    async def run(self, stop: asyncio.Event) -> None:
        """Serve until `stop` is set (SIGTERM); raise GatewayFault if CAN fails. While it
        serves, the loop says a repeated error once a minute with a count (a listener
        out of file descriptors retries its accept every second)."""
        loop = asyncio.get_running_loop()
        errors = LoopErrors()
        previous = errors.install(loop)
        try:
            await self._serve(stop)
        finally:
            errors.flush()
            loop.set_exception_handler(previous)

    async def _serve(self, stop: asyncio.Event) -> None:
        self._start_up()
        # Before the first state: what a guide recovers its progress from (a thread: the
        # teaching file can be many MB).
        await asyncio.to_thread(self.commands.refresh_teaching)
        async with contextlib.AsyncExitStack() as stack:
            await stack.enter_async_context(self.links.can)
            if self.links.devices is not None:
                # After the port, so that it leaves before the port closes.
                await stack.enter_async_context(self.links.devices)
            await stack.enter_async_context(self.links.status)
            await stack.enter_async_context(self.links.mailbox)
            if self.links.mqtt is not None:
                # Queued before the link connects, so Home Assistant's configs go out with
                # the first retained state; the link re-sends them after every reconnect.
                self.publisher.discovery(discovery_configs(self.config, __version__))
                # Left first: `offline` goes out after the last events of the stop.
                await stack.enter_async_context(self.links.mqtt)
            if self.links.sparkplug is not None:
                # Left before the MQTT link: its NDEATH goes out at the start of the stop.
                await stack.enter_async_context(self.links.sparkplug)
            await self._serve_metrics(stack)
            try:
                async with asyncio.TaskGroup() as group:
                    tasks = self._start_tasks(group)
                    self._started = True
                    self.state_changed()
                    self._notifier.ready(self.status_line())
                    await stop.wait()
                    await self._stop()
                    for task in tasks:
                        task.cancel()
            except* GatewayFault as group_error:
                raise group_error.exceptions[0] from None
        # Every link closed: what `rodfeed health` finds now is a gateway that is not running
        # (not the `stopping` of the last period, nor a `degraded` of before).
        self._write_health(HEALTH_STOPPED)

    def _start_tasks(self, group: asyncio.TaskGroup) -> list[asyncio.Task[None]]:
        named: dict[str, Callable[[], Coroutine[Any, Any, None]]] = {
            "can": self.can_side.frames_task,
            "can-watch": self.can_side.watch_task,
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
        if self._opcua is not None:
            named["opcua"] = self._opcua_task
        if self.links.devices is not None:
            named["can-devices"] = self.can_side.devices_task
        if self.sparkplug is not None:
            named["sparkplug"] = self._sparkplug_task
        return [group.create_task(start(), name=name) for name, start in named.items()]

    async def _stop(self) -> None:
        self._stopping = True
        self._notifier.stopping()
        # The `state` event (state stopping) says it; a `stopping` event beside it was
        # the same news twice, with the same time (a field report).
        self.state_changed()
        # Let queued teaching rows and calibration records reach the disk.
        await self.persist.drain(5.0)
        self._write_health()
