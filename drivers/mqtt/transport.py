"""The edge to aiomqtt: every aiomqtt import of the project is in this module.

`make_client` builds one `aiomqtt.Client` from the validated `MqttConfig` (a fresh one
per connection attempt, inside the running loop, as aiomqtt v2 requires), and
`mqtt_errors` translates aiomqtt's and the socket's exceptions into the driver's own
(`drivers.mqtt.errors`) with ``raise ... from``, in one place.
"""

from __future__ import annotations

import contextlib
import functools
import ssl
from collections.abc import Iterator

import aiomqtt

from config.schema import MqttConfig
from drivers.mqtt.errors import MqttLinkError

Client = aiomqtt.Client
Message = aiomqtt.Message
MqttError = aiomqtt.MqttError


@functools.cache
def _default_tls() -> ssl.SSLContext:
    # Loading the system CA store reads files; once per process is enough.
    return ssl.create_default_context()


def make_client(
    config: MqttConfig,
    identifier: str,
    *,
    will: tuple[str, bytes] | None = None,
    tls_context: ssl.SSLContext | None = None,
    keepalive_s: int = 15,
    timeout_s: float = 5.0,
) -> aiomqtt.Client:
    """A client for one connection attempt; `will` is (topic, payload), retained, QoS 1."""
    tls = None
    if config.tls:
        tls = tls_context if tls_context is not None else _default_tls()
    return aiomqtt.Client(
        config.host,
        config.port,
        username=config.username or None,
        password=(config.password or None) if config.username else None,
        identifier=identifier,
        will=None if will is None else aiomqtt.Will(will[0], will[1], qos=1, retain=True),
        clean_session=True,
        keepalive=keepalive_s,
        timeout=timeout_s,
        tls_context=tls,
    )


@contextlib.contextmanager
def mqtt_errors(error: type[MqttLinkError], what: str) -> Iterator[None]:
    """aiomqtt's `MqttError` and `OSError` inside become `error(f"{what}: ...")`."""
    try:
        yield
    except (aiomqtt.MqttError, OSError) as exc:
        raise error(f"{what}: {exc}") from exc
