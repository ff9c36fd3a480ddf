"""A real Mosquitto broker for tests, plus a paho observer client.

`Broker` runs ``mosquitto -c <generated config>`` on a free loopback port: anonymous by
default, or with a password file (``mosquitto_passwd -b``) when given credentials (or
several `users`); TLS with `tls` (a `BrokerTls`: its certificate, the CA it checks
clients against, whether it requires a client certificate); persistence off unless asked
for (then in the broker's tmp dir). With `config` it runs that text instead of the
generated listener (a shipped configuration with test paths put in), adding only what a
test needs: its log, its persistence folder, ``user root``. It can be stopped, started
again on the same port, and killed (SIGKILL, so nothing is saved).

Fixtures: `broker_factory` (call it for as many brokers as a test needs; all are killed
at teardown) and `broker` (one anonymous broker). Without ``mosquitto`` they skip, except
under ``CI=true``, where they fail: CI must not pass by skipping the MQTT suite.

`Observer` is a paho-mqtt client on its own network thread, deliberately not aiomqtt and
not `drivers.mqtt`, so the tests do not check the link with the link's own stack; it
speaks TLS to a TLS broker (trusting the broker's CA, with a client certificate if given).
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import ssl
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

from config.links import MqttConfig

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


@dataclass(frozen=True)
class BrokerTls:
    """A TLS listener: the broker's certificate and key, and the CA that signed it (which
    clients trust, and which the broker checks client certificates against)."""

    ca: Path
    cert: Path
    key: Path
    require_certificate: bool = False

    def lines(self) -> list[str]:
        return [
            f"cafile {self.ca}",
            f"certfile {self.cert}",
            f"keyfile {self.key}",
            f"require_certificate {'true' if self.require_certificate else 'false'}",
        ]


class Broker:
    """One Mosquitto process with a generated configuration in `directory`."""

    def __init__(
        self,
        directory: Path,
        *,
        credentials: tuple[str, str] | None = None,
        users: dict[str, str] | None = None,
        persistence: bool = False,
        port: int | None = None,
        tls: BrokerTls | None = None,
        config: str | None = None,
    ) -> None:
        self.executable, self._passwd = require_mosquitto()
        self.directory = directory
        self.directory.mkdir(parents=True, exist_ok=True)
        self.host = "127.0.0.1"
        self.port = port if port is not None else free_port()
        self.credentials = credentials
        self.users = dict(users or {})
        if credentials is not None:
            self.users.setdefault(*credentials)
        self.persistence = persistence
        self.tls = tls
        self.log_path = directory / "mosquitto.log"
        self.config_path = directory / "mosquitto.conf"
        self.password_file = directory / "passwords"
        self._process: subprocess.Popen[bytes] | None = None
        self._write_config(config)

    def _write_passwords(self) -> None:
        for n, (user, password) in enumerate(self.users.items()):
            create = ["-c"] if n == 0 else []
            subprocess.run(
                [self._passwd, "-b", *create, str(self.password_file), user, password],
                check=True,
                capture_output=True,
                timeout=10,
            )
        self.password_file.chmod(0o600)

    def _write_config(self, config: str | None) -> None:
        lines = [
            f"persistence {'true' if self.persistence else 'false'}",
            f"persistence_location {self.directory}/",
            "log_type all",
            f"log_dest file {self.log_path}",
        ]
        if os.geteuid() == 0:
            # As root, mosquitto would switch to the `mosquitto` user, which cannot read
            # the tmp dir.
            lines.append("user root")
        if self.users:
            self._write_passwords()
        if config is not None:
            # The given configuration's own listeners and security settings, as they are.
            self.config_path.write_text("\n".join([*lines, config]) + "\n")
            return
        lines.insert(0, f"listener {self.port} {self.host}")
        if self.tls is not None:
            lines += self.tls.lines()
        if not self.users:
            lines.append("allow_anonymous true")
        else:
            lines += ["allow_anonymous false", f"password_file {self.password_file}"]
        self.config_path.write_text("\n".join(lines) + "\n")

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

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
        if self.tls is not None:
            values["tls"], values["ca_file"] = True, str(self.tls.ca)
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
        **options: Any,
    ) -> Broker:
        broker = Broker(
            tmp_path / f"broker{len(made)}",
            credentials=credentials,
            persistence=persistence,
            **options,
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
        port: int | None = None,
        client_cert: tuple[Path, Path] | None = None,
    ) -> None:
        self.broker = broker
        self.port = port if port is not None else broker.port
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
        if broker.tls is not None:
            context = ssl.create_default_context(cafile=str(broker.tls.ca))
            if client_cert is not None:
                context.load_cert_chain(*client_cert)
            self._client.tls_set_context(context)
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
        self._client.connect(self.broker.host, self.port, keepalive=30)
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

    @property
    def client(self) -> paho.Client:
        """The paho client itself, for what a test does beyond `publish`."""
        return self._client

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
