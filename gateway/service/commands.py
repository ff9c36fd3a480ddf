"""The gateway's commands: teach, zero, refit, reload, and the MQTT command dispatch.

What may arrive is decided before anything here runs (`drivers.mqtt.commands.
CommandGate`: sizes, fields, what the configuration enables, signatures). Each handler
takes a typed command and returns the JSON-ready result, or raises `CommandError`
(answered with the error; nothing changed). `DISPATCH` is the one table from a command
name to its handler; `feed` and `unload` are answered when their cycle ends, `abort` at
once.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from compensation.errors import CompensationError
from config.base import SENSOR_VALUE_KEYS, SensorName
from config.schema import RodfeedConfig
from drivers.can.encoders import EncoderTracker, SensorHealth
from drivers.can.plc_frames import PlcCommand
from drivers.efort.status_client import StatusClient
from drivers.files import FileStoreError
from drivers.mqtt.commands import Command, MotionFields, TeachFields, ZeroFields
from gateway.errors import CommandError
from gateway.service.cycle import FeedCycle
from gateway.service.refit import fit_apart
from gateway.service.store import StateStore, ZeroRecord, identity_fields
from gateway.service.taught import TeachingSummary, find_taught
from gateway.shared.fitting import too_far_to_teach
from gateway.shared.poses import pose_json

log = logging.getLogger("rodfeed.gateway")

_T = TypeVar("_T")


class Persist(Protocol):
    """Runs blocking file I/O on the gateway's persistence task, in order."""

    def __call__(self, job: Callable[[], _T]) -> Awaitable[_T]: ...


@dataclass
class CommandContext:
    """The parts of the gateway that commands act on."""

    config: RodfeedConfig
    tracker: EncoderTracker
    status: StatusClient
    store: StateStore
    cycle: FeedCycle
    persist: Persist
    event: Callable[..., None]
    publish_state: Callable[[], None]
    reload: Callable[[], Awaitable[dict[str, Any]]]
    zeroed: Callable[[SensorName, ZeroRecord], None]
    clock: Callable[[], float]
    wall: Callable[[], dt.datetime]


class Commands:
    def __init__(self, context: CommandContext) -> None:
        self._c = context
        self._teaching = TeachingSummary(context.store.teaching_path, context.config.sensors)

    def teaching_summary(self) -> dict[str, Any]:
        """The teaching file's rows, labels and taught positions, for the `state` document
        (as the last `refresh_teaching` read them: no I/O)."""
        return self._teaching.get()

    def refresh_teaching(self) -> None:
        """Read the teaching file again if it changed (blocking: in a thread)."""
        self._teaching.refresh()

    # -- teach -------------------------------------------------------------------------

    # Longer than a screen: the teach command's checks in the order they refuse (idempotence,
    # readiness, sensors, robot pose, distance), then one durable append.
    async def teach(self, label: str = "", refit: bool = False) -> dict[str, Any]:
        """Record the corrected sensors and the robot's reported pose as a taught pose.

        Idempotent by label: a label already in the teaching file is answered with its
        row and `already_taught`, whatever the rig and the robot do now, and nothing is
        appended (a guide that restarts, or a command delivered twice, repeats no pose)."""
        c = self._c
        path = c.store.teaching_path
        sensors_cfg = c.config.sensors
        # Looked up first, on the persistence task (after every append queued before it),
        # so that a taught label is answered even while the robot moves.
        existing = await c.persist(lambda: find_taught(path, label, sensors_cfg))
        if existing is not None:
            return await self._already_taught(existing, refit)
        snapshot = c.tracker.snapshot(c.clock())
        refusal = snapshot.refusal()
        if refusal is not None:
            raise CommandError(f"cannot teach: {refusal.message}")
        status = c.status.latest
        if c.status.current_pose() is None or status is None:
            raise CommandError("cannot teach: no fresh status telegram from the robot")
        if status.axes_moving:
            raise CommandError("cannot teach: the robot is moving")
        pose = status.pose
        sensors = [float(r.value) for r in snapshot.readings if r.value is not None]
        far = too_far_to_teach(c.config, sensors, pose.as_tuple())
        if far is not None:
            where = dict(zip(SENSOR_VALUE_KEYS, sensors, strict=True))
            c.event(
                "teach-refused",
                label=label,
                reason=far,
                sensors=where,
                pose=pose_json(pose.as_tuple()),
            )
            raise CommandError(f"cannot teach: {far}; nothing was written")
        taught_at = c.wall().isoformat(timespec="seconds")

        def record() -> dict[str, Any] | None:
            # Again in the same job as the append: a second teach of the label that was
            # queued meanwhile finds the first one's row.
            found = find_taught(path, label, sensors_cfg)
            if found is None:
                c.store.append_taught(sensors, pose.as_tuple(), label=label, taught_at=taught_at)
                self._teaching.refresh()  # here, off the loop: the next state counts the row
            return found

        existing = await c.persist(record)
        if existing is not None:
            return await self._already_taught(existing, refit)
        point: dict[str, Any] = {
            "sensors": dict(zip(SENSOR_VALUE_KEYS, sensors, strict=True)),
            "pose": pose_json(pose.as_tuple()),
            "label": label,
            "taught_at": taught_at,
            "file": str(path),
        }
        c.event("taught", **point)
        point["already_taught"] = False
        if refit:
            point["refit"] = await self.refit()
        return point

    async def _already_taught(self, row: dict[str, Any], refit: bool) -> dict[str, Any]:
        answer = {**row, "already_taught": True}
        if refit:
            answer["refit"] = await self.refit()
        return answer

    # -- refit, reload -----------------------------------------------------------------

    async def refit(self) -> dict[str, Any]:
        c = self._c
        if c.config.compensation.model_key_file:
            # The rig holds only the public key: what it fitted could not be signed, and
            # would replace the signed model in use with one that is refused.
            raise CommandError(
                "refit refused: [compensation] model_key_file is set and the rig cannot "
                "sign a model; fit and sign it on the authority's machine (rodfeed fit "
                "--sign-key), install it, then reload"
            )
        teach_path = c.store.teaching_path
        model_path = Path(c.config.compensation.model)

        def job() -> dict[str, Any]:
            # In a process of its own: a fit in this one would hold the GIL from the
            # CAN handling (gateway.refit). On the persistence task, as teaching rows.
            method = c.config.compensation.default_method
            return fit_apart(c.config, teach_path, model_path, method)

        try:
            summary = await c.persist(job)
        except CompensationError as exc:
            raise CommandError(f"refit failed: {exc}") from exc
        loaded = await c.reload()
        c.event("model", action="refit", **summary)
        return {**summary, "loaded": loaded}

    # -- zero --------------------------------------------------------------------------

    async def zero(self, sensor: SensorName, value: float) -> dict[str, Any]:
        """Take the sensor's current count as the zero point for `value` (method §2)."""
        c = self._c
        reading = getattr(c.tracker.snapshot(c.clock()), sensor)
        if (
            reading.health not in (SensorHealth.OK, SensorHealth.IMPLAUSIBLE)
            or reading.count is None
        ):
            raise CommandError(f"cannot zero {sensor}: {reading.detail or reading.health}")
        old = c.tracker.calibration(sensor)
        if not old.min_value <= value <= old.max_value:
            raise CommandError(
                f"cannot zero {sensor} at {value:g} {old.unit}: outside its plausible range "
                f"{old.min_value:g}..{old.max_value:g}"
            )
        record = ZeroRecord(
            zero_count=reading.count,
            zero_value=float(value),
            zeroed_at=c.wall().isoformat(timespec="seconds"),
            previous_zero_count=old.zero_count,
            previous_zero_value=old.zero_value,
            **identity_fields(reading.identity),
        )
        await c.persist(lambda: c.store.record_zero(sensor, record))
        c.zeroed(sensor, record)
        fields = record.model_dump()
        c.event("zeroed", sensor=sensor, **fields)
        c.publish_state()
        return {"sensor": sensor, **fields}

    # -- the dispatch of every face's commands ---------------------------------------

    async def _motion(self, command: Command) -> dict[str, Any] | None:
        assert isinstance(command.fields, MotionFields)
        kind = PlcCommand.FEED if command.name == "feed" else PlcCommand.UNLOAD
        request = self._c.cycle.submit(
            kind, command.fields.rod or 0, received_s=self._c.clock(), reply_to=command
        )
        if request is None:
            raise CommandError("gateway busy: too many requests queued")
        return None  # answered when the cycle ends

    async def _abort(self, command: Command) -> dict[str, Any] | None:
        self._c.event("abort", source=command.source)
        ended = await self._c.cycle.abort(command.source)
        return {"aborted": ended}

    async def _teach(self, command: Command) -> dict[str, Any] | None:
        assert isinstance(command.fields, TeachFields)
        return await self.teach(command.fields.label or "", bool(command.fields.refit))

    async def _zero(self, command: Command) -> dict[str, Any] | None:
        assert isinstance(command.fields, ZeroFields)
        return await self.zero(command.fields.sensor, command.fields.value)

    async def _refit(self, command: Command) -> dict[str, Any] | None:
        return await self.refit()

    async def _reload(self, command: Command) -> dict[str, Any] | None:
        result = await self._c.reload()
        self._c.publish_state()
        return result

    @property
    def dispatch(self) -> Mapping[str, Callable[[Command], Awaitable[dict[str, Any] | None]]]:
        return {
            "feed": self._motion,
            "unload": self._motion,
            "abort": self._abort,
            "teach": self._teach,
            "zero": self._zero,
            "refit": self._refit,
            "reload": self._reload,
        }

    async def handle(self, command: Command) -> Answer | None:
        """The answer to send now, or None when the feed cycle answers it later."""
        handler = self.dispatch.get(command.name)
        if handler is None:
            return Answer(False, error=f"unknown command {command.name!r}")
        try:
            result = await handler(command)
        except (CommandError, FileStoreError) as exc:
            return Answer(False, error=str(exc))
        if result is None:
            return None
        return Answer(True, result)


@dataclass(frozen=True)
class Answer:
    ok: bool
    result: dict[str, Any] | None = None
    error: str | None = None
