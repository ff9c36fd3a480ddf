"""Operating the daemon (interfaces §11): what `rodfeed run` says at start, under the
journal and elsewhere; STATUS= through a real notify socket; the metrics of a running
gateway over HTTP, in process and during `rodfeed demo`."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import re
import resource
import signal
import socket
import subprocess
import textwrap
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from prometheus_client import CONTENT_TYPE_LATEST
from prometheus_client.parser import text_string_to_metric_families

from config.links import MetricsConfig
from drivers.can.plc_frames import PlcCommand
from gateway import __version__
from tests.support.broker import free_port
from tests.support.cli import RODFEED
from tests.support.gateway_harness import running_system

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]

STARTUP_PREFIXES = (
    f"rodfeed {__version__}, rig zdy4500lk-01 (ZDY4500LK)",
    "configuration: ",
    "CAN: interface virtual, channel ",
    "robot: 127.0.0.1, status port 9, Modbus TCP port 9 (unit ",
    "MQTT off ([mqtt] enabled = false)",
    "state directory: ",
    "model: none (",
)
# A line of the stamped format starts with its date (gateway.logs.STAMPED_FORMAT).
STAMP = re.compile(r"^\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d")


def fetch(port: int) -> Samples:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        assert response.headers["Content-Type"] == CONTENT_TYPE_LATEST
        text = response.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(samples: Samples, name: str, **labels: str) -> float | None:
    return samples.get((name, tuple(sorted(labels.items()))))


# --- `rodfeed run` as systemd runs it --------------------------------------------------------


def _config(tmp_path: Path) -> Path:
    path = tmp_path / "rodfeed.toml"
    path.write_text(
        textwrap.dedent(f"""
        [can]
        interface = "virtual"
        channel = "daemon-{os.getpid()}-{tmp_path.name}"
        [robot]
        host = "127.0.0.1"
        status_port = 9
        modbus_port = 9
        [paths]
        state_dir = "{tmp_path / "state"}"
        [compensation]
        model = "{tmp_path / "no-model.json"}"
        """)
    )
    return path


@contextlib.contextmanager
def notify_socket(tmp_path: Path) -> Iterator[socket.socket]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(tmp_path / "notify"))
        sock.settimeout(0.2)
        yield sock


def _notices(sock: socket.socket, until: str, timeout_s: float = 20.0) -> list[str]:
    """The notify datagrams' KEY=value lines, until one equals `until`."""
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    while until not in lines:
        if time.monotonic() > deadline:
            raise AssertionError(f"no {until!r} from the daemon: {lines}")
        with contextlib.suppress(TimeoutError):
            lines += sock.recv(4096).decode().splitlines()
    return lines


def _run_daemon(
    tmp_path: Path, *args: str, journal: bool
) -> tuple[list[str], list[str], subprocess.CompletedProcess[str]]:
    """`rodfeed run` until READY, then SIGTERM: (stderr lines, notify lines, result)."""
    read_fd, write_fd = os.pipe()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RODFEED_", "JOURNAL_"))}
    env["NOTIFY_SOCKET"] = str(tmp_path / "notify")
    if journal:
        # What systemd sets when stderr is the journal's stream: that stream's dev:inode.
        info = os.fstat(write_fd)
        env["JOURNAL_STREAM"] = f"{info.st_dev}:{info.st_ino}"
    with notify_socket(tmp_path) as sock:
        process = subprocess.Popen(
            [RODFEED, "run", "--config", str(_config(tmp_path)), *args],
            stdout=subprocess.DEVNULL,
            stderr=write_fd,
            env=env,
            text=True,
        )
        os.close(write_fd)
        try:
            notices = _notices(sock, "READY=1")
            process.send_signal(signal.SIGTERM)
            notices += _notices(sock, "STOPPING=1")
            process.wait(timeout=15)
        finally:
            process.kill()
    with os.fdopen(read_fd) as stderr:
        lines = stderr.read().splitlines()
    done = subprocess.CompletedProcess(process.args, process.returncode, "", "\n".join(lines))
    return lines, notices, done


def test_under_the_journal_the_startup_lines_have_no_timestamp(tmp_path: Path) -> None:
    lines, notices, done = _run_daemon(tmp_path, journal=True)
    assert done.returncode == 0, done.stderr
    for prefix in STARTUP_PREFIXES:
        said = [line for line in lines if f"rodfeed.gateway: {prefix}" in line]
        assert len(said) == 1, (prefix, lines)
        # The journal stamps each line itself; the priority prefix gives it the level.
        assert said[0].startswith("<6>INFO rodfeed.gateway: "), said
    assert not [line for line in lines if STAMP.match(line)], lines
    assert f"configuration: shipped default.toml, {tmp_path / 'rodfeed.toml'}" in "\n".join(lines)
    # STATUS= names the state and why it is not ready: no robot, no model.
    status = [n.removeprefix("STATUS=") for n in notices if n.startswith("STATUS=")]
    assert status[0].startswith("rodfeed degraded: "), status
    assert "robot" in status[0]
    assert "model" in status[0] or "compensation" in status[0], status
    assert "STOPPING=1" in notices


def test_elsewhere_each_line_is_stamped_and_the_level_is_obeyed(tmp_path: Path) -> None:
    (tmp_path / "info").mkdir()
    (tmp_path / "warning").mkdir()
    info, _, done = _run_daemon(tmp_path / "info", journal=False)
    assert done.returncode == 0, done.stderr
    startup = [line for line in info if STARTUP_PREFIXES[0] in line]
    assert len(startup) == 1, info
    assert STAMP.match(startup[0]), info
    quiet, _, done = _run_daemon(tmp_path / "warning", "--log-level", "warning", journal=False)
    assert done.returncode == 0, done.stderr
    assert not [line for line in quiet if "INFO" in line], quiet


# --- the metrics of a running gateway ---------------------------------------------------------


async def test_metrics_of_a_serving_gateway_agree_with_what_it_did(
    tmp_path: Path, model: Path
) -> None:
    port = free_port()

    extra = f"[metrics]\nenabled = true\nport = {port}\n"
    async with running_system(tmp_path, model=model, extra_config=extra) as system:
        for rod in (1, 2, 3):
            assert await system.feed(rod=rod) == [0x00, 0x01, 0x02]
        assert await system.feed(PlcCommand.UNLOAD, rod=4) == [0x00, 0x01, 0x02]
        samples = await asyncio.to_thread(fetch, port)
        gateway = system.gateway
        latencies_s = list(gateway.latencies_s)
        snapshot = gateway.tracker.snapshot(time.monotonic())
    assert value(samples, "rodfeed_state", state="ready") == 1.0
    assert sum(v for (n, _), v in samples.items() if n == "rodfeed_state") == 1.0
    placed = "placed"
    assert value(samples, "rodfeed_plc_requests_total", command="feed", outcome=placed) == 3
    assert value(samples, "rodfeed_plc_requests_total", command="unload", outcome=placed) == 1
    # The histogram holds exactly the cycle's own request-to-write latencies.
    assert value(samples, "rodfeed_feed_latency_seconds_count") == len(latencies_s) == 4
    total_s = value(samples, "rodfeed_feed_latency_seconds_sum")
    assert total_s == pytest.approx(sum(latencies_s), rel=1e-9)
    for reading in snapshot.readings:
        # Base units: metres for the lift and translation, radians for the angle.
        family, scale = (
            ("rodfeed_sensor_angle_radians", math.pi / 180)
            if reading.name == "angle"
            else ("rodfeed_sensor_position_meters", 1e-3)
        )
        got = value(samples, family, sensor=reading.name)
        assert got == pytest.approx(reading.value * scale, abs=1.0 * scale), reading
        age_s = value(samples, "rodfeed_sensor_age_seconds", sensor=reading.name)
        assert age_s is not None
        assert 0.0 <= age_s < 1.0
    assert (value(samples, "rodfeed_can_frames_total", kind="pdo") or 0) > 10
    assert value(samples, "rodfeed_can_frames_total", kind="plc_request") == 4
    # MQTT is off here: no value (not a 0 that would look like a lost broker).
    assert value(samples, "rodfeed_mqtt_connected") is None


async def test_a_metrics_port_in_use_is_said_and_the_rig_is_served(
    tmp_path: Path, model: Path
) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]

        async def body() -> None:
            extra = f"[metrics]\nenabled = true\nport = {port}\n"
            async with running_system(tmp_path, model=model, extra_config=extra) as system:
                assert await system.feed(rod=1) == [0x00, 0x01, 0x02]
                faults = system.events_of("fault")
            assert [f["what"] for f in faults] == ["metrics"], faults
            assert str(port) in faults[0]["message"]

        await body()


def test_curl_of_metrics_during_the_demo(tmp_path: Path) -> None:
    # What an integrator does: the demo (simulated rig, virtual CAN, fake robot) with the
    # metrics on, and a scrape while it runs.
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")}
    env |= {"RODFEED_METRICS__ENABLED": "true", "RODFEED_METRICS__PORT": str(port)}
    process = subprocess.Popen(
        [RODFEED, "demo", "--duration", "8", "--non-interactive", "--seed", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        cwd=tmp_path,
        text=True,
    )
    try:
        samples: Samples = {}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and process.poll() is None:
            with contextlib.suppress(OSError):
                samples = fetch(port)
                placed = {"command": "feed", "outcome": "placed"}
                if value(samples, "rodfeed_plc_requests_total", **placed):
                    break
            time.sleep(0.3)
        process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 0
    count = value(samples, "rodfeed_feed_latency_seconds_count")
    assert count is not None, samples
    assert count >= 1, samples
    mean_s = (value(samples, "rodfeed_feed_latency_seconds_sum") or 0.0) / count
    assert 0.0 < mean_s < 0.5
    assert (value(samples, "rodfeed_can_frames_total", kind="pdo") or 0) > 0
    states = {labels: v for (n, labels), v in samples.items() if n == "rodfeed_state"}
    assert sorted(states.values()) == [0.0] * (len(states) - 1) + [1.0]
    assert {n for n, _ in samples} >= {
        "rodfeed_sensor_position_meters",
        "rodfeed_sensor_angle_radians",
        "rodfeed_sensor_age_seconds",
        "rodfeed_plc_requests_total",
    }


# --- resources: a flood of connections, the notify socket, repeated errors --------------------


def test_a_flood_of_idle_metrics_connections_under_a_low_file_limit(tmp_path: Path) -> None:
    """`rodfeed run` with 128 file descriptors (systemd's default is 1024; the flood is
    scaled to it), 200 idle connections to /metrics: a scrape is still answered, the
    watchdog pings keep coming, the process holds no more than its limit of connections,
    never runs out of descriptors, and the journal stays small. 128: the process's own
    (about 30) and the listener's worst moment (`drivers.http`: OVERFLOW + 1 times
    max_connections, 48) fit with room to spare on a loaded machine; 200 connections
    held would not."""
    port = free_port()
    config = _config(tmp_path)
    config.write_text(config.read_text() + f"[metrics]\nenabled = true\nport = {port}\n")
    limit = 128
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RODFEED_", "JOURNAL_"))}
    env |= {"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1500000"}
    err_path = tmp_path / "stderr"

    def low_limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))

    with notify_socket(tmp_path) as sock, err_path.open("wb") as err:
        process = subprocess.Popen(
            [RODFEED, "run", "--config", str(config)],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            preexec_fn=low_limit,  # noqa: PLW1509 - setrlimit only, before exec
        )
        idle: list[socket.socket] = []
        try:
            _notices(sock, "READY=1")
            before = len(os.listdir(f"/proc/{process.pid}/fd"))
            for _ in range(200):
                conn = socket.socket()
                conn.settimeout(0.5)
                with contextlib.suppress(OSError):
                    conn.connect(("127.0.0.1", port))
                idle.append(conn)
            time.sleep(1.0)
            samples = fetch(port)
            held = len(os.listdir(f"/proc/{process.pid}/fd"))
            # Pings at a third of 1.5 s: at least five in three seconds, if the loop lives.
            lines: list[str] = []
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                with contextlib.suppress(TimeoutError):
                    lines += sock.recv(4096).decode().splitlines()
            samples_after = fetch(port)
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=15)
        finally:
            for conn in idle:
                conn.close()
            process.kill()
    assert value(samples, "rodfeed_state", state="degraded") == 1.0
    assert value(samples_after, "rodfeed_state", state="degraded") == 1.0
    assert lines.count("WATCHDOG=1") >= 4, lines
    # The listener's connections and a scrape's, no more.
    assert held <= before + MetricsConfig().max_connections + 2, (before, held)
    said = err_path.read_bytes()
    assert len(said) < 20_000, said[-3000:]
    assert b"Traceback" not in said, said[-3000:]
    assert process.returncode == 0


def test_the_notify_socket_is_kept_and_opened_again_after_a_failure(tmp_path: Path) -> None:
    """A process with no file descriptor left still pings the watchdog (one socket for
    its life), and a notify socket that went away and came back is found again."""
    from drivers.systemd import Notifier  # noqa: PLC0415

    path = tmp_path / "notify"
    notifier = Notifier({"NOTIFY_SOCKET": str(path)})
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    with notify_socket(tmp_path) as sock:
        assert notifier.ready("ready")
        assert sock.recv(64) == b"READY=1\nSTATUS=ready"
        taken: list[int] = []
        resource.setrlimit(resource.RLIMIT_NOFILE, (len(os.listdir("/proc/self/fd")) + 8, hard))
        try:
            with contextlib.suppress(OSError):
                while True:
                    taken.append(os.open(os.devnull, os.O_RDONLY))
            for _ in range(20):
                assert notifier.watchdog(), "no watchdog ping without a free descriptor"
                assert sock.recv(64) == b"WATCHDOG=1"
        finally:
            for fd in taken:
                os.close(fd)
            resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    # systemd away: a failure, said as False, never raised; then found again.
    path.unlink(missing_ok=True)
    assert notifier.watchdog() is False
    with notify_socket(tmp_path) as sock:
        assert notifier.watchdog()
        assert _notices(sock, "WATCHDOG=1")


def test_a_repeated_loop_error_is_said_once_a_minute_with_a_count(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from drivers.repeats import LoopErrors  # noqa: PLC0415

    now = [0.0]
    errors = LoopErrors(clock=lambda: now[0])
    loop = asyncio.new_event_loop()
    try:
        errors.install(loop)
        exc = OSError(24, "Too many open files")
        context = {"message": "socket.accept() out of system resource", "exception": exc}
        with caplog.at_level(logging.ERROR, logger="asyncio"):
            for _ in range(1000):
                loop.call_exception_handler(context)
            assert len(caplog.records) == 1
            assert caplog.records[0].exc_info is not None  # the first in full
            now[0] = 61.0
            loop.call_exception_handler(context)
            assert len(caplog.records) == 2
            assert "1000 times in the last 60 s" in caplog.records[1].getMessage()
            # Another kind is its own.
            loop.call_exception_handler({"message": "other", "exception": ValueError()})
            assert len(caplog.records) == 3
            # What is counted and never followed by another is said all the same.
            loop.call_exception_handler(context)
            errors.flush()
            assert "1 more times" in caplog.records[-1].getMessage()
    finally:
        loop.close()
