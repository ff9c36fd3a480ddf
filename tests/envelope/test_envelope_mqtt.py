"""Interfaces §14, commands: generated MQTT payloads against the one command gate.

Whatever arrives on ``cmd/<name>``, the gate answers with a `Command` or a
`CommandRefusal` and never raises; a command comes out only when the configuration
enables it, fully validated; with a key, only when signed, fresh and new; `abort` always.
"""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

from hypothesis import example, given
from hypothesis import strategies as st

from drivers.mqtt.commands import (
    COMMAND_NAMES,
    COMMISSIONING_COMMANDS,
    FIELDS,
    MAX_NESTING,
    MOTION_COMMANDS,
    Command,
    CommandGate,
    CommandRefusal,
    nesting_depth,
    sign,
)
from tests.envelope import envelope

NOW = dt.datetime(2026, 12, 15, 20, 0, 0, tzinfo=dt.UTC)
KEY = b"0123456789abcdef0123456789abcdef"
RIG = "zdy4500lk-01"
NAMES = st.sampled_from([*sorted(COMMAND_NAMES), "fly", "", "feed/x", "zero#"])

json_scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=80)
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)
field_names = st.sampled_from(
    ["rod", "label", "refit", "sensor", "value", "command", "auth", "extra", "Rod"]
)
payload_dicts = st.dictionaries(
    field_names,
    json_scalars | st.sampled_from(["lift", "translation", "angle", "height"]) | json_values,
    max_size=5,
)


def _payload(command_id: Any, fields: dict[str, Any]) -> bytes:
    return json.dumps({"id": command_id, **fields}).encode()


raw_payloads = (
    st.binary(max_size=200)
    | st.builds(
        _payload,
        st.one_of(st.text(max_size=140), st.integers(), st.floats(), st.booleans(), st.none()),
        payload_dicts,
    )
    | st.builds(lambda n, c: (c * n).encode(), st.integers(0, 40_000), st.sampled_from("[{"))
    | st.builds(
        lambda n: ('{"id": 1, "x": ' + "[" * n + "]" * n + "}").encode(), st.integers(0, 40)
    )
)


def _gates() -> st.SearchStrategy[CommandGate]:
    return st.builds(
        CommandGate,
        allow_motion=st.booleans(),
        allow_commissioning=st.booleans(),
        has_credentials=st.booleans(),
        key=st.sampled_from([None, KEY]),
        rig_id=st.just(RIG),
    )


@envelope(examples=1500)
@given(gate=_gates(), name=NAMES, raw=raw_payloads, retained=st.booleans())
def test_no_payload_gets_past_the_gate_unchecked(
    gate: CommandGate, name: str, raw: bytes, retained: bool
) -> None:
    parsed = gate.parse(name, raw, retained=retained, now=NOW)
    if isinstance(parsed, CommandRefusal):
        assert parsed.error
        assert parsed.name == name
        return
    assert isinstance(parsed, Command)
    assert name in COMMAND_NAMES
    assert not retained
    assert nesting_depth(raw, MAX_NESTING) <= MAX_NESTING
    assert isinstance(parsed.fields, FIELDS[name])
    if name in MOTION_COMMANDS:
        assert gate.allow_motion
        assert gate.has_credentials
    if name in COMMISSIONING_COMMANDS:
        assert gate.allow_commissioning
    if gate.key is not None and name != "abort":
        assert parsed.signed  # an unsigned payload never makes it (no key in raw_payloads)


signed_fields = {
    "feed": st.fixed_dictionaries({"rod": st.integers(0, 65535)}),
    "unload": st.fixed_dictionaries({}),
    "abort": st.fixed_dictionaries({}),
    "teach": st.fixed_dictionaries(
        {
            "label": st.text(
                # No DEL (0x7f): a label is a CSV cell, control characters are refused.
                alphabet=st.characters(
                    min_codepoint=32, max_codepoint=0x2FFF, exclude_characters="\x7f"
                ),
                max_size=64,
            )
        }
    ),
    "zero": st.fixed_dictionaries(
        {
            "sensor": st.sampled_from(["lift", "translation", "angle"]),
            "value": st.floats(-1e6, 1e6, allow_nan=False),
        }
    ),
    "refit": st.fixed_dictionaries({}),
    "reload": st.fixed_dictionaries({}),
}


@st.composite
def signed_commands(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    name = draw(st.sampled_from(sorted(signed_fields)))
    fields = draw(signed_fields[name])
    skew_s = draw(st.floats(-29.0, 29.0))
    payload = sign(
        name,
        {"id": draw(st.integers(0, 10**6)), **fields},
        KEY,
        rig=RIG,
        now=NOW + dt.timedelta(seconds=skew_s),
        nonce=draw(st.text(min_size=1, max_size=32)),
    )
    return name, payload


@envelope(examples=400)
@given(
    command=signed_commands(),
    tamper=st.sampled_from(["none", "field", "id", "name", "time", "rig"]),
)
def test_a_signed_command_passes_and_any_change_to_it_does_not(
    command: tuple[str, dict[str, Any]], tamper: str
) -> None:
    name, payload = command
    gate = CommandGate(
        allow_motion=True, allow_commissioning=True, has_credentials=True, key=KEY, rig_id=RIG
    )
    if tamper == "field":
        payload = {**payload, "extra": 1}
    elif tamper == "id":
        payload = {**payload, "id": payload["id"] + 1}
    elif tamper == "name":
        payload = {**payload, "command": "abort" if name != "abort" else "feed"}
    elif tamper == "rig":
        payload = {**payload, "rig": "zdy4500lk-02"}  # the same command, another rig
    elif tamper == "time":
        # A millisecond later, well within the skew: refused because the time is signed.
        later = dt.datetime.fromisoformat(payload["auth"]["time"]) + dt.timedelta(milliseconds=1)
        payload = {**payload, "auth": {**payload["auth"], "time": later.isoformat()}}
    parsed = gate.parse(name, json.dumps(payload).encode(), now=NOW)
    if tamper == "none" or (name == "abort" and tamper in ("id", "time")):
        assert isinstance(parsed, Command), parsed
        assert parsed.signed == (name != "abort")
        again = gate.parse(name, json.dumps(payload).encode(), now=NOW)
        if name != "abort":
            assert isinstance(again, CommandRefusal)
            assert "used before" in again.error
    else:
        assert isinstance(parsed, CommandRefusal), (tamper, parsed)


surrogates = st.characters(min_codepoint=0xD800, max_codepoint=0xDFFF)


@envelope(examples=300)
@given(
    name=NAMES,
    where=st.sampled_from(["nonce", "hmac", "time", "label", "key", "id", "rig"]),
    text=st.lists(surrogates | st.characters(max_codepoint=0x7F), min_size=1, max_size=8).map(
        "".join
    ),
    keyed=st.booleans(),
)
@example(name="teach", where="nonce", text="\ud800\udc00", keyed=False)
def test_a_lone_surrogate_anywhere_is_refused_and_never_raises(
    name: str, where: str, text: str, keyed: bool
) -> None:
    """JSON may escape a lone surrogate ("\\ud800"), which no UTF-8 text can hold: the
    signature's canonical text could not be made of it."""
    # A high surrogate before a low one is no lone surrogate: JSON reads the pair of
    # escapes as one character beyond the BMP (found by the long run: "\ud800\udc00",
    # a valid teach). Lone is what stays a surrogate once JSON has read it.
    if not any(0xD800 <= ord(c) <= 0xDFFF for c in json.loads(json.dumps(text))):
        text += "\ud800"
    payload: dict[str, Any] = {
        "id": text if where == "id" else 1,
        "command": name,
        "label" if where != "key" else text: text if where == "label" else "x",
        "auth": {"time": NOW.isoformat(), "nonce": "n", "hmac": "00"},
    }
    if where in ("nonce", "hmac", "time"):
        payload["auth"][where] = text
    if where == "rig":
        payload["rig"] = text
    gate = CommandGate(
        allow_motion=True,
        allow_commissioning=True,
        has_credentials=True,
        key=KEY if keyed else None,
        rig_id=RIG,
    )
    parsed = gate.parse(name, json.dumps(payload).encode(), now=NOW)
    assert isinstance(parsed, CommandRefusal), parsed


@envelope(examples=300)
@given(raw=st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_the_nesting_scan_agrees_with_the_parser(raw: bytes) -> None:
    depth = nesting_depth(raw, 10**6)
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):
        return

    def deepest(value: Any) -> int:
        if isinstance(value, list):
            return 1 + max((deepest(v) for v in value), default=0)
        if isinstance(value, dict):
            return 1 + max((deepest(v) for v in value.values()), default=0)
        return 0

    assert depth == deepest(data)


pair_keys = st.sampled_from(["rod", "label", "refit", "sensor", "value", "id", "x", "", "a=b"])
pair_values = st.one_of(
    st.text(max_size=20),
    st.sampled_from(["lift", "angle", "150", "-1", "1e400", "true", "null", '"q"', "[1]", "NaN"]),
)


@envelope(examples=600)
@given(
    name=NAMES,
    pairs=st.lists(st.tuples(pair_keys, pair_values).map("=".join), max_size=4),
    signed=st.booleans(),
)
def test_what_rodfeed_command_sends_the_gateway_accepts(
    name: str, pairs: list[str], signed: bool
) -> None:
    from gateway.cli.command import build_payload  # noqa: PLC0415
    from gateway.shared.inputs import BadInputError  # noqa: PLC0415

    key = KEY if signed else None
    refused: BadInputError | None = None
    try:
        payload = build_payload(name, pairs, key, NOW, rig=RIG)
    except BadInputError as exc:
        refused = exc
    if refused is not None:
        assert str(refused).startswith("command")
        return
    gate = CommandGate(
        allow_motion=True, allow_commissioning=True, has_credentials=True, key=key, rig_id=RIG
    )
    parsed = gate.parse(name, json.dumps(payload).encode(), now=NOW)
    assert isinstance(parsed, Command), parsed
    assert parsed.id == payload["id"]
