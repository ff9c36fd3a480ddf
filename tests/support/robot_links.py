"""What the tests of the robot links (drivers/efort) share: the robot's side of a link
played by a test, and a client's configuration for a robot on loopback.

* `LoopbackServer`: the base of the scripted controllers (a status-telegram server, a
  raw Modbus server) that answer the clients under test as the test says. It is an
  `AsyncLifecycle`, like the drivers it serves.
* `loopback_config`, `fake_robot_config`: a `RobotConfig` polled fast, on loopback.
* `hand_request`: a status request built by hand at the offsets of interfaces §5, never
  with the driver's own codec; `f32`, `POSE_F32`: float32 values for generated telegrams.

(Its own module: none of the shared ones fits. conftest.py holds fixtures and the rig's
data, gateway_harness.py the whole system, deadline.py the async deadlines, broker.py
Mosquitto.)
"""

from __future__ import annotations

import asyncio
import dataclasses
import struct
from abc import abstractmethod
from typing import Any

from hypothesis import strategies as st

from config.links import RobotConfig
from drivers.efort.fake_robot import FakeRobot
from drivers.efort.telegram import Pose
from drivers.lifecycle import AsyncLifecycle

HEAD16 = b"MessageHead\0\0\0\0\0"
TAIL16 = b"MessageTail\0\0\0\0\0"


def hand_request(heartbeat: int) -> bytes:
    """The 38-byte status request for `heartbeat`, from §5's offsets."""
    return HEAD16 + struct.pack("<HHH", 38, 1001, heartbeat) + TAIL16


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
# Keyword arguments for `st.builds` of a status: each pose field (X .. C) any float32.
POSE_F32 = {field.name: f32 for field in dataclasses.fields(Pose)}


class LoopbackServer(AsyncLifecycle):
    """A TCP server on 127.0.0.1 playing the robot's side of one link for a test.

    ``async with`` listens on a free port (`port`); leaving stops listening and ends
    every connection it still serves. A subclass says in `_handle` what it does on one
    connection; a connection that ends, breaks (an incomplete read, a reset) or is
    cancelled is closed. `connections` counts the connections accepted."""

    port: int = 0
    connections: int = 0
    _server: asyncio.Server | None = None

    @abstractmethod
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """One connection, until it returns (the connection is closed then)."""

    async def _on_enter(self) -> None:
        self._handlers: set[asyncio.Task[Any]] = set()
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", 0)
        self.port = self._server.sockets[0].getsockname()[1]

    async def _on_exit(self) -> None:
        assert self._server is not None
        self._server.close()
        for task in list(self._handlers):
            task.cancel()
        await asyncio.gather(*self._handlers, return_exceptions=True)
        await self._server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        self.connections += 1
        try:
            await self._handle(reader, writer)
        except (asyncio.IncompleteReadError, ConnectionError, asyncio.CancelledError):
            return
        finally:
            self._handlers.discard(task)
            writer.close()


# A client on loopback: the status polled every 10 ms, connects and reconnects quick.
LOOPBACK: dict[str, Any] = {
    "host": "127.0.0.1",
    "status_period_ms": 10.0,
    "connect_timeout_ms": 500.0,
    "reconnect_initial_ms": 20.0,
}


def loopback_config(**values: Any) -> RobotConfig:
    """`LOOPBACK`, with `values` added or instead."""
    return RobotConfig(**(LOOPBACK | values))


# The fake robot's home (800, 0, 1200) and the tests' targets lie outside the rig's
# default workspace, which is the gateway's business, not the mailbox's.
WIDE_WORKSPACE: dict[str, Any] = {
    "workspace_min_mm": (-5000.0, -5000.0, -5000.0),
    "workspace_max_mm": (5000.0, 5000.0, 5000.0),
}


def fake_robot_config(robot: FakeRobot, **values: Any) -> RobotConfig:
    """`loopback_config` for a client of `robot`: its two ports, `WIDE_WORKSPACE`, `values`."""
    ports = {"status_port": robot.status_port, "modbus_port": robot.modbus_port}
    return loopback_config(**(ports | WIDE_WORKSPACE | values))
