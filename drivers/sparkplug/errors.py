"""The Sparkplug driver's errors (drawn in `drivers/sparkplug/__init__.py`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the pure modules' import of this one loads no broker client
    from drivers.mqtt.errors import TlsFailure


class SparkplugError(Exception):
    """Root of the Sparkplug driver's errors."""


class SparkplugConfigError(SparkplugError):
    """A file `[sparkplug]` names cannot be used (the password file, a TLS file): a
    configuration error, raised at construction (exit 2), never retried."""


class SparkplugConnectError(SparkplugError):
    """Connecting to the broker failed; `tls_failure` says why when TLS did."""

    def __init__(self, message: str, tls_failure: TlsFailure | None = None) -> None:
        super().__init__(message)
        self.tls_failure = tls_failure


class SparkplugConnectionLostError(SparkplugError):
    """An established session broke (the broker went away, a publish or subscribe was
    not acknowledged)."""
