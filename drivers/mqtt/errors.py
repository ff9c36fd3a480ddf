"""The MQTT driver's errors (drawn in `drivers/mqtt/__init__.py`)."""

from __future__ import annotations


class MqttLinkError(Exception):
    """Root of the MQTT driver's errors."""


class MqttConnectError(MqttLinkError):
    """Connecting to the broker failed."""


class MqttConnectionLostError(MqttLinkError):
    """An established connection broke."""


class MqttCommandTimeout(MqttLinkError):  # noqa: N818 - pairs with the robot's timeouts
    """A command was published, but no result came within the wait."""
