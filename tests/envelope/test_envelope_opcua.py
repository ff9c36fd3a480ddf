"""OPC UA method calls of any arguments, from any session: what reaches the gateway's
dispatch is always a command the gate validated, from a caller allowed to make it."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from config import load_config
from drivers.mqtt.commands import Command
from drivers.opcua.description import (
    MAX_ARGUMENT_CHARS,
    Answer,
    Call,
    Refusal,
    RefusalKind,
    read_arguments,
)
from gateway.shared.rig_values import rig_commands, rig_values
from gateway.telemetry.opcua import OpcUaFace, permission
from tests.envelope import envelope

CONFIG = load_config(environ={})
OPEN = CONFIG.model_copy(
    update={
        "opcua": CONFIG.opcua.model_copy(update={"allow_commands": True, "port": 4999}),
        "mqtt": CONFIG.mqtt.model_copy(update={"allow_commissioning_commands": True}),
    }
)
COMMANDS = {c.title: c for c in rig_commands()}


@dataclass
class Reply:
    ok: bool = True
    result: dict[str, Any] | None = None
    error: str | None = None


VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(),
    st.text(max_size=80),
    st.text(min_size=MAX_ARGUMENT_CHARS - 2, max_size=MAX_ARGUMENT_CHARS + 2),
    st.sampled_from(["lift", "angle", "translation", "", "\x00", "\ud800", "x\ny"]),
    st.lists(st.integers(), max_size=3),
)


@envelope(300)
@given(
    open_=st.booleans(),
    method=st.sampled_from(sorted(COMMANDS)),
    user=st.sampled_from([None, "operator"]),
    values=st.lists(VALUES, max_size=4),
)
def test_no_call_reaches_the_dispatch_unless_the_gate_and_the_rules_let_it(
    open_: bool, method: str, user: str | None, values: list[Any]
) -> None:
    config = OPEN if open_ else CONFIG
    handled: list[Command] = []

    async def handle(command: Command) -> Reply:
        handled.append(command)
        return Reply()

    face = OpcUaFace(config, rig_values(config), rig_commands(), handle=handle, document=dict)
    described = {m.path[-1]: m for m in face.server.description.methods}[method]

    async def call() -> Answer | Refusal | None:
        arguments = read_arguments(described, values)
        if not isinstance(arguments, dict):
            return None  # the server answers the StatusCode; the handler never runs
        return await described.handler(Call(user, "192.0.2.7", arguments))

    answer = asyncio.run(call())
    command = COMMANDS[method]
    if handled:
        (reached,) = handled
        assert reached.source == "opcua"
        assert reached.name == command.name
        assert permission(config, command, user) is None
        assert isinstance(answer, Answer)
    else:
        assert answer is None or isinstance(answer, Refusal)
        if isinstance(answer, Refusal) and permission(config, command, user) is not None:
            assert answer.kind is RefusalKind.DENIED
    if user is None and command.who != "always":
        assert not handled
