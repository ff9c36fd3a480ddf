"""The MQTT driver's errors (drawn in `drivers/mqtt/__init__.py`)."""

from __future__ import annotations

from enum import StrEnum


class MqttLinkError(Exception):
    """Root of the MQTT driver's errors."""


class MqttConfigError(MqttLinkError):
    """A file the MQTT configuration names cannot be used (a configuration error: the
    daemon refuses to start, exit 2, instead of retrying what cannot get better)."""


class MqttTlsConfigError(MqttConfigError):
    """`ca_file`, `cert_file` or `key_file` cannot be read or is not a usable PEM file."""


class MqttConnectError(MqttLinkError):
    """Connecting to the broker failed."""


class TlsFailure(StrEnum):
    """Why a TLS handshake with the broker failed (`MqttTlsError.failure`)."""

    UNTRUSTED = "untrusted"  # the broker's certificate does not chain to a trusted CA
    HOST_NAME = "host-name"  # it does not name the host rodfeed connects to
    EXPIRED = "expired"
    NOT_YET_VALID = "not-yet-valid"
    BAD_CERTIFICATE = "bad-certificate"  # any other reason the certificate is refused
    CLIENT_CERTIFICATE_REQUIRED = "client-certificate-required"
    CLIENT_CERTIFICATE_REFUSED = "client-certificate-refused"
    HANDSHAKE = "handshake"  # anything else: not a TLS port, no common protocol version


class MqttTlsError(MqttConnectError):
    """The TLS handshake with the broker failed; `failure` says why."""

    def __init__(self, message: str, failure: TlsFailure) -> None:
        super().__init__(message)
        self.failure = failure


class MqttConnectionLostError(MqttLinkError):
    """An established connection broke."""


class MqttCommandTimeout(MqttLinkError):  # noqa: N818 - pairs with the robot's timeouts
    """A command was published, but no result came within the wait."""
