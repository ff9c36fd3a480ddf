"""The commands a logged-in operator may send from the page, as `rodfeed command` does.

Only `PAGE_COMMANDS` (``abort``, ``feed``, ``unload``, ``teach``); their fields are
validated with the gateway's own models (`drivers.mqtt.commands.FIELDS`) before
anything is sent, signed with ``[mqtt] command_key_file`` when one is set, published on
``rodfeed/<rig>/cmd/<name>`` and answered with the gateway's result
(`drivers.mqtt.client.send_command`). The gateway's gates still apply: a command it does
not allow comes back refused, with its words.
"""

from __future__ import annotations

import datetime as dt
import re
import ssl
import uuid
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from pydantic import ValidationError

from config.base import RIG_ID_PATTERN
from config.links import MqttConfig
from drivers.mqtt.client import send_command
from drivers.mqtt.commands import FIELDS, sign
from drivers.mqtt.errors import MqttLinkError

PAGE_COMMANDS = ("abort", "feed", "unload", "teach")
RESULT_TIMEOUT_S = 30.0

Sender = Callable[[str, str, dict[str, Any]], Awaitable[dict[str, Any]]]


class ActionError(ValueError):
    """A command the page may not send as given (answered 400 with the message)."""


def build(
    name: str, rig: object, fields: object, key: bytes | None, now: dt.datetime
) -> tuple[str, dict[str, Any]]:
    """(rig, payload) of a command from the page; `ActionError` saying what is wrong."""
    if name not in PAGE_COMMANDS:
        raise ActionError(f"the page sends only {', '.join(PAGE_COMMANDS)}, not {name!r}")
    if not isinstance(rig, str) or re.fullmatch(RIG_ID_PATTERN, rig) is None:
        raise ActionError("no rig chosen (or not a rig id)")
    if fields is None:
        fields = {}
    if not isinstance(fields, Mapping):
        raise ActionError("fields must be an object")
    # The page's empty inputs mean "not given".
    given = {str(k): v for k, v in fields.items() if v not in (None, "")}
    try:
        FIELDS[name].model_validate(given)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or name
        raise ActionError(f"{name}: {where}: {first['msg']}") from None
    payload: dict[str, Any] = {"id": f"dashboard-{uuid.uuid4().hex[:12]}", **given}
    if key is not None and name != "abort":
        # For this rig alone: the page signs for every rig with one key.
        payload = sign(name, payload, key, rig=rig, now=now, nonce=uuid.uuid4().hex)
    return rig, payload


def broker_sender(config: MqttConfig, tls_context: ssl.SSLContext | None) -> Sender:
    """Sends one command on its own connection and returns the gateway's result; broker
    trouble or no answer is a result with ``ok: false`` and the error in words."""

    async def send(rig: str, name: str, payload: dict[str, Any]) -> dict[str, Any]:
        try:
            return await send_command(
                config, rig, name, payload, timeout_s=RESULT_TIMEOUT_S, tls_context=tls_context
            )
        except MqttLinkError as exc:
            return {"id": payload.get("id"), "ok": False, "error": str(exc)}

    return send
