"""What the dashboard knows of the rigs on the broker: a pure state model fed by messages.

`Dashboard.apply(topic, payload, now_s)` takes one MQTT message (``rodfeed/<rig>/…``) and
returns the sections it changed, as ``(rig, section)`` pairs (`RIGS` for the list of
rigs); `section(rig, name, now_s)` gives a section's JSON for the page. No broker, no
clock of its own (`now_s` is monotonic seconds): the MQTT side (`mqtt_side`) and the
tests feed it.

What it reads, tolerant of fields it does not know (the gateway may say more, and names
may carry units: ``value`` or ``value_mm``):

* ``status``         online / offline (retained, the gateway's will);
* ``state``          the retained state: state and why, sensors, robot, model, last feed,
                     the teaching file's taught positions (``teaching.poses``);
* ``sensors``        the live values at up to 10 Hz, newer than the state's;
* ``events``         feeds (requested / sent / accepted / placed / refused) and what else
                     happened, in words (`words`); taught poses (``taught``), drawn
                     until a state's ``teaching.poses`` holds them (`_filed`);
                     a gap in ``seq`` is counted as events missed;
* ``commissioning``  the guide's progress (retained), shown while it is not finished;
* ``target``         the last target.

Everything is bounded: the rigs (`MAX_RIGS`), each rig's feeds, log and taught poses,
and the size of a payload that is parsed (`fields.MAX_PAYLOAD_BYTES`).

Nothing is dropped unsaid: a payload the dashboard cannot take (too large, not JSON) is
a problem of its rig and topic (`Rig.problems`, shown on the page with the time it
began) until a readable one comes. And nothing old is shown as new: the gateway sends
its state every `[service] state_period_ms` (and its sensors more often), so a section
whose newest message is older than `STALE_PERIODS` periods and `STALE_SLACK_S` (or
whose newest message could not be read, or whose gateway is offline) is stale: its
JSON says so (`stale`, `age_s`, `stale_after_s`), and the page shows "unknown" with
why, never the last value as if it were now (the page also ages what it has by its own
clock, so a stream that stops leaves no value looking fresh).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

from config.base import SENSOR_NAMES
from gateway.dashboard import fields, words
from gateway.dashboard.guide_view import commissioning_view
from gateway.shared.rig_values import SENSOR_UNITS

RIGS = "rigs"
BROKER = "broker"
GLOBAL_SECTIONS = frozenset({RIGS, BROKER})
SECTIONS = ("state", "sensors", "feeds", "taught", "commissioning", "log", "target")
TOPICS = ("status", "state", "sensors", "events", "commissioning", "target")
MAX_RIGS = 256
MAX_FEEDS = 12
MAX_LOG = 40
MAX_TAUGHT = 5000
STALE_PERIODS = 3.0
STALE_SLACK_S = 2.0
# The sensors in the rig's order, each with its unit's symbol (the rig's description).
UNITS = {name: unit.symbol for name, unit in SENSOR_UNITS.items()}
SENSOR_ORDER: tuple[str, ...] = SENSOR_NAMES
_FINAL = frozenset({"placed", "refused"})
_RANK = {"requested": 0, "sent": 1, "accepted": 2, "placed": 3, "refused": 3}

Changes = set[tuple[str, str]]


@dataclass
class Feed:
    """One feed or unload request, from its events (or the state's `last_feed`)."""

    command: str | None
    sequence: int | None
    rod: int | None
    source: str | None
    stage: str
    time: str | None
    reason: str | None = None
    message: str = ""
    target: Mapping[str, Any] | None = None
    requested: bool = False  # its `requested` event came
    closed: bool = False  # its `placed` or `refused` event came

    def key(self) -> tuple[object, object, object]:
        return (self.source, self.command, self.sequence)

    @property
    def final(self) -> bool:
        return self.stage in _FINAL

    def advance(self, stage: str) -> bool:
        """Go on to `stage` unless it is a step back (events and the state's last feed
        may come in either order). True if the stage changed."""
        if self.final or _RANK.get(stage, 0) < _RANK.get(self.stage, 0):
            return False
        changed = stage != self.stage
        self.stage = stage
        return changed

    def as_json(self) -> dict[str, Any]:
        refused = self.stage == "refused"
        return {
            "name": words.feed_name(
                {"command": self.command, "sequence": self.sequence, "rod": self.rod}
            ),
            "command": self.command,
            "sequence": self.sequence,
            "rod": self.rod,
            "source": self.source,
            "stage": self.stage,
            "ok": None if not self.final else not refused,
            "outcome": "refused" if refused else words.STEPS.get(self.stage, self.stage),
            "reason": self.reason,
            "why": words.reason_words(self.reason, None, self.message) if refused else "",
            "time": self.time,
            "target": dict(self.target) if self.target is not None else None,
        }


@dataclass
class Sensor:
    value: float | None = None
    unit: str = ""
    count: int | None = None
    age_ms: float | None = None
    health: str | None = None
    detail: str | None = None
    received_s: float = 0.0
    time: str | None = None  # the gateway's `time` of the message that brought it


@dataclass(frozen=True)
class Problem:
    """A topic of a rig whose newest message could not be read, since `since_s`."""

    text: str
    since_s: float


@dataclass
class Rig:
    name: str
    status: str | None = None
    state: dict[str, Any] | None = None
    state_s: float | None = None
    sensors: dict[str, Sensor] = field(default_factory=dict)
    feeds: deque[Feed] = field(default_factory=lambda: deque(maxlen=MAX_FEEDS))
    log: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=MAX_LOG))
    taught: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=MAX_TAUGHT))
    taught_seen: int = 0
    taught_new: int = 0  # taught events since the last state with teaching poses
    filed: list[dict[str, Any]] = field(default_factory=list)  # the state's poses
    filed_raw: list[tuple[float, float, float]] | None = None
    filed_rows: int | None = None
    filed_truncated: bool = False
    commissioning: dict[str, Any] | None = None
    target: dict[str, Any] | None = None
    last_seq: int | None = None
    missed: int = 0
    seen_s: float = 0.0
    problems: dict[str, Problem] = field(default_factory=dict)
    stale_said: tuple[bool, ...] = ()  # what the last sweep found (state, each sensor)


class Dashboard:
    """Every rig seen on the broker, and what each said last."""

    def __init__(self, state_period_s: float = 1.0) -> None:
        self.stale_after_s = STALE_PERIODS * state_period_s + STALE_SLACK_S
        self.rigs: dict[str, Rig] = {}
        self.ignored = 0
        """Messages that were not for us or not readable (bad JSON, too large)."""
        self.broker: dict[str, Any] = {"connected": False, "url": "", "error": None}

    def set_broker(self, connected: bool, url: str, error: str | None) -> Changes:
        """The dashboard's own connection to the broker (the page says when it is lost:
        what it shows is then the last known)."""
        broker = {"connected": connected, "url": url, "error": error}
        if broker == self.broker:
            return set()
        self.broker = broker
        return {("", BROKER)}

    # -- messages in -------------------------------------------------------------------

    def apply(
        self, topic: str, payload: bytes, now_s: float, read: fields.Read | None = None
    ) -> Changes:
        """One message; `read` is the payload already parsed (`fields.read_json`, in a
        thread for a large one), else it is parsed here."""
        parts = topic.split("/")
        if len(parts) != 3 or parts[0] != "rodfeed" or parts[2] not in TOPICS or not parts[1]:
            self.ignored += 1
            return set()
        name, kind = parts[1], parts[2]
        rig = self.rigs.get(name)
        if rig is None:
            if len(self.rigs) >= MAX_RIGS:
                self.ignored += 1
                return set()
            rig = self.rigs[name] = Rig(name)
        rig.seen_s = now_s
        changes: Changes = {(name, RIGS)} if rig.status is None and kind != "status" else set()
        if kind == "status":
            text = payload.decode("utf-8", "replace").strip()[:32]
            if text != rig.status:
                rig.status = text
                changes |= {(name, RIGS), (name, "state")}
            return changes
        if read is None:
            read = fields.read_json(payload)
        body = read.body
        if body is None:
            # An empty retained payload clears the topic (the guide ends its progress so).
            if kind == "commissioning" and not payload:
                rig.commissioning = None
                return {*changes, (name, "commissioning"), (name, "taught")}
            self.ignored += 1
            problem = f"{kind} {read.problem or 'unreadable'}"
            if kind not in rig.problems or rig.problems[kind].text != problem:
                rig.problems[kind] = Problem(problem, now_s)
                changes |= {(name, "state"), (name, RIGS), (name, "sensors")}
            return changes
        if rig.problems.pop(kind, None) is not None:
            changes |= {(name, "state"), (name, RIGS), (name, "sensors")}
        if kind == "state":
            return changes | self._state(rig, body, now_s)
        if kind == "sensors":
            self._sensors(rig, body, now_s)
            return {*changes, (name, "sensors")}
        if kind == "events":
            return changes | self._event(rig, body)
        if kind == "commissioning":
            rig.commissioning = body
            return {*changes, (name, "commissioning"), (name, "taught")}
        rig.target = body
        return {*changes, (name, "target")}

    def _state(self, rig: Rig, body: dict[str, Any], now_s: float) -> Changes:
        before = (rig.state or {}).get("state"), (rig.state or {}).get("why")
        rig.state, rig.state_s = body, now_s
        changes = {(rig.name, "state"), (rig.name, "sensors")}
        if before != (body.get("state"), body.get("why")):
            changes.add((rig.name, RIGS))
        sensors = body.get("sensors")
        if isinstance(sensors, Mapping):
            self._merge_sensors(
                rig, sensors, now_s, from_state=True, time=fields.text(body.get("time"))
            )
        last = body.get("last_feed")
        if isinstance(last, Mapping) and self._last_feed(rig, last):
            changes.add((rig.name, "feeds"))
        teaching = body.get("teaching")
        if isinstance(teaching, Mapping) and "poses" in teaching and self._filed(rig, teaching):
            changes.add((rig.name, "taught"))
        return changes

    def _filed(self, rig: Rig, teaching: Mapping[str, Any]) -> bool:
        """The teaching file's positions from the state: what a dashboard started later
        never saw as events. A live `taught` event the file holds now is drawn as its row
        (with its label); one the state has not caught up with yet stays, until a second
        state comes without it (the file was edited). True if the plot changed."""
        raw = fields.positions(teaching.get("poses"), MAX_TAUGHT)
        rows, truncated = fields.integer(teaching.get("rows")), teaching.get("poses_truncated")
        same = (raw, rows, truncated is True) == (
            rig.filed_raw,
            rig.filed_rows,
            rig.filed_truncated,
        )
        if same and not rig.taught:
            return False
        older = max(0, len(rig.taught) - rig.taught_new)  # were pending at the last state
        known: dict[tuple[float, ...], deque[dict[str, Any]]] = {}
        for i, point in enumerate([*rig.filed, *rig.taught]):
            if point.get("label") is not None or i >= len(rig.filed):
                known.setdefault(_key(point), deque()).append(point)
        points = []
        for h, l_, a in raw:
            found = known.get(_key({"height_mm": h, "translation_mm": l_, "angle_deg": a}))
            p = found.popleft() if found else None
            points.append(p or {"height_mm": h, "translation_mm": l_, "angle_deg": a})
        used = {id(p) for p in points}
        rig.taught = deque(
            (p for i, p in enumerate(rig.taught) if id(p) not in used and i >= older),
            maxlen=MAX_TAUGHT,
        )
        rig.taught_new = 0
        rig.filed, rig.filed_raw = points, raw
        rig.filed_rows, rig.filed_truncated = rows, truncated is True
        return True

    def _sensors(self, rig: Rig, body: Mapping[str, Any], now_s: float) -> None:
        self._merge_sensors(rig, body, now_s, from_state=False, time=fields.text(body.get("time")))

    def _merge_sensors(
        self,
        rig: Rig,
        sensors: Mapping[str, Any],
        now_s: float,
        *,
        from_state: bool,
        time: str | None = None,
    ) -> None:
        for name, values in sensors.items():
            if not isinstance(values, Mapping) or not isinstance(name, str):
                continue
            if name not in rig.sensors and len(rig.sensors) >= 16:
                continue
            sensor = rig.sensors.setdefault(name, Sensor(unit=UNITS.get(name, "")))
            # Both topics are made from the gateway's snapshot of the moment: the last
            # message that came is the newest.
            sensor.value, unit = fields.sensor_value(values)
            sensor.age_ms = fields.age_ms(values)
            sensor.received_s = now_s
            sensor.time = time
            if unit:
                sensor.unit = unit
            count = fields.integer(values.get("count"))
            if count is not None:
                sensor.count = count
            health = fields.text(values.get("health"))
            if health is not None:
                sensor.health = health
            if from_state:
                sensor.detail = fields.text(values.get("detail"))

    def _event(self, rig: Rig, body: dict[str, Any]) -> Changes:
        changes: Changes = {(rig.name, "log")}
        seq = fields.integer(body.get("seq"))
        if seq is not None:
            if rig.last_seq is not None and seq > rig.last_seq + 1:
                rig.missed += seq - rig.last_seq - 1
            rig.last_seq = seq
        kind = str(body.get("event", ""))
        entry = {
            "kind": kind,
            "seq": seq,
            "time": fields.text(body.get("time")),
            "text": words.describe_event(body),
            "bad": kind in {"refused", "fault", "emergency"} or kind.endswith("warning"),
        }
        rig.log.appendleft(entry)
        if kind in words.FEED_EVENTS:
            self._feed_event(rig, kind, body)
            changes.add((rig.name, "feeds"))
        elif kind in words.TAUGHT_EVENTS:
            values = words.sensor_values(body)
            rig.taught_seen += 1
            if values is not None:
                rig.taught_new += 1
                rig.taught.append(
                    {**values, "label": fields.text(body.get("label")), "time": entry["time"]}
                )
            changes.add((rig.name, "taught"))
        return changes

    def _feed_event(self, rig: Rig, kind: str, body: Mapping[str, Any]) -> None:
        command, sequence = fields.text(body.get("command")), fields.integer(body.get("sequence"))
        source = fields.text(body.get("source"))

        def same(f: Feed) -> bool:
            return (f.source, f.sequence) == (source, sequence) and (
                command is None or f.command == command
            )

        if kind == "requested":
            # The state's last feed may have come first: that row is this request's.
            feed = next((f for f in rig.feeds if same(f) and not f.requested), None)
        else:
            feed = next((f for f in rig.feeds if same(f) and not f.closed), None)
        if feed is None:
            feed = Feed(command, sequence, fields.integer(body.get("rod")), source, kind, None)
            rig.feeds.appendleft(feed)
        feed.requested = feed.requested or kind == "requested"
        feed.closed = feed.closed or kind in _FINAL
        feed.advance(kind)
        feed.time = feed.time or fields.text(body.get("time"))
        if kind == "refused":
            feed.reason = words.reason_name(body.get("reason"), body.get("reason_name"))
            feed.message = fields.text(body.get("message")) or ""
        target = body.get("target")
        if isinstance(target, Mapping):
            feed.target = target

    def _last_feed(self, rig: Rig, last: Mapping[str, Any]) -> bool:
        """The state's last feed, for a dashboard that did not see its events (started
        later, or the events were lost). True if it changed the feeds."""
        outcome = fields.text(last.get("outcome"))
        if outcome is None:
            return False
        stage = {"target_sent": "sent"}.get(outcome, outcome)
        refused = stage not in words.STEPS
        stage = "refused" if refused else stage
        key = (
            fields.text(last.get("source")),
            fields.text(last.get("command")),
            fields.integer(last.get("sequence")),
        )
        feed = next((f for f in rig.feeds if f.key() == key), None)
        if feed is None:
            feed = Feed(key[1], key[2], fields.integer(last.get("rod")), key[0], stage, None)
            rig.feeds.appendleft(feed)
        elif not feed.advance(stage):
            return False
        if refused:
            feed.reason = words.reason_name(last.get("code"), outcome)
            feed.message = fields.text(last.get("message")) or ""
        target = last.get("target")
        if isinstance(target, Mapping):
            feed.target = target
        return True

    def sweep(self, now_s: float) -> Changes:
        """The sections of rigs whose state or sensors went stale (or fresh) since the last
        sweep: nothing else says so when nothing comes. Called every second or so."""
        changes: Changes = set()
        for rig in self.rigs.values():
            stale = (
                self._stale(rig, rig.state_s, now_s, "state"),
                *(self._sensor_stale(rig, s, now_s) for s in rig.sensors.values()),
            )
            if stale != rig.stale_said:
                rig.stale_said = stale
                changes |= {(rig.name, RIGS), (rig.name, "state"), (rig.name, "sensors")}
        return changes

    # -- sections out ------------------------------------------------------------------

    def rigs_json(self, now_s: float, only: Collection[str] | None = None) -> list[dict[str, Any]]:
        """The list of rigs by name; `only`: the entries of those rigs (that are known)."""
        out = []
        names = self.rigs if only is None else [n for n in only if n in self.rigs]
        for name in sorted(names):
            rig = self.rigs[name]
            state = rig.state or {}
            out.append(
                {
                    "rig": name,
                    "status": rig.status or "unknown",
                    "state": fields.text(state.get("state")),
                    "why": fields.texts(state.get("why"))[:5],
                    "seen_s_ago": round(now_s - rig.seen_s, 1),
                    "age_s": self._age_s(rig.state_s, now_s),
                    "stale": self._stale(rig, rig.state_s, now_s, "state"),
                    "problem": "state" in rig.problems,
                }
            )
        return out

    @staticmethod
    def _age_s(at_s: float | None, now_s: float) -> float | None:
        return None if at_s is None else round(max(0.0, now_s - at_s), 1)

    def _sensor_stale(self, rig: Rig, sensor: Sensor, now_s: float) -> bool:
        # Both the state and the live topic bring values: stale when neither did lately,
        # or neither can be read now.
        if rig.status not in (None, "online") or now_s - sensor.received_s > self.stale_after_s:
            return True
        return "sensors" in rig.problems and "state" in rig.problems

    def _stale(self, rig: Rig, at_s: float | None, now_s: float, topic: str) -> bool:
        return (
            at_s is None
            or now_s - at_s > self.stale_after_s
            or topic in rig.problems
            or rig.status not in (None, "online")
        )

    def section(self, name: str, section: str, now_s: float) -> Any:
        if section == RIGS:
            return self.rigs_json(now_s)
        if section == BROKER:
            return dict(self.broker)
        rig = self.rigs.get(name)
        if rig is None:
            return None
        if section == "state":
            return self._state_json(rig, now_s)
        if section == "sensors":
            return self._sensors_json(rig, now_s)
        if section == "feeds":
            return [f.as_json() for f in rig.feeds]
        if section == "log":
            return {"events": list(rig.log), "missed": rig.missed}
        if section == "taught":
            return self._taught_json(rig)
        if section == "commissioning":
            return commissioning_view(rig.commissioning)
        if section == "target":
            return rig.target
        raise KeyError(section)

    def _state_json(self, rig: Rig, now_s: float) -> dict[str, Any]:
        state = rig.state or {}
        robot = fields.mapping(state.get("robot")) or {}
        model = fields.mapping(state.get("model"))
        warnings = fields.mapping(state.get("warnings")) or {}
        return {
            "rig": rig.name,
            "status": rig.status or "unknown",
            "state": fields.text(state.get("state")),
            "why": fields.texts(state.get("why")),
            "time": fields.text(state.get("time")),
            "age_s": self._age_s(rig.state_s, now_s),
            "stale_after_s": self.stale_after_s,
            "stale": self._stale(rig, rig.state_s, now_s, "state"),
            "problems": [
                {"topic": topic, "text": p.text, "since_s_ago": round(now_s - p.since_s, 1)}
                for topic, p in sorted(rig.problems.items())
            ],
            "robot": {
                k: robot.get(k)
                for k in ("connected", "mode", "servo", "estop", "alarm", "not_ready")
            },
            "model": None if model is None else {k: model.get(k) for k in ("method", "id")},
            "warnings": {str(k): str(v) for k, v in warnings.items()},
            "version": fields.text(state.get("version")),
        }

    def _sensors_json(self, rig: Rig, now_s: float) -> list[dict[str, Any]]:
        names = [n for n in SENSOR_ORDER if n in rig.sensors]
        names += sorted(n for n in rig.sensors if n not in SENSOR_ORDER)
        out = []
        for name in names:
            s = rig.sensors[name]
            since_ms = (now_s - s.received_s) * 1e3
            out.append(
                {
                    "name": name,
                    "value": s.value,
                    "unit": s.unit,
                    "count": s.count,
                    # The gateway's age at publishing, plus the time since it came.
                    "age_ms": None if s.age_ms is None else round(s.age_ms + since_ms),
                    "received_ms_ago": round(since_ms),
                    "time": s.time,
                    "stale_after_ms": round(self.stale_after_s * 1e3),
                    "stale": self._sensor_stale(rig, s, now_s),
                    "health": s.health,
                    "detail": s.detail,
                }
            )
        return out

    def _taught_json(self, rig: Rig) -> dict[str, Any]:
        guide = commissioning_view(rig.commissioning)
        return {
            "points": [*rig.filed, *rig.taught][-MAX_TAUGHT:],
            "seen": rig.taught_seen,
            "rows": rig.filed_rows,  # the teaching file's, when the state says
            "truncated": rig.filed_truncated,
            "k": None if guide is None else guide.get("k"),
            "n": None if guide is None else guide.get("n"),
            "next": None if guide is None else guide.get("next"),
            "current": self._current(rig),
        }

    def _current(self, rig: Rig) -> dict[str, float] | None:
        h, l_, a = (rig.sensors.get(n) for n in SENSOR_ORDER)
        if h is None or a is None or h.value is None or a.value is None:
            return None
        point = {"height_mm": h.value, "angle_deg": a.value}
        if l_ is not None and l_.value is not None:
            point["translation_mm"] = l_.value
        return point


def _key(point: Mapping[str, Any]) -> tuple[float, ...]:
    """A taught position to 0.001, as the gateway rounds both an event and the state."""
    return tuple(
        round(float(point.get(k) or 0.0), 3) + 0.0
        for k in ("height_mm", "translation_mm", "angle_deg")
    )
