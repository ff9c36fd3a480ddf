"""`rodfeed command NAME [--key-file K] [--timeout S] [FIELD=VALUE …]` (interfaces §14).

One command for operators and scripts: the fields are validated here with the same
models the gateway uses (a bad field is bad input, exit 2, before anything is sent),
signed when a key file is given (for the configuration's `rig_id`: the signed text
names the rig, and no other rig carries it out), published on
``rodfeed/<rig>/cmd/<name>``, and the gateway's result is printed as one JSON line.
Exit 0 when the gateway carried the command out, 1 when it refused it or no answer came
(or the broker cannot be reached), 2 for bad input (unknown command, bad field,
unreadable key file, a TLS file of `[mqtt]` that cannot be used). With `[mqtt] tls` it
connects as the gateway does: the same CA, client certificate and host name check.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import math
import uuid
from typing import Any

from pydantic import ValidationError

from config.schema import RodfeedConfig
from drivers.mqtt.client import send_command
from drivers.mqtt.commands import COMMAND_NAMES, FIELDS, sign, valid_id
from drivers.mqtt.errors import MqttConfigError, MqttLinkError
from drivers.mqtt.link import load_command_key
from drivers.mqtt.transport import build_tls_context
from gateway.shared.inputs import BadInputError


def parse_fields(pairs: list[str]) -> dict[str, Any]:
    """FIELD=VALUE pairs: a value that is JSON is taken as JSON, any other as text."""
    fields: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise BadInputError(f"command: expected FIELD=VALUE, got {pair!r}")
        if key in fields:
            raise BadInputError(f"command: field {key!r} given twice")
        try:
            value = json.loads(text, parse_constant=_not_json)
        except (ValueError, RecursionError):
            value = text
        # 1e400 is JSON to Python's parser but no finite number: it stays text.
        fields[key] = value if json_safe(value) else text
    return fields


def _not_json(token: str) -> float:
    raise ValueError(token)


def json_safe(value: object) -> bool:
    """Finite numbers all the way down (what the gateway's parser takes)."""
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list):
        return all(json_safe(v) for v in value)
    if isinstance(value, dict):
        return all(json_safe(v) for v in value.values())
    return True


def build_payload(
    name: str, pairs: list[str], key: bytes | None, now: dt.datetime, *, rig: str
) -> dict[str, Any]:
    """The payload of `name` for rig `rig`, signed with `key` if given (it then names
    the command and the rig: a signed command is carried out by that rig alone)."""
    if name not in COMMAND_NAMES:
        known = ", ".join(sorted(COMMAND_NAMES))
        raise BadInputError(f"command: unknown command {name!r} (known: {known})")
    fields = parse_fields(pairs)
    command_id = fields.pop("id", uuid.uuid4().hex)
    if not valid_id(command_id):
        raise BadInputError("command: id must be a string of at most 128 chars or a number")
    try:
        FIELDS[name].model_validate(fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise BadInputError(f"command {name}: {where}: {first['msg']}") from None
    if fields.get("rig", rig) != rig:
        raise BadInputError(
            f"command: rig {fields['rig']!r} is not the configuration's rig_id {rig!r}"
        )
    if fields.get("command", name) != name:
        raise BadInputError(f"command: field command {fields['command']!r} is not {name!r}")
    payload = {"id": command_id, **fields}
    if key is not None and name != "abort":
        payload = sign(name, payload, key, rig=rig, now=now, nonce=uuid.uuid4().hex)
    return payload


def run_command(config: RodfeedConfig, args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    """(exit status, what to print)."""
    try:
        key = load_command_key(args.key_file) if args.key_file is not None else None
        # Built before anything is sent: a TLS file that cannot be used is bad input.
        tls = build_tls_context(config.mqtt)
    except MqttConfigError as exc:
        raise BadInputError(f"command: {exc}") from exc
    payload = build_payload(args.name, args.fields, key, dt.datetime.now(dt.UTC), rig=config.rig_id)
    try:
        result = asyncio.run(
            send_command(
                config.mqtt,
                config.rig_id,
                args.name,
                payload,
                timeout_s=args.timeout,
                tls_context=tls,
            )
        )
    except MqttLinkError as exc:
        return 1, {"id": payload["id"], "ok": False, "error": str(exc)}
    return (0 if result.get("ok") is True else 1), result
