"""The edge to aiomqtt: every aiomqtt import of the project is in this module.

* `build_tls_context` builds the `ssl.SSLContext` of `[mqtt] tls` from `ca_file` (empty: the
  system's CAs) and, for mutual TLS, `cert_file` + `key_file`; the broker's certificate
  and host name are always verified (`check_hostname` stays on). A file that cannot be
  used is `MqttTlsConfigError`, a configuration error.
* `make_client` builds one `aiomqtt.Client` from the validated `MqttConfig` (a fresh one
  per connection attempt, inside the running loop, as aiomqtt v2 requires).

Each takes any `BrokerSettings` (`MqttConfig` is one; the Sparkplug edge node's session
is another, `drivers.sparkplug.edge`), and `section` names the configuration section in
what it says about a file or a certificate.
* `connect` builds and connects one, and says why it could not: `MqttTlsError` with a
  `TlsFailure` (the broker's certificate untrusted, for another host name, expired; the
  broker refusing ours), else `MqttConnectError`, each naming the broker.
* `mqtt_errors` translates aiomqtt's and the socket's exceptions into the driver's own
  (`drivers.mqtt.errors`) with ``raise ... from``.
"""

from __future__ import annotations

import contextlib
import logging
import re
import ssl
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import aiomqtt

from drivers.mqtt.errors import (
    MqttConnectError,
    MqttLinkError,
    MqttTlsConfigError,
    MqttTlsError,
    TlsFailure,
)

Client = aiomqtt.Client
Message = aiomqtt.Message
MqttError = aiomqtt.MqttError


class BrokerSettings(Protocol):
    """Where the broker is and how to log in: what a client is built from."""

    @property
    def host(self) -> str: ...
    @property
    def port(self) -> int: ...
    @property
    def username(self) -> str: ...
    @property
    def password(self) -> str: ...
    @property
    def tls(self) -> bool: ...
    @property
    def ca_file(self) -> str: ...
    @property
    def cert_file(self) -> str: ...
    @property
    def key_file(self) -> str: ...


# paho's own log lines (through aiomqtt), under the project's name.
_PAHO_LOG = logging.getLogger("drivers.mqtt.paho")


def broker_url(config: BrokerSettings) -> str:
    """How the broker is named in messages: ``mqtts://host:port`` with TLS."""
    return f"{'mqtts' if config.tls else 'mqtt'}://{config.host}:{config.port}"


# -- the TLS context -----------------------------------------------------------------------


def _readable(section: str, key: str, path: str) -> None:
    # ssl names neither the file nor the key when one is missing: say both.
    try:
        with Path(path).open("rb"):
            pass
    except OSError as exc:
        raise MqttTlsConfigError(f"[{section}] {key} {path}: {exc.strerror or exc}") from exc


def _encrypted_key(section: str, key_file: str) -> bytes:
    # Without a password callback OpenSSL would prompt on the terminal, and a daemon
    # has none: an encrypted key is a configuration error.
    raise MqttTlsConfigError(
        f"[{section}] key_file {key_file}: the key is encrypted; rodfeed needs it unencrypted "
        "(readable only by rodfeed's user)"
    )


def build_tls_context(config: BrokerSettings, section: str = "mqtt") -> ssl.SSLContext | None:
    """The TLS context of `config`, None without `tls`; reads the files once."""
    if not config.tls:
        return None
    if config.ca_file:
        _readable(section, "ca_file", config.ca_file)
    try:
        context = ssl.create_default_context(cafile=config.ca_file or None)
    except (ssl.SSLError, OSError) as exc:
        what = f"ca_file {config.ca_file}" if config.ca_file else "the system's CAs"
        raise MqttTlsConfigError(f"[{section}] {what}: not a PEM CA bundle ({exc})") from exc
    # Both already true for a default context; said here because they are the point.
    context.check_hostname = True
    context.verify_mode = ssl.CERT_REQUIRED
    if config.cert_file or config.key_file:
        if not (config.cert_file and config.key_file):  # the schema refuses it too
            raise MqttTlsConfigError(f"[{section}] cert_file and key_file: give both or neither")
        _readable(section, "cert_file", config.cert_file)
        _readable(section, "key_file", config.key_file)
        try:
            context.load_cert_chain(
                config.cert_file,
                config.key_file,
                password=lambda: _encrypted_key(section, config.key_file),
            )
        except (ssl.SSLError, OSError) as exc:
            raise MqttTlsConfigError(
                f"[{section}] cert_file {config.cert_file} / key_file {config.key_file}: "
                f"not a PEM certificate and its key ({exc})"
            ) from exc
    return context


# -- clients -------------------------------------------------------------------------------


class _TlsAlerts(logging.Filter):
    """The last TLS error paho logged for one client.

    With TLS 1.3 the broker checks our certificate after our side of the handshake is
    done: its refusal is an alert that paho's network loop reads, logs and drops, and
    the connect only times out. This filter keeps that line so the timeout can say why.
    """

    def __init__(self) -> None:
        super().__init__()
        self.last: str | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "[SSL" in message:
            self.last = message
        # The client's logger lets WARNING and above through so this filter sees them;
        # what is passed on follows the level configured for the paho logger.
        return record.levelno >= _PAHO_LOG.getEffectiveLevel()


def _client_logger(alerts: _TlsAlerts) -> logging.Logger:
    # One logger per client (not registered, collected with the client), so that two
    # clients' alerts cannot be mixed up; its records go on to `_PAHO_LOG`'s handlers.
    logger = logging.Logger(_PAHO_LOG.name, logging.WARNING)
    logger.parent = _PAHO_LOG
    logger.addFilter(alerts)
    return logger


def make_client(
    config: BrokerSettings,
    identifier: str,
    *,
    will: tuple[str, bytes] | None = None,
    will_retain: bool = True,
    tls_context: ssl.SSLContext | None = None,
    keepalive_s: int = 15,
    timeout_s: float = 5.0,
    logger: logging.Logger | None = None,
    section: str = "mqtt",
) -> aiomqtt.Client:
    """A client for one connection attempt; `will` is (topic, payload), QoS 1, retained
    unless `will_retain` is false (a Sparkplug NDEATH is not retained).

    With `tls` and no `tls_context`, the context is built from `config` (its files read
    now: `MqttTlsConfigError`)."""
    tls = None
    if config.tls:
        tls = tls_context if tls_context is not None else build_tls_context(config, section)
    return aiomqtt.Client(
        config.host,
        config.port,
        username=config.username or None,
        password=(config.password or None) if config.username else None,
        identifier=identifier,
        will=None if will is None else aiomqtt.Will(will[0], will[1], qos=1, retain=will_retain),
        clean_session=True,
        keepalive=keepalive_s,
        timeout=timeout_s,
        tls_context=tls,
        logger=logger,
    )


async def connect(
    config: BrokerSettings,
    identifier: str,
    *,
    will: tuple[str, bytes] | None = None,
    will_retain: bool = True,
    tls_context: ssl.SSLContext | None = None,
    keepalive_s: int = 15,
    timeout_s: float = 5.0,
    section: str = "mqtt",
) -> aiomqtt.Client:
    """A connected client (leave it with ``await client.__aexit__(None, None, None)``).

    `MqttTlsError` when the TLS handshake failed, `MqttConnectError` otherwise; both
    name the broker."""
    alerts = _TlsAlerts()
    client = make_client(
        config,
        identifier,
        will=will,
        will_retain=will_retain,
        tls_context=tls_context,
        keepalive_s=keepalive_s,
        timeout_s=timeout_s,
        logger=_client_logger(alerts),
        section=section,
    )
    try:
        await client.__aenter__()
    except (aiomqtt.MqttError, OSError) as exc:
        raise connect_error(config, exc, alerts.last, section) from exc
    return client


# -- why a connect failed ------------------------------------------------------------------

# OpenSSL's X509_V_ERR_* codes (x509_vfy.h) that say what was wrong with the certificate.
_VERIFY_CODES = {
    9: TlsFailure.NOT_YET_VALID,
    10: TlsFailure.EXPIRED,
    2: TlsFailure.UNTRUSTED,  # unable to get issuer certificate
    18: TlsFailure.UNTRUSTED,  # self-signed certificate
    19: TlsFailure.UNTRUSTED,  # self-signed certificate in certificate chain
    20: TlsFailure.UNTRUSTED,  # unable to get local issuer certificate
    21: TlsFailure.UNTRUSTED,  # unable to verify the first certificate
    27: TlsFailure.UNTRUSTED,  # certificate not trusted
    62: TlsFailure.HOST_NAME,  # hostname mismatch
    64: TlsFailure.HOST_NAME,  # IP address mismatch
}
# The alerts with which a broker refuses (or asks for) our certificate.
_CLIENT_ALERTS = re.compile(
    r"ALERT_(CERTIFICATE_REQUIRED|UNKNOWN_CA|BAD_CERTIFICATE|CERTIFICATE_EXPIRED|"
    r"CERTIFICATE_UNKNOWN|CERTIFICATE_REVOKED|UNSUPPORTED_CERTIFICATE|ACCESS_DENIED)"
)
_SSL_REASON = re.compile(r"\[SSL: \w+\] ([^(]+?)\s*(\(_ssl\.c:\d+\))?$")


def _causes(exc: BaseException) -> Iterator[BaseException]:
    # aiomqtt re-raises paho's OSError as MqttError(str(exc)) `from None`: the
    # original is still the context.
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        yield current
        current = current.__cause__ or current.__context__


def _alert_text(text: str) -> str:
    found = _SSL_REASON.search(text)
    return found.group(1) if found else text


def connect_error(
    config: BrokerSettings, exc: BaseException, alert: str | None = None, section: str = "mqtt"
) -> MqttConnectError:
    """The driver's error for a failed connect: `MqttTlsError` when TLS said why."""
    where = f"cannot connect to {broker_url(config)}"
    for cause in _causes(exc):
        if isinstance(cause, ssl.SSLCertVerificationError):
            return _verify_error(config, where, cause)
        if isinstance(cause, ssl.SSLError):
            return _alert_error(config, where, str(cause), section)
    if alert is not None and config.tls:
        return _alert_error(config, where, alert, section)
    return MqttConnectError(f"{where}: {exc}")


def _verify_error(
    config: BrokerSettings, where: str, cause: ssl.SSLCertVerificationError
) -> MqttTlsError:
    failure = _VERIFY_CODES.get(cause.verify_code, TlsFailure.BAD_CERTIFICATE)
    detail = cause.verify_message
    if failure is TlsFailure.UNTRUSTED:
        trusted = f"in ca_file {config.ca_file}" if config.ca_file else "the system trusts"
        text = f"the broker's certificate is not signed by a CA {trusted} ({detail})"
    elif failure is TlsFailure.HOST_NAME:
        text = (
            f"the broker's certificate is not valid for the host name {config.host!r} "
            "(the name rodfeed connects to must be in its subjectAltName)"
        )
    elif failure is TlsFailure.EXPIRED:
        text = "the broker's certificate has expired"
    elif failure is TlsFailure.NOT_YET_VALID:
        text = "the broker's certificate is not valid yet (is this machine's clock right?)"
    else:
        text = f"the broker's certificate is refused ({detail})"
    return MqttTlsError(f"{where}: TLS: {text}", failure)


def _alert_error(
    config: BrokerSettings, where: str, text: str, section: str = "mqtt"
) -> MqttTlsError:
    detail = _alert_text(text)
    client_alert = _CLIENT_ALERTS.search(text)
    if client_alert is not None and client_alert.group(1) == "CERTIFICATE_REQUIRED":
        message = (
            f"the broker requires a client certificate (set [{section}] cert_file and key_file)"
        )
        return MqttTlsError(f"{where}: TLS: {message}", TlsFailure.CLIENT_CERTIFICATE_REQUIRED)
    if client_alert is not None:
        ours = f" {config.cert_file}" if config.cert_file else ""
        message = f"the broker refused our client certificate{ours} ({detail})"
        return MqttTlsError(f"{where}: TLS: {message}", TlsFailure.CLIENT_CERTIFICATE_REFUSED)
    return MqttTlsError(f"{where}: TLS handshake failed ({detail})", TlsFailure.HANDSHAKE)


@contextlib.contextmanager
def mqtt_errors(error: type[MqttLinkError], what: str) -> Iterator[None]:
    """aiomqtt's `MqttError` and `OSError` inside become `error(f"{what}: ...")`."""
    try:
        yield
    except (aiomqtt.MqttError, OSError) as exc:
        raise error(f"{what}: {exc}") from exc
