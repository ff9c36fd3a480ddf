"""`send_command`: one command on ``rodfeed/<rig>/cmd/<name>``, and its result.

For operators and scripts (`rodfeed command`): connect with the configured broker
settings, subscribe to ``cmd/<name>/result`` before publishing (so the answer cannot be
missed), publish the payload at QoS 1 (never retained: a retained command is refused),
and return the first result that carries the request's id. TLS is the gateway's: the
same `transport.build_tls_context` (pass `tls_context` to build it once, before the
loop), the same verified certificate and host name. Broker trouble is
`MqttConnectError` (`MqttTlsError` when the handshake failed) / `MqttConnectionLostError`;
no answer in time is `MqttCommandTimeout`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import uuid
from typing import Any

from config.links import MqttConfig
from drivers.mqtt import transport
from drivers.mqtt.errors import MqttCommandTimeout, MqttConnectionLostError


async def send_command(
    config: MqttConfig,
    rig_id: str,
    name: str,
    payload: dict[str, Any],
    *,
    timeout_s: float = 60.0,
    tls_context: ssl.SSLContext | None = None,
) -> dict[str, Any]:
    """Publish `payload` on ``cmd/<name>`` and return the result with its id.

    `ValueError` before connecting for a signed payload that names another rig (it would
    be refused: `commands.sign` binds a command to one rig)."""
    if "auth" in payload and payload.get("rig") != rig_id:
        raise ValueError(f"the payload is signed for rig {payload.get('rig')!r}, not {rig_id!r}")
    base = f"rodfeed/{rig_id}"
    where = transport.broker_url(config)
    client = await transport.connect(
        config, f"rodfeed-command-{uuid.uuid4().hex[:8]}", tls_context=tls_context
    )
    try:
        with transport.mqtt_errors(MqttConnectionLostError, f"connection to {where} lost"):
            await client.subscribe(f"{base}/cmd/{name}/result", qos=1)
            await client.publish(f"{base}/cmd/{name}", json.dumps(payload).encode(), qos=1)
            try:
                async with asyncio.timeout(timeout_s):
                    async for message in client.messages:
                        result = _result(message.payload)
                        if result is not None and result.get("id") == payload.get("id"):
                            return result
            except TimeoutError:
                raise MqttCommandTimeout(
                    f"no result on {base}/cmd/{name}/result within {timeout_s:g} s "
                    f"(is rodfeed run serving rig {rig_id!r} on {where}?)"
                ) from None
            raise MqttConnectionLostError(f"connection to {where} lost: message stream ended")
    finally:
        # A failing disconnect must not hide the answer or the error before it.
        with contextlib.suppress(transport.MqttError, OSError):
            await client.__aexit__(None, None, None)


def _result(raw: object) -> dict[str, Any] | None:
    if not isinstance(raw, bytes | bytearray):
        return None
    try:
        body = json.loads(raw)
    except (ValueError, RecursionError):
        return None
    return body if isinstance(body, dict) else None
