"""EFORT robot controller link (interfaces §5): status telegram and Modbus target mailbox.

Layers, pure first:

* `telegram`      — `RobotStatus`, `Pose`, the 38-byte request and 788-byte reply codecs,
                    `interlock_reason`; bytes in, values out, no sockets.
* `registers`     — the register map and codec of the target mailbox; pure.
* `mailbox`       — `MailboxClient`: the handshake over
                    `pymodbus.client.AsyncModbusTcpClient`.
* `status_client` — `StatusClient`: polls the telegram, keeps the latest status, reconnects
                    with backoff; link trouble is state (`StatusSnapshot`), not a callback.
* `fake_program`  — `RobotProgram`: the fake controller's robot program behind the
                    mailbox (register image, acknowledgement, motion, status); no sockets.
* `fake_robot`    — `FakeRobot` / `serve_fake_robot`: both channels of §5 around that
                    program, and switchable faults (`Faults`).

Error tree (everything this package raises derives from `RobotError`)::

    RobotError
    ├── RobotLinkError             the TCP link failed: refused, timed out, closed
    │   ├── RobotConnectError      connect refused or not answered within the connect timeout
    │   ├── RobotTimeoutError      a reply did not come within its timeout
    │   └── RobotClosedError       the peer closed the link, or the client is not open
    ├── RobotProtocolError         a telegram or register block that breaks §5
    ├── RobotNotReady              an interlock forbids motion; `.reason` says which
    ├── HandshakeTimeout           the robot program did not acknowledge a sequence in time
    ├── TargetUnacknowledged       a new target was refused: an earlier sequence is unacknowledged
    ├── UnsafeTarget               a target not finite or outside the robot's workspace
    ├── ArrivalTimeout             the robot acknowledged but did not arrive in time
    └── RobotProgramError          the robot program reported state ERROR; `.code` is its code

Third-party exceptions (`OSError`, `TimeoutError`, `asyncio.IncompleteReadError`,
`pymodbus.exceptions.ModbusException`) are translated at the edge of `status_client` and
`mailbox` with ``raise ... from``. Bad arguments (a NaN pose, a sequence out of range) are
plain `ValueError`.
"""

from __future__ import annotations


class RobotError(Exception):
    """Root of the EFORT driver's errors."""


class RobotLinkError(RobotError):
    """The TCP link to the controller failed."""


class RobotConnectError(RobotLinkError):
    """Connecting was refused or not answered in time."""


class RobotTimeoutError(RobotLinkError):
    """A reply did not arrive within its timeout."""


class RobotClosedError(RobotLinkError):
    """The link was closed by the peer, or is not open."""


class RobotProtocolError(RobotError):
    """Bytes or registers that do not follow interfaces §5."""


class RobotNotReady(RobotError):  # noqa: N818 - name fixed by the gateway contract
    """An interlock forbids moving the robot."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"robot not ready: {reason}")
        self.reason = reason


class HandshakeTimeout(RobotError):  # noqa: N818 - name fixed by the gateway contract
    """The robot program did not acknowledge a written sequence in time."""

    def __init__(self, sequence: int, timeout_s: float) -> None:
        super().__init__(f"sequence {sequence} not acknowledged within {timeout_s:.3g} s")
        self.sequence = sequence
        self.timeout_s = timeout_s


class TargetUnacknowledged(RobotError):  # noqa: N818 - reads as a state, like its siblings
    """A new target was refused because an earlier sequence is still unacknowledged."""

    def __init__(self, pending_sequence: int) -> None:
        super().__init__(
            f"sequence {pending_sequence} was written but never acknowledged; refusing to "
            "write another target (confirm the robot is idle, then call abandon_pending())"
        )
        self.pending_sequence = pending_sequence


class UnsafeTarget(RobotError):  # noqa: N818 - reads as a state, like its siblings
    """A target that must not be written: not finite, or outside the robot's workspace."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class ArrivalTimeout(RobotError):  # noqa: N818 - pairs with HandshakeTimeout
    """The robot did not report arrival within the arrival timeout."""

    def __init__(self, sequence: int, timeout_s: float, detail: str = "") -> None:
        tail = f": {detail}" if detail else ""
        super().__init__(f"sequence {sequence} did not arrive within {timeout_s:.3g} s{tail}")
        self.sequence = sequence
        self.timeout_s = timeout_s


class RobotProgramError(RobotError):
    """The robot program reported state ERROR."""

    def __init__(self, sequence: int, code: int) -> None:
        super().__init__(f"robot program reported error code {code} for sequence {sequence}")
        self.sequence = sequence
        self.code = code


__all__ = [
    "ArrivalTimeout",
    "HandshakeTimeout",
    "RobotClosedError",
    "RobotConnectError",
    "RobotError",
    "RobotLinkError",
    "RobotNotReady",
    "RobotProgramError",
    "RobotProtocolError",
    "RobotTimeoutError",
    "TargetUnacknowledged",
    "UnsafeTarget",
]
