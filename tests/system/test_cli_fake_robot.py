"""`rodfeed fake-robot` as a process: serves both channels, stops cleanly on SIGTERM."""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess

import pytest
from pymodbus.client import ModbusTcpClient

from tests.support.cli import RODFEED


def _request(heartbeat: int) -> bytes:
    # Interfaces §5, built by hand: head, length 38, command 1001, heartbeat, tail.
    return (
        b"MessageHead".ljust(16, b"\0")
        + struct.pack("<HHH", 38, 1001, heartbeat)
        + b"MessageTail".ljust(16, b"\0")
    )


def _recv_exactly(sock: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = sock.recv(size - len(data))
        if not chunk:
            break
        data += chunk
    return data


@pytest.mark.parametrize("faults", [[], ["--fault", "estop", "--fault", "manual"]])
def test_fake_robot_serves_and_stops_on_sigterm(faults: list[str]) -> None:
    process = subprocess.Popen(
        [RODFEED, "fake-robot", "--status-port", "0", "--modbus-port", "0", *faults],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        started = json.loads(process.stdout.readline())
        with socket.create_connection(("127.0.0.1", started["status_port"]), timeout=5) as sock:
            sock.sendall(_request(4242))
            reply = _recv_exactly(sock, 788)
        assert len(reply) == 788
        assert reply[:16] == b"MessageHead".ljust(16, b"\0")
        assert struct.unpack_from("<HHH", reply, 16) == (788, 1001, 4242)
        estop_clear, mode = reply[23], struct.unpack_from("<H", reply, 30)[0]
        if faults:
            assert (estop_clear, mode) == (0, 1)
        else:
            assert (estop_clear, mode) == (1, 3)
        assert reply[772:788] == b"MessageTail".ljust(16, b"\0")
        client = ModbusTcpClient("127.0.0.1", port=started["modbus_port"])
        assert client.connect()
        registers = client.read_holding_registers(0, count=23, device_id=1)
        client.close()
        assert not registers.isError()
        assert len(registers.registers) == 23
    finally:
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=10)
    assert process.returncode == 0, err
    assert "Traceback" not in err


def test_fake_robot_port_in_use_is_a_runtime_failure() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = subprocess.run(
            [RODFEED, "fake-robot", "--status-port", str(port), "--modbus-port", "0"],
            capture_output=True,
            text=True,
            timeout=20,
            check=False,
        )
    assert result.returncode == 1
    assert len(result.stderr.strip().splitlines()) == 1
    assert "cannot serve" in result.stderr
