"""The commands on ``rodfeed/<rig>/cmd/<name>`` (interfaces §6, §14): pure, no broker.

`CommandGate.parse(name, raw, retained=..., now=...)` turns one message into a
validated `Command` (a typed `fields` model per command) or a `CommandRefusal` to
answer on ``cmd/<name>/result``. In order, a message is refused when

1. it is larger than `MAX_COMMAND_BYTES` or nested deeper than `MAX_NESTING` levels
   (checked on the bytes, before any parsing: no payload can exhaust the parser);
2. it is not a JSON object with a usable ``id``, or holds text that is not Unicode (a
   lone surrogate such as ``"\\ud800"``, which JSON allows and UTF-8 cannot carry);
3. the command is unknown, or the message was retained (a retained command would be
   carried out again on every reconnect);
4. the command is not enabled: ``feed``/``unload`` need ``allow_motion_commands`` and
   broker credentials, ``teach``/``zero``/``refit``/``reload`` need
   ``allow_commissioning_commands``; ``abort`` is always accepted;
5. with a command key, a command other than ``abort`` is not signed, is signed for
   another rig, or its signature, time (more than `MAX_CLOCK_SKEW_S` off) or nonce
   (seen before, in this run or an earlier one) is wrong;
6. its fields do not validate (unknown or missing fields, wrong types: strict), or it
   names a rig (``"rig"``) other than the gateway's.

Signing: ``auth = {"time": <ISO 8601 UTC>, "nonce": <string>, "hmac": <hex>}``, the
HMAC-SHA256 with the key over the command's canonical JSON (`canonical_json`: sorted
keys, no spaces, UTF-8, ``auth.hmac`` left out). A signed command names itself,
``"command": <name>``, which must match the topic (a signed ``feed`` cannot be replayed
as an ``unload``), and its rig, ``"rig": <rig id>``, which must be the gateway's (one key
may serve a fleet, as a dashboard's does: a command signed for one rig cannot be replayed
on another). The time and the nonce are signed too (``auth`` without its ``hmac`` stays in
the signed text): unsigned ones could simply be rewritten on a captured command to
replay it later. `sign` builds such a payload (the `rodfeed command` and dashboard side).

Replays across a restart: the gate keeps the nonces it accepted in a `NonceStore` until
their time is more than the skew old (then the time check refuses the command anyway).
`NonceCache` keeps them in memory only; the gateway gives its link a
`drivers.mqtt.nonces.NonceFile` in the state directory, which appends and fsyncs each
accepted nonce before the command is carried out, so a command accepted before a restart
is still refused after it. A store that lost its history (the file could not be read)
says since when it knows (`refuse_before_s`); a signed command whose time is earlier is
refused, because its nonce may have been used: for at most the skew after the start.
A nonce that cannot be recorded durably refuses its command (`NonceStoreError`).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import json
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, ValidationError

CommandId = str | int | float
SensorName = Literal["lift", "translation", "angle"]

MOTION_COMMANDS = frozenset({"feed", "unload"})
COMMISSIONING_COMMANDS = frozenset({"teach", "zero", "refit", "reload"})
COMMAND_NAMES = MOTION_COMMANDS | COMMISSIONING_COMMANDS | {"abort"}
# A dashboard has no business sending more; refusing early keeps a bad client from making
# us parse megabytes.
MAX_COMMAND_BYTES = 64 * 1024
MAX_NESTING = 16
MAX_ID_CHARS = 128
MAX_CLOCK_SKEW_S = 30.0
MAX_NONCE_CHARS = 128
# Nonces are remembered while their time is within the skew; a flood beyond this many is
# only possible for a holder of the key, and the oldest are forgotten first.
MAX_REMEMBERED_NONCES = 100_000
# A label is one CSV cell of the teaching file: no control characters.
LABEL_PATTERN = r"^[^\x00-\x1f\x7f]*$"


# -- the fields of each command --------------------------------------------------------


class CommandFields(BaseModel):
    # strict: "3" is not a rod number and true is not 1; extra="forbid": a misspelt field
    # must not be silently ignored on a command that moves a robot.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    command: str | None = None  # the command's own name; required when signed
    rig: str | None = None  # the rig it is meant for; required when signed


class MotionFields(CommandFields):
    rod: Annotated[int, Field(ge=0, le=0xFFFF)] | None = None


class AbortFields(CommandFields):
    pass


class ReloadFields(CommandFields):
    pass


class RefitFields(CommandFields):
    pass


class TeachFields(CommandFields):
    label: Annotated[str, Field(max_length=64, pattern=LABEL_PATTERN)] | None = None
    refit: bool | None = None


class ZeroFields(CommandFields):
    sensor: SensorName
    value: Annotated[float, Field(allow_inf_nan=False, ge=-1e6, le=1e6)]


FIELDS: dict[str, type[CommandFields]] = {
    "feed": MotionFields,
    "unload": MotionFields,
    "abort": AbortFields,
    "teach": TeachFields,
    "zero": ZeroFields,
    "refit": RefitFields,
    "reload": ReloadFields,
}


@dataclass(frozen=True)
class Command:
    """A validated command: its name, the request's id, its typed fields, and the face
    it came through (`source`: ``mqtt``, ``sparkplug``, ``opcua``), which its late answer
    goes back to."""

    name: str
    id: CommandId
    fields: CommandFields
    signed: bool = False
    source: str = "mqtt"


@dataclass(frozen=True)
class CommandRefusal:
    """A message that is not a command to carry out; answered on `cmd/<name>/result`."""

    name: str
    id: CommandId | None
    error: str


# -- signing ---------------------------------------------------------------------------


def canonical_json(payload: dict[str, Any]) -> bytes:
    """Sorted keys, no spaces, without `auth.hmac`: what the HMAC is taken over."""
    body = {k: v for k, v in payload.items() if k != "auth"}
    auth = payload.get("auth")
    if isinstance(auth, dict):
        body["auth"] = {k: v for k, v in auth.items() if k != "hmac"}
    return json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def signature(payload: dict[str, Any], key: bytes) -> str:
    return hmac.new(key, canonical_json(payload), hashlib.sha256).hexdigest()


def sign(
    name: str, payload: dict[str, Any], key: bytes, *, rig: str, now: dt.datetime, nonce: str
) -> dict[str, Any]:
    """The payload, naming its command and its rig, with an `auth` block made with `key`.

    `ValueError` when the payload already names another command or another rig."""
    body = {k: v for k, v in payload.items() if k != "auth"}
    for name_of, value in (("command", name), ("rig", rig)):
        if body.get(name_of, value) != value:
            raise ValueError(f"the payload names {name_of} {body[name_of]!r}, not {value!r}")
        body[name_of] = value
    stamp = now.astimezone(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
    body["auth"] = {"time": stamp, "nonce": nonce}
    body["auth"]["hmac"] = signature(body, key)
    return body


def read_key(text: bytes) -> bytes:
    """A command key file's secret: its bytes without surrounding whitespace."""
    key = text.strip()
    if len(key) < 16:
        raise ValueError("a command key needs at least 16 characters of secret")
    return key


class NonceStoreError(Exception):
    """A nonce could not be recorded durably (its command is refused)."""


class NonceStore(Protocol):
    """The nonces accepted while their time is within the skew (keyed by `nonce_key`)."""

    refuse_before_s: float | None
    """Signed commands timed before this (POSIX seconds) may have been accepted by an
    earlier run whose nonces were lost: refused. None: the history is complete."""

    def seen(self, key: str, now_s: float) -> bool: ...

    def remember(self, key: str, expires_s: float) -> None:
        """Keep `key` until `expires_s`; `NonceStoreError` if it cannot be kept."""


def nonce_key(nonce: str) -> str:
    """What a store keeps of a nonce: its SHA-256 (fixed width, any characters)."""
    return hashlib.sha256(nonce.encode("utf-8")).hexdigest()


class NonceCache:
    """Nonces seen within the clock skew, each remembered until its time is too old; in
    memory only (a restart forgets them: `drivers.mqtt.nonces.NonceFile` does not)."""

    refuse_before_s: float | None = None

    def __init__(self, max_entries: int = MAX_REMEMBERED_NONCES) -> None:
        self._expiry: OrderedDict[str, float] = OrderedDict()
        self._max = max_entries

    def __len__(self) -> int:
        return len(self._expiry)

    def live(self) -> list[tuple[str, float]]:
        """(key, expiry) of what is remembered, oldest first."""
        return list(self._expiry.items())

    def seen(self, key: str, now_s: float) -> bool:
        self.forget_expired(now_s)
        # Only the oldest are forgotten above; one behind a later expiry may be due too.
        return self._expiry.get(key, -math.inf) >= now_s

    def forget_expired(self, now_s: float) -> None:
        while self._expiry and next(iter(self._expiry.values())) < now_s:
            self._expiry.popitem(last=False)

    def remember(self, key: str, expires_s: float) -> None:
        self._expiry[key] = expires_s
        while len(self._expiry) > self._max:
            self._expiry.popitem(last=False)


# -- parsing ---------------------------------------------------------------------------


def nesting_depth(raw: bytes, limit: int) -> int:
    """The deepest nesting of [ and { in JSON text, outside strings; stops past `limit`."""
    depth = deepest = 0
    in_string = escaped = False
    for byte in raw:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif byte in (0x5D, 0x7D):  # ] }
            depth -= 1
    return deepest


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not JSON")


def _describe(error: ValidationError) -> str:
    parts = []
    for item in error.errors():
        where = ".".join(str(part) for part in item["loc"])
        if item["type"] == "extra_forbidden":
            parts.append(f"unknown field {where!r}")
        elif item["type"] == "missing":
            parts.append(f"missing field {where!r}")
        else:
            parts.append(f"{where}: {item['msg']}")
    return "; ".join(parts)


def valid_id(command_id: object) -> bool:
    # bool is an int to Python but not an id to anyone; a huge int is fine (no float()).
    return (
        (isinstance(command_id, str) and len(command_id) <= MAX_ID_CHARS)
        or (isinstance(command_id, int) and not isinstance(command_id, bool))
        or (isinstance(command_id, float) and math.isfinite(command_id))
    )


def _utc_time(text: object) -> dt.datetime | None:
    if not isinstance(text, str) or len(text) > 64:
        return None
    try:
        stamp = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    if stamp.tzinfo is None or stamp.utcoffset() != dt.timedelta(0):
        return None
    return stamp


def _unicode(data: object) -> bool:
    """Whether every string in `data` (keys too) can be UTF-8 (no lone surrogates)."""
    try:
        json.dumps(data, ensure_ascii=False).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


@dataclass
class CommandGate:
    """What the configuration allows, and the state signatures need: the rig they must
    name (`rig_id`, required with a key) and the nonces seen (`nonces`)."""

    allow_motion: bool = False
    allow_commissioning: bool = False
    has_credentials: bool = False
    key: bytes | None = None
    max_clock_skew_s: float = MAX_CLOCK_SKEW_S
    rig_id: str | None = None
    nonces: NonceStore = field(default_factory=NonceCache)
    # The face whose messages this gate reads: every face has a gate of its own, the same
    # rules (`Command.source`).
    source: str = "mqtt"
    # What a refusal names as the switch that would let a command through: the keys of
    # this face's configuration.
    motion_switch: str = "mqtt.allow_motion_commands"
    commissioning_switch: str = "mqtt.allow_commissioning_commands"
    credentials_switch: str = "mqtt.username is empty"

    def __post_init__(self) -> None:
        if self.key is not None and not self.rig_id:
            raise ValueError("a command gate with a key needs the rig id the commands name")

    def parse(
        self, name: str, raw: bytes, *, retained: bool = False, now: dt.datetime
    ) -> Command | CommandRefusal:
        """Validate one message on ``cmd/<name>``; never raises for its content."""
        if len(raw) > MAX_COMMAND_BYTES:
            return CommandRefusal(name, None, f"payload larger than {MAX_COMMAND_BYTES} bytes")
        if nesting_depth(raw, MAX_NESTING) > MAX_NESTING:
            return CommandRefusal(name, None, f"payload nested deeper than {MAX_NESTING} levels")
        try:
            data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            return CommandRefusal(name, None, f"payload is not JSON: {exc}")
        if not isinstance(data, dict):
            return CommandRefusal(
                name, None, f"payload must be a JSON object, got {type(data).__name__}"
            )
        if not _unicode(data):
            return CommandRefusal(
                name, None, "payload is not JSON: a string holds a lone surrogate (\\ud800-\\udfff)"
            )
        if "id" not in data:
            return CommandRefusal(name, None, "missing field 'id'")
        command_id = data["id"]
        if not valid_id(command_id):
            return CommandRefusal(
                name, None, f"id must be a string of at most {MAX_ID_CHARS} chars or a number"
            )
        refusal = self._admit(name, data, retained, now)
        if refusal is not None:
            return CommandRefusal(name, command_id, refusal)
        body = {k: v for k, v in data.items() if k not in ("id", "auth")}
        try:
            fields = FIELDS[name].model_validate(body)
        except ValidationError as exc:
            return CommandRefusal(name, command_id, _describe(exc))
        if fields.command is not None and fields.command != name:
            return CommandRefusal(
                name, command_id, f"the payload names command {fields.command!r}, not {name!r}"
            )
        if fields.rig is not None and self.rig_id is not None and fields.rig != self.rig_id:
            return CommandRefusal(name, command_id, self._other_rig(fields.rig))
        signed = self.key is not None and name != "abort"
        return Command(name, command_id, fields, signed=signed, source=self.source)

    def _other_rig(self, rig: object) -> str:
        return f"the command is for rig {rig!r}, not this rig {self.rig_id!r}"

    def _admit(
        self,
        name: str,
        data: dict[str, Any],
        retained: bool,
        now: dt.datetime,
    ) -> str | None:
        if name not in COMMAND_NAMES:
            return f"unknown command {name!r}; expected one of {', '.join(sorted(COMMAND_NAMES))}"
        if retained:
            return "retained commands are refused; publish with retain=0"
        if name in MOTION_COMMANDS:
            if not self.allow_motion:
                return f"motion command {name!r} refused: disabled ({self.motion_switch})"
            if not self.has_credentials:
                return (
                    f"motion command {name!r} refused over a connection without credentials "
                    f"({self.credentials_switch})"
                )
        if name in COMMISSIONING_COMMANDS and not self.allow_commissioning:
            return (
                f"command {name!r} changes what later targets are and is refused: disabled "
                f"({self.commissioning_switch})"
            )
        if self.key is None or name == "abort":
            return None
        return self._check_auth(name, data, now)

    def _check_auth(self, name: str, data: dict[str, Any], now: dt.datetime) -> str | None:
        assert self.key is not None
        auth = data.get("auth")
        if not isinstance(auth, dict) or set(auth) != {"time", "nonce", "hmac"}:
            return "command must be signed: auth {time, nonce, hmac} missing or malformed"
        if data.get("command") != name:
            return f'a signed command must name itself: "command": {name!r}'
        if "rig" not in data:
            return f'a signed command must name its rig: "rig": {self.rig_id!r}'
        stamp = _utc_time(auth["time"])
        if stamp is None:
            return "auth.time must be an ISO 8601 time in UTC"
        nonce, mac = auth["nonce"], auth["hmac"]
        if not isinstance(nonce, str) or not 1 <= len(nonce) <= MAX_NONCE_CHARS:
            return f"auth.nonce must be a string of 1 to {MAX_NONCE_CHARS} chars"
        if not isinstance(mac, str) or not hmac.compare_digest(mac, signature(data, self.key)):
            return "auth.hmac does not match the command: wrong key or changed payload"
        # After the signature: only a signed rig is worth naming in the answer.
        if data["rig"] != self.rig_id:
            return f"signed for another rig: {self._other_rig(data['rig'])}"
        skew_s = abs((now - stamp).total_seconds())
        if not skew_s <= self.max_clock_skew_s:
            return (
                f"auth.time is {skew_s:.0f} s off the gateway's clock "
                f"(more than {self.max_clock_skew_s:g} s)"
            )
        since = self.nonces.refuse_before_s
        if since is not None and stamp.timestamp() < since:
            return (
                "auth.time is before the gateway's record of used nonces begins "
                f"({_iso(since)}; the earlier record was lost): it may be a replay; "
                "sign and send it again"
            )
        key = nonce_key(nonce)
        if self.nonces.seen(key, now.timestamp()):
            return "auth.nonce was used before: a replayed command"
        try:
            self.nonces.remember(key, stamp.timestamp() + self.max_clock_skew_s)
        except NonceStoreError as exc:
            return f"refused, since it could be replayed after a restart: {exc}"
        return None


def _iso(posix_s: float) -> str:
    stamp = dt.datetime.fromtimestamp(posix_s, dt.UTC).isoformat(timespec="seconds")
    return stamp.replace("+00:00", "Z")
