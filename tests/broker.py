"""A real Mosquitto broker for tests, plus a paho observer client.

`Broker` runs ``mosquitto -c <generated config>`` on a free loopback port: anonymous by
default, or with a password file (``mosquitto_passwd -b``) when given credentials;
persistence off unless asked for (then in the broker's tmp dir). It can be stopped,
started again on the same port, and killed (SIGKILL, so nothing is saved).

Fixtures: `broker_factory` (call it for as many brokers as a test needs; all are killed
at teardown) and `broker` (one anonymous broker). Without ``mosquitto`` they skip, except
under ``CI=true``, where they fail: CI must not pass by skipping the MQTT suite.

`Observer` is a paho-mqtt client on its own network thread, deliberately not aiomqtt and
not `drivers.mqtt`, so the tests do not check the link with the link's own stack.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from config.schema import MqttConfig

START_TIMEOUT_S = 5.0


def find_mosquitto() -> tuple[str, str] | None:
    """(mosquitto, mosquitto_passwd), looking in sbin too: Debian installs it there."""
    path = os.pathsep.join([os.environ.get("PATH", ""), "/usr/sbin", "/usr/local/sbin"])
    broker = shutil.which("mosquitto", path=path)
    passwd = shutil.which("mosquitto_passwd", path=path)
    if broker is None or passwd is None:
        return None
    return broker, passwd


def require_mosquitto() -> tuple[str, str]:
    found = find_mosquitto()
    if found is not None:
        return found
    reason = "mosquitto is not installed (apt-get install mosquitto)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason}; CI=true, so the MQTT tests must not be skipped")
    pytest.skip(reason)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


class Broker:
    """One Mosquitto process with a generated configuration in `directory`."""

    def __init__(
        self,
        directory: Path,
        *,
        credentials: tuple[str, str] | None = None,
        persistence: bool = False,
        port: int | None = None,
    ) -> None:
        self.executable, self._passwd = require_mosquitto()
        self.directory = directory
        self.directory.mkdir(parents=True, exist_ok=True)
        self.host = "127.0.0.1"
        self.port = port if port is not None else free_port()
        self.credentials = credentials
        self.persistence = persistence
        self.log_path = directory / "mosquitto.log"
        self.config_path = directory / "mosquitto.conf"
        self._process: subprocess.Popen[bytes] | None = None
        self._write_config()

    def _write_config(self) -> None:
        lines = [
            f"listener {self.port} {self.host}",
            f"persistence {'true' if self.persistence else 'false'}",
            f"persistence_location {self.directory}/",
            "log_type all",
            f"log_dest file {self.log_path}",
        ]
        if os.geteuid() == 0:
            # As root, mosquitto would switch to the `mosquitto` user, which cannot read
            # the tmp dir.
            lines.append("user root")
        if self.credentials is None:
            lines.append("allow_anonymous true")
        else:
            password_file = self.directory / "passwords"
            user, password = self.credentials
            subprocess.run(
                [self._passwd, "-b", "-c", str(password_file), user, password],
                check=True,
                capture_output=True,
                timeout=10,
            )
            password_file.chmod(0o600)
            lines += ["allow_anonymous false", f"password_file {password_file}"]
        self.config_path.write_text("\n".join(lines) + "\n")

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except FileNotFoundError:
            return ""

    def start(self) -> None:
        """Start on `port` and return once it accepts TCP connections."""
        if self.running:
            raise RuntimeError("broker is already running")
        self._process = subprocess.Popen(
            [self.executable, "-c", str(self.config_path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._process.poll() is not None:
                err = (
                    self._process.stderr.read().decode(errors="replace")
                    if self._process.stderr
                    else ""
                )
                raise RuntimeError(
                    f"mosquitto exited with {self._process.returncode}: {err}\n{self.log()}"
                )
            try:
                with socket.create_connection((self.host, self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.02)
        self.kill()
        raise RuntimeError(f"mosquitto did not listen on {self.port} within {START_TIMEOUT_S} s")

    def _end(self, sig: signal.Signals) -> None:
        process, self._process = self._process, None
        if process is None or process.poll() is not None:
            return
        process.send_signal(sig)
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)
        if process.stderr is not None:
            process.stderr.close()

    def stop(self) -> None:
        """SIGTERM: mosquitto closes client connections (and saves, with persistence)."""
        self._end(signal.SIGTERM)

    def kill(self) -> None:
        self._end(signal.SIGKILL)

    def restart(self) -> None:
        self.stop()
        self.start()

    def mqtt_config(self, **overrides: Any) -> MqttConfig:
        values: dict[str, Any] = {"enabled": True, "host": self.host, "port": self.port}
        if self.credentials is not None:
            values["username"], values["password"] = self.credentials
        values.update(overrides)
        return MqttConfig(**values)


BrokerFactory = Callable[..., Broker]


@pytest.fixture
def broker_factory(tmp_path: Path) -> Iterator[BrokerFactory]:
    made: list[Broker] = []

    def make(
        *,
        credentials: tuple[str, str] | None = None,
        persistence: bool = False,
        start: bool = True,
    ) -> Broker:
        broker = Broker(
            tmp_path / f"broker{len(made)}", credentials=credentials, persistence=persistence
        )
        made.append(broker)
        if start:
            broker.start()
        return broker

    yield make
    for broker in made:
        broker.kill()


@pytest.fixture
def broker(broker_factory: BrokerFactory) -> Broker:
    return broker_factory()


# -- the observer ------------------------------------------------------------------------


@dataclass(frozen=True)
class Received:
    topic: str
    payload: bytes
    retain: bool
    qos: int

    def text(self) -> str:
        return self.payload.decode()


class Observer:
    """A paho client on its own thread; collects every message on its subscriptions."""

    def __init__(
        self,
        broker: Broker,
        *,
        client_id: str = "",
        clean_session: bool = True,
        credentials: tuple[str, str] | None = None,
    ) -> None:
        self.broker = broker
        self.messages: list[Received] = []
        self._lock = threading.Lock()
        self._connected = threading.Event()
        self._subscribed = threading.Event()
        self._client = paho.Client(
            CallbackAPIVersion.VERSION2, client_id=client_id, clean_session=clean_session
        )
        creds = credentials if credentials is not None else broker.credentials
        if creds is not None:
            self._client.username_pw_set(*creds)
        self._connect_rc: Any = None
        self._client.on_connect = self._on_connect
        self._client.on_subscribe = lambda *_: self._subscribed.set()
        self._client.on_message = self._on_message

    def _on_connect(self, _client: Any, _userdata: Any, _flags: Any, rc: Any, *_: Any) -> None:
        self._connect_rc = rc
        self._connected.set()

    def _on_message(self, _client: Any, _userdata: Any, message: paho.MQTTMessage) -> None:
        received = Received(
            message.topic, bytes(message.payload), bool(message.retain), message.qos
        )
        with self._lock:
            self.messages.append(received)

    def connect(self, *topics: str, qos: int = 1) -> Observer:
        """Connect and subscribe (blocking, bounded); returns self."""
        self._client.connect(self.broker.host, self.broker.port, keepalive=30)
        self._client.loop_start()
        if not self._connected.wait(5):
            raise TimeoutError("observer did not connect")
        if self._connect_rc is not None and self._connect_rc.is_failure:
            raise ConnectionError(f"observer refused: {self._connect_rc}")
        for topic in topics:
            self._subscribed.clear()
            self._client.subscribe(topic, qos=qos)
            if not self._subscribed.wait(5):
                raise TimeoutError(f"observer did not subscribe {topic}")
        return self

    def publish(
        self, topic: str, payload: str | bytes, *, qos: int = 1, retain: bool = False
    ) -> None:
        info = self._client.publish(topic, payload, qos=qos, retain=retain)
        info.wait_for_publish(timeout=5)

    def close(self) -> None:
        self._client.disconnect()
        self._client.loop_stop()

    def __enter__(self) -> Observer:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def on(self, topic: str) -> list[Received]:
        with self._lock:
            return [m for m in self.messages if m.topic == topic]

    async def wait_for(
        self,
        predicate: Callable[[list[Received]], bool],
        timeout_s: float = 5.0,
        what: str = "condition",
    ) -> list[Received]:
        """Poll without blocking the event loop (the link under test runs in it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                snapshot = list(self.messages)
            if predicate(snapshot):
                return snapshot
            if time.monotonic() > deadline:
                shown = [(m.topic, m.payload[:80], m.retain) for m in snapshot]
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}: {shown}")
            await asyncio.sleep(0.01)

    async def wait_topic(
        self, topic: str, count: int = 1, timeout_s: float = 5.0
    ) -> list[Received]:
        await self.wait_for(lambda ms: sum(m.topic == topic for m in ms) >= count, timeout_s, topic)
        return self.on(topic)
