"""`rodfeed commission PLAN.csv`: the commissioning guide in a terminal (interfaces §13).

An MQTT client of the broker, like `rodfeed command` (the operator's credentials and TLS
of `[mqtt]`): it reads the gateway's retained ``state`` (the teaching file's labels: what
is taught already) and its ``sensors``, shows the next pose of the plan and the live
distance to it, and sends ``cmd/teach`` with the pose's label when the operator presses
Enter, or by itself with ``--auto`` once the rig has been within tolerance and still
for a second. `gateway.commissioning.guide` decides what comes next; `teach` is idempotent by label,
so killing the guide or restarting the daemon loses and repeats no pose. When every pose
for the fit is taught it sends ``cmd/refit`` and waits for the result, then teaches the
kept-back poses with their ``check-`` labels and compares, at each, the model's feed
target (the model file the gateway loaded, read here and matched by its id) with the
pose the robot reported: that robot pose is where the operator placed the rod, so the
comparison is the error a feed there would have had (teaching noise included). The
check poses join the teaching file only after the fit; the model that was checked is
the one left in use. The verdict says the expected error in mm and degrees and whether
the rig is ready for automatic feeding.

Output: a rich Live panel on a terminal; otherwise one JSON object per step on stdout
(the last one holds ``"verdict"``). Exit 0 once the verdict is given (ready or not),
1 when the broker cannot be reached or the gateway stops answering, 2 for bad input.

The guide's progress, retained on ``rodfeed/<rig>/commissioning`` (for the dashboard)::

    {"time": "2025-01-01T10:00:00.123+00:00", "plan_id": "3fa2c1d0", "plan": "plan.csv",
     "n": 12, "k": 4, "taught": 4, "to_teach": 10, "kept_back": 2,
     "phase": "teaching",            # teaching | fitting | checking | done
     "next": {"index": 5, "label": "check-3fa2c1d0-5", "kind": "check",
              "height_mm": 120.0, "translation_mm": 30.0, "angle_deg": -12.5},
     "distance": {"height_mm": 0.4, "translation_mm": -0.1, "angle_deg": 0.05},
     "within_tolerance": true, "still_s": 0.6,
     "tolerance": {"height_mm": 1.0, "translation_mm": 1.0, "angle_deg": 0.2},
     "auto": true, "message": "taught plan-3fa2c1d0-4",
     "verdict": null}                # when done: see gateway.guide.Verdict.as_json

``next``/``distance``/``within_tolerance`` are null when there is no pose to drive to
(fitting, done) or no live sensor values.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from compensation.errors import CompensationError
from compensation.evaluation import point_errors
from compensation.limits import refuse_beyond_limits
from compensation.model_file import MAX_MODEL_BYTES
from config.base import SENSOR_NAMES
from config.schema import RodfeedConfig
from drivers.files import FileStoreError
from drivers.mqtt import transport
from drivers.mqtt.client import send_command
from drivers.mqtt.commands import sign
from drivers.mqtt.errors import MqttCommandTimeout, MqttConfigError
from drivers.mqtt.link import load_command_key
from gateway.commissioning import guide
from gateway.shared.inputs import BadInputError, read_input
from gateway.shared.models import answered_share, load_predictor, target_limits

TEACH_TIMEOUT_S = 15.0
REFIT_TIMEOUT_S = 300.0  # a GP fit takes tens of seconds on the rig's computer
STATE_TIMEOUT_S = 10.0
RETRY_PAUSE_S = 2.0
TICK_S = 0.1
FITTING = "fitting the model"


@dataclass(frozen=True)
class GuideOptions:
    plan_path: Path
    auto: bool = False
    tolerance: guide.Tolerance = field(default_factory=guide.Tolerance)
    keep_back_every: int = 5
    key_file: Path | None = None
    still_s: float = 1.0


@dataclass
class _Live:
    """What the broker said last (filled by the reader task)."""

    sensors: tuple[float, float, float] | None = None
    sensors_at_s: float = 0.0
    state: dict[str, Any] | None = None
    labels: set[str] = field(default_factory=set)
    enter: bool = False


class GuideError(Exception):
    """The guide cannot go on (exit 1); says why and that a restart resumes."""


def _live_values(payload: dict[str, Any]) -> tuple[float, float, float] | None:
    values = []
    for name in SENSOR_NAMES:
        reading = payload.get(name)
        if not isinstance(reading, dict) or reading.get("health", "ok") != "ok":
            return None
        # The sensors topic names the unit (interfaces §12): value_mm, or value_deg.
        value = reading.get("value_deg" if name == "angle" else "value_mm")
        if not isinstance(value, int | float):
            return None
        values.append(float(value))
    return values[0], values[1], values[2]


class Session:
    def __init__(self, config: RodfeedConfig, options: GuideOptions, plan: guide.Plan) -> None:
        self.config = config
        self.options = options
        self.plan = plan
        self.base = f"rodfeed/{config.rig_id}"
        self.live = _Live()
        self.fitted = False
        self.results: dict[str, guide.CheckResult] = {}
        self.verdict: guide.Verdict | None = None
        self.message = ""
        self.still = guide.Stillness(options.tolerance)
        self.still_for_s = 0.0
        self.not_before_s = 0.0  # after a refused teach: a pause before trying again
        self.tls = transport.build_tls_context(config.mqtt)
        key_path = options.key_file or (
            Path(config.mqtt.command_key_file) if config.mqtt.command_key_file else None
        )
        self.key = load_command_key(key_path) if key_path is not None else None
        self._predictor: Any = None
        self.model_id: str | None = None

    # -- the broker ----------------------------------------------------------------------

    def on_message(self, topic: str, raw: bytes) -> None:
        try:
            payload = json.loads(raw)
        except (ValueError, RecursionError):
            return
        if not isinstance(payload, dict):
            return
        if topic == f"{self.base}/sensors":
            self.live.sensors = _live_values(payload)
            self.live.sensors_at_s = time.monotonic()
        elif topic == f"{self.base}/state":
            self.live.state = payload
            teaching = payload.get("teaching")
            if isinstance(teaching, dict) and isinstance(teaching.get("labels"), list):
                # Labels only grow: a state from before our last teach must not undo it.
                self.live.labels |= {x for x in teaching["labels"] if isinstance(x, str)}

    async def command(self, name: str, fields: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        payload: dict[str, Any] = {"id": uuid.uuid4().hex, **fields}
        if self.key is not None:
            payload = sign(
                name,
                payload,
                self.key,
                rig=self.config.rig_id,
                now=dt.datetime.now(dt.UTC),
                nonce=uuid.uuid4().hex,
            )
        return await send_command(
            self.config.mqtt,
            self.config.rig_id,
            name,
            payload,
            timeout_s=timeout_s,
            tls_context=self.tls,
        )

    # -- one step --------------------------------------------------------------------------

    def progress(self) -> guide.Progress:
        return guide.progress(
            self.plan, self.live.labels, fitted=self.fitted, checked=self.results.keys()
        )

    def distance(self, pose: guide.PlannedPose | None) -> guide.Distance | None:
        if pose is None or self.live.sensors is None:
            return None
        if time.monotonic() - self.live.sensors_at_s > 2.0:
            return None  # the gateway stopped publishing: no live distance
        return guide.distance(pose, self.live.sensors, self.options.tolerance)

    async def step(self) -> None:
        now_s = time.monotonic()
        if self.live.sensors is not None:
            self.still_for_s = self.still.update(self.live.sensors_at_s, self.live.sensors)
        prog = self.progress()
        if prog.phase == "fitting":
            if self.message != FITTING:
                self.message = FITTING  # shown (and published) before the fit blocks
                return
            await self.fit()
            return
        if prog.phase == "done":
            if self.verdict is None:
                verdict = guide.verdict(list(self.results.values()))
                try:  # where the model answers at all: the check saw a few poses only
                    share: float | None = answered_share(self.config, self.predictor())
                except GuideError:
                    share = None
                self.verdict = dataclasses.replace(verdict, answers_of_working_range=share)
            return
        pose = prog.next
        assert pose is not None
        enter, self.live.enter = self.live.enter, False
        if now_s < self.not_before_s:
            return
        if pose.kind == "check" and pose.label in self.live.labels:
            # Taught before a restart: the gateway answers with the recorded row.
            await self.teach(pose)
            return
        dist = self.distance(pose)
        if dist is None or not dist.within:
            if enter:
                self.message = "not within tolerance yet: drive the rig to the pose first"
            return
        settled = self.still_for_s >= self.options.still_s
        if enter or (self.options.auto and settled):
            await self.teach(pose)

    async def teach(self, pose: guide.PlannedPose) -> None:
        try:
            result = await self.command("teach", {"label": pose.label}, TEACH_TIMEOUT_S)
        except MqttCommandTimeout as exc:
            # Safe to send again: teach is idempotent by label.
            self.message = f"no answer to teach {pose.label}, trying again: {exc}"
            self.not_before_s = time.monotonic() + RETRY_PAUSE_S
            return
        if result.get("ok") is not True:
            self.message = f"teach {pose.label} refused: {result.get('error')}"
            self.not_before_s = time.monotonic() + RETRY_PAUSE_S
            return
        body = result.get("result") or {}
        self.live.labels.add(pose.label)
        again = " (already taught)" if body.get("already_taught") else ""
        self.message = f"taught {pose.label}{again}"
        if pose.kind == "check":
            self.results[pose.label] = self.check(pose.label, body)

    async def fit(self) -> None:
        if not guide.fit_needed(self.plan, self.live.labels):
            model = (self.live.state or {}).get("model")
            if not model:
                self.verdict = guide.Verdict(
                    False,
                    "kept-back poses are already in the teaching file but no model is "
                    "loaded: a fit now would learn them; check with a new plan",
                    0,
                    *(None,) * 4,
                )
                self.fitted = True
                self.results = {
                    p.label: guide.CheckResult(p.label, None, None, "no model")
                    for p in self.plan.check
                }
                return
            # Fitted before the first check was taught (a restart in the check phase).
            self.fitted = True
            self.message = "the model was fitted before the checks began"
            return
        try:
            result = await self.command("refit", {}, REFIT_TIMEOUT_S)
        except MqttCommandTimeout as exc:
            raise GuideError(f"refit: {exc}") from exc
        if result.get("ok") is not True:
            raise GuideError(f"refit refused: {result.get('error')}")
        self.fitted = True
        self._predictor = None
        body = result.get("result") or {}
        # The id of the model the gateway loaded now (the retained state may be older).
        loaded = (body.get("loaded") or {}).get("model") or {}
        self.model_id = str(loaded.get("id") or "") or None
        self.message = f"model fitted ({body.get('method')}, {body.get('rows')} poses)"

    # -- the check --------------------------------------------------------------------------

    def predictor(self) -> Any:
        """The model the gateway loaded, read from its file here; None when that file is
        not the one in use (then there is nothing honest to check)."""
        if self._predictor is None:
            path = Path(self.config.compensation.model)
            state_model = (self.live.state or {}).get("model") or {}
            try:
                document = json.loads(read_input(path, MAX_MODEL_BYTES))
                predictor = load_predictor(self.config, path)
            except (CompensationError, FileStoreError, ValueError) as exc:
                raise GuideError(f"cannot read the model to check it: {exc}") from exc
            in_use = self.model_id or str(state_model.get("id") or "")
            if in_use and not str(document.get("content_sha256", "")).startswith(in_use):
                raise GuideError(
                    f"{path} (id {str(document.get('content_sha256'))[:12]}) is not the "
                    f"model the gateway uses (id {in_use}): run the guide with its config"
                )
            self._predictor = predictor
        return self._predictor

    def check(self, label: str, row: dict[str, Any]) -> guide.CheckResult:
        sensors = row.get("sensors") or {}
        pose = row.get("pose") or {}
        try:
            query = np.array(
                [[float(sensors[k]) for k in ("height_mm", "translation_mm", "angle_deg")]]
            )
            reported = np.array([[float(pose[k]) for k in ("x", "y", "z", "a", "b", "c")]])
        except (KeyError, TypeError, ValueError):
            return guide.CheckResult(label, None, None, "the teach result holds no pose")
        result = self.predictor().predict(query, self.config.compensation.paper)
        reason, message = refuse_beyond_limits(
            result.theoretical,
            result.corrected,
            result.reason,
            result.message,
            target_limits(self.config),
        )
        if reason[0]:
            return guide.CheckResult(label, None, None, message[0] or f"reason {reason[0]}")
        position, angle = point_errors(result.corrected, reported)
        return guide.CheckResult(label, float(position[0]), float(angle[0]))

    # -- what it shows ----------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        prog = self.progress()
        dist = self.distance(prog.next)
        tol = self.options.tolerance
        return {
            "time": dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds"),
            "plan_id": self.plan.plan_id,
            "plan": self.options.plan_path.name,
            "n": prog.n,
            "k": prog.k,
            "taught": sum(p.label in self.live.labels for p in self.plan.teach),
            "to_teach": len(self.plan.teach),
            "kept_back": len(self.plan.check),
            "phase": "done" if self.verdict is not None else prog.phase,
            "next": None if prog.next is None else prog.next.as_json(),
            "distance": None if dist is None else dist.as_json(),
            "within_tolerance": None if dist is None else dist.within,
            "still_s": round(self.still_for_s, 1),
            "tolerance": {
                "height_mm": tol.height_mm,
                "translation_mm": tol.translation_mm,
                "angle_deg": tol.angle_deg,
            },
            "auto": self.options.auto,
            "message": self.message,
            "verdict": None if self.verdict is None else self.verdict.as_json(),
        }


def step_key(doc: dict[str, Any]) -> tuple[Any, ...]:
    """What makes a new step (a JSON line): not every change of the live distance."""
    nxt = doc["next"] or {}
    return (doc["phase"], doc["k"], nxt.get("label"), doc["within_tolerance"], doc["message"])


def load(config: RodfeedConfig, options: GuideOptions) -> Session:
    """The session, or BadInputError (exit 2) for a bad plan, key file or TLS file."""
    try:
        data = options.plan_path.read_bytes()
    except OSError as exc:
        raise BadInputError(f"commission: {options.plan_path}: {exc.strerror or exc}") from exc
    try:
        plan = guide.load_plan(
            data,
            str(options.plan_path),
            options.keep_back_every,
            config.compensation.support_scale.as_tuple(),
        )
    except ValueError as exc:  # TeachingDataError is a CompensationError: main says it
        raise BadInputError(f"commission: --keep-back-every: {exc}") from exc
    if not plan.teach:
        raise BadInputError(f"commission: {options.plan_path}: no pose left to teach")
    try:
        return Session(config, options, plan)
    except MqttConfigError as exc:
        raise BadInputError(f"commission: {exc}") from exc
