"""The gateway service: composition root, state machine and feed cycle.

`Gateway` is built from the validated configuration and the links it is given
(`Links.from_config` builds the real ones; tests and the demo pass a virtual
CAN port or point the robot at the fake). `run()` owns one TaskGroup of named
tasks:

    can            frames in: encoders, heartbeats, PLC requests, bus errors
    can-watch      NMT restarts of silent nodes
    robot-status   telegram updates → interlocks, pose, state
    mqtt           the MQTT connection (drivers.mqtt.MqttLink.run)
    mqtt-commands  commands from dashboards
    feed-cycle     one request at a time: decide → interlocks → mailbox → arrival
    publisher      state (retained) and rate-limited sensors
    persistence    teaching rows and calibration records, in order, durably
    watchdog       systemd watchdog, fed only while the loop keeps time

States: starting → ready ⇄ feeding, degraded (something a feed needs is
missing), fault (the CAN link itself failed), stopping.

Errors: the tasks translate every driver error into an answer to the PLC, an
event and a state; only a CAN port failure ends `run()` (with `GatewayFault`),
so that systemd restarts the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import logging
import os
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from compensation.errors import CompensationError
from compensation.kinematics import Chain
from compensation.teaching import TEACHING_COLUMNS, format_teaching_row
from config.schema import RodfeedConfig, SensorConfig, SensorName
from drivers.can.bus import CanPort, PythonCanPort
from drivers.can.encoders import SENSOR_NAMES, EncoderTracker, SensorHealth
from drivers.can.frames import (
    BusErrorInfo,
    BusState,
    CanLayout,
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
from drivers.efort import (
    ArrivalTimeout,
    HandshakeTimeout,
    RobotError,
    RobotLinkError,
    RobotNotReady,
    RobotProgramError,
    TargetUnacknowledged,
)
from drivers.efort.mailbox import Command as MailboxCommand
from drivers.efort.mailbox import MailboxClient
from drivers.efort.status_client import StatusClient
from drivers.efort.telegram import Pose
from drivers.files import FileStoreError, append_durable, read_text, write_atomic
from drivers.systemd import Notifier
from gateway.feed import Decision, FeedPlanner
from gateway.offline import Predictor, fit, load_predictor, pose_json

log = logging.getLogger("rodfeed.gateway")

TEACH_EXTRA_COLUMNS = ("label", "taught_at")
CALIBRATION_FILE = "calibration.json"
TEACHING_FILE = "teach.csv"
HEALTH_FILE = "health.json"


class GatewayFault(Exception):  # noqa: N818 - a state of the service, not a bug
    """The gateway cannot go on (the CAN link failed); systemd restarts it."""


class GatewayState(StrEnum):
    STARTING = "starting"
    READY = "ready"
    FEEDING = "feeding"
    DEGRADED = "degraded"
    FAULT = "fault"
    STOPPING = "stopping"


@dataclass(frozen=True)
class FeedRequest:
    command: PlcCommand
    rod: int
    received_s: float
    plc_sequence: int | None = None  # None: from MQTT
    mqtt: Any = None  # the MQTT command to answer, if any


@dataclass
class FeedRecord:
    """What happened to one request: for state, events, tests and the demo."""

    request: FeedRequest
    outcome: Outcome | None = None
    message: str = ""
    decision: Decision | None = None
    target: Pose | None = None
    arrived: Pose | None = None
    written_s: float | None = None
    finished_s: float | None = None


@dataclass
class Links:
    """The gateway's three links to the world (the MQTT one optional)."""

    can: CanPort
    status: StatusClient
    mailbox: MailboxClient
    mqtt: Any | None = None  # drivers.mqtt.MqttLink

    @classmethod
    def from_config(cls, config: RodfeedConfig) -> Links:
        status = StatusClient(config.robot)
        mqtt = None
        if config.mqtt.enabled:
            from drivers.mqtt import MqttLink  # noqa: PLC0415 - paho only when MQTT is on

            mqtt = MqttLink(config.mqtt, config.rig_id)
        return cls(PythonCanPort(config.can), status, MailboxClient(config.robot, status), mqtt)


@dataclass
class _Health:
    can_state: BusState = BusState.ACTIVE
    can_failure: str | None = None
    malformed_frames: int = 0
    warnings: dict[str, str] = field(default_factory=dict)


def _pose_of(values: np.ndarray) -> Pose:
    return Pose(*(float(v) for v in values))


def _pose_json(pose: Pose | None) -> dict[str, float] | None:
    # The same x…c JSON (and rounding) as every other rodfeed output.
    return None if pose is None else pose_json(pose.as_tuple())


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
        self._chain = Chain.from_config(config.rig)
        self.state_dir = Path(config.paths.state_dir)
        self._model_path = Path(config.compensation.model)
        self._predictor: Predictor | None = None
        self.model_info: dict[str, Any] | None = None
        self._queue: asyncio.Queue[FeedRequest] = asyncio.Queue(maxsize=16)
        self._writes: asyncio.Queue[tuple[Callable[[], None], asyncio.Future[None]]] = (
            asyncio.Queue()
        )
        self._abort = asyncio.Event()
        self._stopping = False
        self._started = False
        self._health = _Health()
        self._current: FeedRecord | None = None
        self.history: deque[FeedRecord] = deque(maxlen=1000)
        self.latencies_s: deque[float] = deque(maxlen=100_000)
        self._mailbox_sequence: int | None = None
        self._zeroed_at: dict[str, str] = {}
        self._state_changed = asyncio.Event()
        self._last_state: GatewayState | None = None

    # --- model, calibration, state -----------------------------------------------------

    def load_model(self) -> None:
        """(Re)load the configured model; without one every feed is refused (0x84)."""
        if not self._model_path.exists():
            self._predictor, self.model_info = None, None
            self._health.warnings["model"] = f"no compensation model at {self._model_path}"
            return
        try:
            predictor = load_predictor(self.config, self._model_path)
        except CompensationError as exc:
            self._predictor, self.model_info = None, None
            self._health.warnings["model"] = str(exc)
            return
        self._predictor = predictor
        document = json.loads(read_text(self._model_path))
        self.model_info = {
            "path": str(self._model_path),
            "method": document.get("method"),
            "id": document.get("provenance", {}).get("sha256", "")[:12],
            "created_at": document.get("created_at"),
        }
        self._health.warnings.pop("model", None)

    def _planner(self) -> FeedPlanner:
        return FeedPlanner(
            self._chain, self.config.working_range, self.config.compensation.paper, self._predictor
        )

    def load_calibration(self) -> None:
        """Zero points recorded by earlier `zero` commands override the configuration."""
        path = self.state_dir / CALIBRATION_FILE
        if not path.exists():
            return
        try:
            records = json.loads(read_text(path))
        except (FileStoreError, json.JSONDecodeError) as exc:
            self._health.warnings["calibration"] = f"{path}: unreadable, ignored: {exc}"
            return
        for name in SENSOR_NAMES:
            record = records.get(name)
            if not isinstance(record, dict):
                continue
            sensor = self.tracker.calibration(name).model_copy(
                update={
                    "zero_count": int(record["zero_count"]),
                    "zero_value": float(record["zero_value"]),
                }
            )
            self.tracker.set_calibration(name, sensor)
            self._zeroed_at[name] = str(record.get("zeroed_at", ""))

    def calibration_problems(self) -> tuple[dict[str, str], dict[str, str]]:
        """(warnings, blocking) per sensor: old zero points; replaced and never zeroed."""
        warnings: dict[str, str] = {}
        blocking: dict[str, str] = {}
        today = self._wall().date()
        maintenance = self.config.maintenance
        for name in SENSOR_NAMES:
            sensor: SensorConfig = getattr(self.config.sensors, name)
            zeroed = self._zeroed_at.get(name)
            last = dt.date.fromisoformat(zeroed[:10]) if zeroed else sensor.last_calibrated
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

    def robot_ready_reason(self) -> str | None:
        if not self.links.status.connected:
            return "no status telegram from the robot controller"
        return self.links.status.interlock_reason()

    @property
    def state(self) -> GatewayState:
        if self._stopping:
            return GatewayState.STOPPING
        if self._health.can_failure is not None or self._health.can_state is BusState.BUS_OFF:
            return GatewayState.FAULT
        if not self._started:
            return GatewayState.STARTING
        if self._current is not None:
            return GatewayState.FEEDING
        snapshot = self.tracker.snapshot(self._clock())
        _, blocking = self.calibration_problems()
        if (
            not snapshot.all_ok
            or self.robot_ready_reason() is not None
            or self._predictor is None
            or blocking
        ):
            return GatewayState.DEGRADED
        return GatewayState.READY

    def state_json(self) -> dict[str, Any]:
        now = self._clock()
        snapshot = self.tracker.snapshot(now)
        status = self.links.status.latest
        warnings, blocking = self.calibration_problems()
        last = self.history[-1] if self.history else None
        return {
            "state": self.state.value,
            "time": self._wall().isoformat(timespec="milliseconds"),
            "sensors": {
                r.name: {
                    "count": r.count,
                    "value": r.value,
                    "age_ms": None if r.age_ms is None else round(r.age_ms, 1),
                    "health": r.health.value,
                    "detail": r.detail,
                    "zeroed_at": self._zeroed_at.get(r.name),
                }
                for r in snapshot.readings
            },
            "robot": {
                "connected": self.links.status.connected,
                "mode": None if status is None else status.mode.name.lower(),
                "servo": None if status is None else status.servo_enabled,
                "estop": None if status is None else not status.estop_clear,
                "alarm": None if status is None else status.alarm_active,
                "not_ready": self.robot_ready_reason(),
            },
            "can": {
                "bus": self._health.can_state.name.lower(),
                "failure": self._health.can_failure,
                "malformed_frames": self._health.malformed_frames,
            },
            "model": self.model_info,
            "warnings": {**self._health.warnings, **warnings, **blocking},
            "last_feed": None if last is None else self._record_json(last),
        }

    def _record_json(self, record: FeedRecord) -> dict[str, Any]:
        decision = record.decision
        return {
            "command": record.request.command.name.lower(),
            "source": "plc" if record.request.plc_sequence is not None else "mqtt",
            "sequence": record.request.plc_sequence,
            "rod": record.request.rod,
            "outcome": None if record.outcome is None else record.outcome.name.lower(),
            "code": None if record.outcome is None else int(record.outcome),
            "message": record.message,
            "sensors": None if decision is None else decision.sensors.as_json(),
            "target": _pose_json(record.target),
        }

    # --- publishing ----------------------------------------------------------------------

    def _event(self, kind: str, **fields: Any) -> None:
        payload = {"event": kind, "time": self._wall().isoformat(timespec="milliseconds"), **fields}
        log.info("%s", json.dumps(payload, default=str))
        if self.links.mqtt is not None:
            self.links.mqtt.publish_event(json.dumps(payload, default=str))

    def _publish_state(self) -> None:
        state = self.state
        if state is not self._last_state:
            if self._last_state is not None:
                self._event("state", previous=self._last_state.value, state=state.value)
            self._last_state = state
            self._notifier.status(f"rodfeed {state.value}")
        if self.links.mqtt is not None:
            self.links.mqtt.publish_retained("state", json.dumps(self.state_json(), default=str))

    def _publish_sensors(self) -> None:
        if self.links.mqtt is None:
            return
        snapshot = self.tracker.snapshot(self._clock())
        payload = {
            "time": self._wall().isoformat(timespec="milliseconds"),
            **{
                f"{r.name}": {
                    "value": r.value,
                    "count": r.count,
                    "age_ms": r.age_ms,
                    "health": r.health.value,
                }
                for r in snapshot.readings
            },
        }
        self.links.mqtt.publish("sensors", json.dumps(payload))

    # --- CAN -----------------------------------------------------------------------------

    async def _send_answer(self, request: PlcRequest, outcome: Outcome) -> None:
        self._requests.record_answer(answer(request, outcome), self._clock())
        try:
            await self.links.can.send(answer_frame(request, outcome, self._layout))
        except Exception as exc:  # the CAN port's errors; never lose the cycle for them
            self._event("fault", what="can-send", message=str(exc))

    async def _can_task(self) -> None:
        now = self._clock()
        for action in self.tracker.initial_actions(now):
            await self._send_nmt(action.node_id)
        try:
            async for frame in self.links.can.frames():
                await self._on_frame(frame)
        except Exception as exc:
            self._health.can_failure = f"{type(exc).__name__}: {exc}"
            self._event("fault", what="can", message=self._health.can_failure)
            self._publish_state()
            raise GatewayFault(f"CAN link failed: {exc}") from exc

    async def _send_nmt(self, node_id: int) -> None:
        try:
            await self.links.can.send(encode_nmt_start(node_id, self._layout))
        except Exception as exc:
            self._event("fault", what="nmt", node=node_id, message=str(exc))

    async def _on_frame(self, frame: Any) -> None:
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
            self._abort.set()
            await self._send_answer(request, Outcome.ABORTED)
            self._event("abort", source="plc", sequence=request.sequence)
            return
        feed = FeedRequest(request.command, request.rod_index, now, request.sequence)
        try:
            self._queue.put_nowait(feed)
        except asyncio.QueueFull:
            await self._send_answer(request, Outcome.ROBOT_NOT_READY)
            self._event(
                "refused",
                reason=int(Outcome.ROBOT_NOT_READY),
                message="too many requests queued",
                sequence=request.sequence,
            )

    async def _can_watch_task(self) -> None:
        period_s = self.config.service.nmt_poll_period_ms / 1e3
        while True:
            await asyncio.sleep(period_s)
            for action in self.tracker.poll(self._clock()):
                await self._send_nmt(action.node_id)

    # --- feed cycle ----------------------------------------------------------------------

    async def _answer(self, record: FeedRecord, outcome: Outcome, message: str = "") -> None:
        record.outcome, record.message = outcome, message or record.message
        request = record.request
        if request.plc_sequence is not None:
            plc = PlcRequest(request.command, request.plc_sequence, request.rod, 0.0)
            await self._send_answer(plc, outcome)

    async def _refuse(self, record: FeedRecord, outcome: Outcome, message: str) -> None:
        await self._answer(record, outcome, message)
        self._event(
            "refused",
            reason=int(outcome),
            reason_name=outcome.name.lower(),
            message=message,
            **self._request_fields(record.request),
        )

    def _request_fields(self, request: FeedRequest) -> dict[str, Any]:
        return {
            "command": request.command.name.lower(),
            "sequence": request.plc_sequence,
            "rod": request.rod,
            "source": "plc" if request.plc_sequence is not None else "mqtt",
        }

    async def _abortable(self, awaitable: Awaitable[Any]) -> Any:
        """Await `awaitable` unless an abort comes first (then raise CancelledError here)."""
        task = asyncio.ensure_future(awaitable)
        aborted = asyncio.create_task(self._abort.wait())
        try:
            done, _ = await asyncio.wait({task, aborted}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            aborted.cancel()
        if task in done:
            return task.result()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        raise _AbortedError

    def _next_mailbox_sequence(self) -> int:
        last = self.links.mailbox.last_sequence
        base = self._mailbox_sequence if self._mailbox_sequence is not None else (last or 0)
        self._mailbox_sequence = (base + 1) % 65536 or 1
        if self._mailbox_sequence == last:
            self._mailbox_sequence = (self._mailbox_sequence + 1) % 65536 or 1
        return self._mailbox_sequence

    async def cycle(self, request: FeedRequest) -> FeedRecord:
        """One feed or unload, from the request to the last answer."""
        record = FeedRecord(request)
        self._current = record
        self._abort.clear()
        self._event("requested", **self._request_fields(request))
        self._publish_state()
        try:
            await self._cycle(record)
        except _AbortedError:
            await self._refuse(record, Outcome.ABORTED, "aborted while waiting for the robot")
        finally:
            record.finished_s = self._clock()
            self._current = None
            self.history.append(record)
            self._publish_state()
        return record

    async def _cycle(self, record: FeedRecord) -> None:
        snapshot = self.tracker.snapshot(self._clock())
        _, blocking = self.calibration_problems()
        if blocking:
            await self._refuse(record, Outcome.IMPLAUSIBLE, "; ".join(blocking.values()))
            return
        decision = self._planner().decide(snapshot)
        record.decision = decision
        if decision.refused:
            assert decision.reason is not None
            await self._refuse(record, Outcome(decision.reason), decision.message)
            return
        assert decision.target is not None
        not_ready = self.robot_ready_reason()
        if not_ready is not None:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, not_ready)
            return
        target = _pose_of(decision.target)
        record.target = target
        command = (
            MailboxCommand.FEED
            if record.request.command is PlcCommand.FEED
            else MailboxCommand.UNLOAD
        )
        sequence = self._next_mailbox_sequence()
        self._publish_target(record, decision)

        sent: list[asyncio.Task[None]] = []

        def written() -> None:
            # The PLC hears 0x00 as soon as the target is out, before the acknowledgement.
            record.written_s = self._clock()
            self.latencies_s.append(record.written_s - record.request.received_s)
            sent.append(asyncio.create_task(self._target_sent(record, sequence, target)))

        try:
            try:
                await self._abortable(
                    self.links.mailbox.send_target(target, command, sequence, on_written=written)
                )
            finally:
                for task in sent:
                    await task
        except (RobotNotReady, TargetUnacknowledged) as exc:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, str(exc))
            return
        except HandshakeTimeout as exc:
            await self._refuse(record, Outcome.ROBOT_TIMEOUT, str(exc))
            return
        except (RobotLinkError, RobotError) as exc:
            outcome = Outcome.ROBOT_TIMEOUT if record.written_s else Outcome.ROBOT_NOT_READY
            await self._refuse(record, outcome, f"robot link: {exc}")
            return
        await self._answer(record, Outcome.ACCEPTED)
        self._event("accepted", **self._request_fields(record.request), mailbox_sequence=sequence)
        try:
            record.arrived = await self._abortable(self.links.mailbox.wait_arrival(sequence))
        except RobotNotReady as exc:
            await self._refuse(record, Outcome.ROBOT_NOT_READY, str(exc))
            return
        except (ArrivalTimeout, RobotProgramError, RobotError) as exc:
            await self._refuse(record, Outcome.ROBOT_TIMEOUT, str(exc))
            return
        await self._answer(record, Outcome.PLACED, "placed")
        self._event(
            "placed", **self._request_fields(record.request), arrived=_pose_json(record.arrived)
        )

    async def _target_sent(self, record: FeedRecord, sequence: int, target: Pose) -> None:
        await self._answer(record, Outcome.TARGET_SENT)
        self._event(
            "sent",
            **self._request_fields(record.request),
            mailbox_sequence=sequence,
            target=_pose_json(target),
        )

    def _publish_target(self, record: FeedRecord, decision: Decision) -> None:
        if self.links.mqtt is None:
            return
        assert decision.theoretical is not None
        assert decision.target is not None
        payload = {
            "time": self._wall().isoformat(timespec="milliseconds"),
            "query": decision.sensors.as_json(),
            "theoretical": _pose_json(_pose_of(decision.theoretical)),
            "corrected": _pose_json(_pose_of(decision.target)),
            "method": decision.method,
            **self._request_fields(record.request),
        }
        self.links.mqtt.publish_retained("target", json.dumps(payload))

    async def _feed_task(self) -> None:
        while True:
            request = await self._queue.get()
            record = await self.cycle(request)
            if request.mqtt is not None and self.links.mqtt is not None:
                ok = record.outcome is Outcome.PLACED
                await self.links.mqtt.answer(
                    request.mqtt,
                    ok=ok,
                    result=self._record_json(record),
                    error=None if ok else record.message,
                )

    # --- teaching and zeroing ------------------------------------------------------------

    async def _durably(self, job: Callable[[], None]) -> None:
        done: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        await self._writes.put((job, done))
        await done

    async def _persistence_task(self) -> None:
        while True:
            job, done = await self._writes.get()
            try:
                await asyncio.to_thread(job)
            except Exception as exc:
                if not done.done():
                    done.set_exception(exc)
            else:
                if not done.done():
                    done.set_result(None)
            finally:
                self._writes.task_done()

    async def teach(self, label: str = "", refit: bool = False) -> dict[str, Any]:
        """Record the corrected sensors and the robot's reported pose as a taught pose."""
        snapshot = self.tracker.snapshot(self._clock())
        refusal = snapshot.refusal()
        if refusal is not None:
            raise GatewayCommandError(f"cannot teach: {refusal.message}")
        status = self.links.status.latest
        if status is None or not self.links.status.connected:
            raise GatewayCommandError("cannot teach: no status telegram from the robot")
        if status.axes_moving:
            raise GatewayCommandError("cannot teach: the robot is moving")
        pose = status.pose
        sensors = [float(r.value) for r in snapshot.readings if r.value is not None]
        values = [pose.x_mm, pose.y_mm, pose.z_mm, pose.a_deg, pose.b_deg, pose.c_deg]
        taught_at = self._wall().isoformat(timespec="seconds")
        row = format_teaching_row(sensors, values, [label, taught_at])
        header = ",".join((*TEACHING_COLUMNS, *TEACH_EXTRA_COLUMNS)) + "\n"
        path = self.state_dir / TEACHING_FILE
        await self._durably(lambda: append_durable(path, row, header))
        point = {
            "sensors": dict(
                zip(("height_mm", "translation_mm", "angle_deg"), sensors, strict=True)
            ),
            "pose": _pose_json(pose),
            "label": label,
            "taught_at": taught_at,
            "file": str(path),
        }
        self._event("taught", **point)
        if refit:
            point["refit"] = await self.refit()
        return point

    async def refit(self) -> dict[str, Any]:
        teach_path = self.state_dir / TEACHING_FILE
        summary: dict[str, Any] = {}

        def job() -> None:
            summary.update(
                fit(
                    self.config,
                    teach_path,
                    self._model_path,
                    self.config.compensation.default_method,
                )
            )

        try:
            await self._durably(job)
        except CompensationError as exc:
            raise GatewayCommandError(f"refit failed: {exc}") from exc
        self.load_model()
        self._event("model", action="refit", **summary)
        return summary

    async def zero(self, sensor: SensorName, value: float) -> dict[str, Any]:
        """Take the sensor's current count as the zero point for `value` (method §2)."""
        reading = getattr(self.tracker.snapshot(self._clock()), sensor)
        if (
            reading.health not in (SensorHealth.OK, SensorHealth.IMPLAUSIBLE)
            or reading.count is None
        ):
            raise GatewayCommandError(f"cannot zero {sensor}: {reading.detail or reading.health}")
        old = self.tracker.calibration(sensor)
        new = old.model_copy(update={"zero_count": reading.count, "zero_value": float(value)})
        zeroed_at = self._wall().isoformat(timespec="seconds")
        path = self.state_dir / CALIBRATION_FILE
        records: dict[str, Any] = {}
        if path.exists():
            with contextlib.suppress(FileStoreError, json.JSONDecodeError):
                records = json.loads(read_text(path))
        records[sensor] = {
            "zero_count": reading.count,
            "zero_value": float(value),
            "zeroed_at": zeroed_at,
            "previous_zero_count": old.zero_count,
            "previous_zero_value": old.zero_value,
        }
        text = json.dumps(records, indent=2) + "\n"
        await self._durably(lambda: write_atomic(path, text))
        self.tracker.set_calibration(sensor, new)
        self._zeroed_at[sensor] = zeroed_at
        self._event("zeroed", sensor=sensor, **records[sensor])
        self._publish_state()
        return {"sensor": sensor, **records[sensor]}

    # --- MQTT commands -------------------------------------------------------------------

    async def _mqtt_commands_task(self) -> None:
        assert self.links.mqtt is not None
        link = self.links.mqtt
        async for command in link.commands():
            await self._on_mqtt_command(command)

    async def _on_mqtt_command(self, command: Any) -> None:
        link = self.links.mqtt
        assert link is not None
        name, payload = command.name, command.payload
        try:
            if name in ("feed", "unload"):
                kind = PlcCommand.FEED if name == "feed" else PlcCommand.UNLOAD
                request = FeedRequest(
                    kind, int(payload.get("rod") or 0), self._clock(), None, command
                )
                try:
                    self._queue.put_nowait(request)
                except asyncio.QueueFull:
                    raise GatewayCommandError("too many requests queued") from None
                return  # answered when the cycle ends
            if name == "abort":
                self._abort.set()
                self._event("abort", source="mqtt")
                result: dict[str, Any] = {"aborted": self._current is not None}
            elif name == "teach":
                result = await self.teach(
                    str(payload.get("label") or ""), bool(payload.get("refit"))
                )
            elif name == "zero":
                result = await self.zero(payload["sensor"], float(payload["value"]))
            elif name == "reload":
                self.load_model()
                self.load_calibration()
                self._publish_state()
                result = {"model": self.model_info}
            else:
                raise GatewayCommandError(f"unknown command {name!r}")
        except (GatewayCommandError, FileStoreError) as exc:
            await link.answer(command, ok=False, error=str(exc))
            return
        await link.answer(command, ok=True, result=result)

    # --- the rest ------------------------------------------------------------------------

    def _write_health(self) -> None:
        """For `rodfeed health` (the container's health check): the loop is alive."""
        path = self.state_dir / HEALTH_FILE
        tmp = path.with_suffix(".tmp")
        # Not fsynced: it is rewritten every period, and flash wears.
        tmp.write_text(
            json.dumps({"state": self.state.value, "pid": os.getpid(), "time": time.time()})
        )
        os.replace(tmp, path)

    async def _publisher_task(self) -> None:
        sensors_period_s = 1.0 / self.config.service.sensors_rate_hz
        state_period_s = self.config.service.state_period_ms / 1e3
        next_state = 0.0
        while True:
            now = self._clock()
            if now >= next_state:
                self._publish_state()
                with contextlib.suppress(OSError):
                    self._write_health()
                next_state = now + state_period_s
            self._publish_sensors()
            await asyncio.sleep(sensors_period_s)

    async def _robot_status_task(self) -> None:
        connected: bool | None = None
        interlock: str | None = None
        async for snap in self.links.status.updates():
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
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.load_calibration()
        self.load_model()
        warnings, blocking = self.calibration_problems()
        for name, message in {**warnings, **blocking}.items():
            self._event("calibration-warning", sensor=name, message=message)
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
                        group.create_task(self._feed_task(), name="feed-cycle"),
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
                    self._notifier.ready(f"rodfeed {self.state.value}")
                    stopper = group.create_task(stop.wait(), name="stop")
                    tasks.append(stopper)
                    await stopper
                    self._stopping = True
                    self._notifier.stopping()
                    self._event("stopping")
                    # Let queued teaching rows and calibration records reach the disk.
                    async with asyncio.timeout(5.0):
                        await self._writes.join()
                    if self.links.mqtt is not None:
                        await self.links.mqtt.close()
                    for task in tasks:
                        task.cancel()
            except* GatewayFault as group_error:
                raise group_error.exceptions[0] from None


class _AbortedError(Exception):
    pass


class GatewayCommandError(Exception):
    """A dashboard command that cannot be carried out now; answered with an error."""
