"""The gateway's errors (the tree is drawn in `gateway/__init__.py`)."""

from __future__ import annotations


class GatewayError(Exception):
    """Root of the errors the gateway raises."""


class GatewayFault(GatewayError):  # noqa: N818 - a state of the service, not a bug
    """The gateway cannot go on (the CAN link failed); systemd restarts it."""


class CommandError(GatewayError):
    """A command that cannot be carried out now; answered with an error, nothing changed."""
