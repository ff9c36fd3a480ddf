"""The configuration of rodfeed's links to the world (interfaces §4–§6, §10–§12, §15): the
CAN bus, the EFORT controller, the MQTT broker, the Sparkplug B edge node, the metrics
endpoint, the dashboard page, the OPC UA server.
Frozen pydantic models like the rest of `config.schema`, which assembles them.
"""

from __future__ import annotations

import ipaddress
import re
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator, model_validator

from config.base import (
    RIG_ID_PATTERN,
    Finite,
    Frozen,
    KeysError,
    Millis,
    PeriodMillis,
    topic_levels,
)

CanId = Annotated[int, Field(ge=0, le=0x7FF)]


class CanConfig(Frozen):
    """The CAN link (interfaces §4). Node ids of the encoders are in `sensors`."""

    interface: str = "virtual"
    channel: str = "rodfeed"
    bitrate: int = Field(default=500_000, gt=0, le=8_000_000)
    tpdo1_base: CanId = 0x180
    heartbeat_base: CanId = 0x700
    nmt_id: CanId = 0x000
    plc_request_id: CanId = 0x210
    plc_answer_id: CanId = 0x290
    pdo_cycle_ms: PeriodMillis = 20.0
    # A sensor is stale when no PDO came within this many cycles.
    stale_after_cycles: float = Field(default=5.0, ge=1, le=10_000, allow_inf_nan=False)
    # 0: devices may send no heartbeat (producer time 0x1017 = 0); staleness then
    # comes from PDOs alone.
    heartbeat_timeout_ms: float = Field(default=0.0, ge=0, le=3_600_000, allow_inf_nan=False)
    # A repeated sequence number within this window is a retransmission.
    retransmission_window_s: float = Field(default=10.0, gt=0, le=3600, allow_inf_nan=False)
    receive_queue_frames: int = Field(default=4096, ge=16, le=1_000_000)
    # Device management (interfaces §9) waits this long for each SDO answer of a node; a
    # whole transfer takes at most 3 answers (drivers.can.sdo.MAX_EXCHANGES).
    sdo_timeout_ms: Millis = 500.0
    # A sensor refused for its node's traffic (two senders on its TPDO, an EMCY flood with
    # an error in it) is believed again once that traffic has been clean this long.
    traffic_clear_ms: Millis = 5000.0


class RobotConfig(Frozen):
    """The EFORT controller (interfaces §5)."""

    host: str = "127.0.0.1"
    status_port: int = Field(default=8008, ge=1, le=65535)
    modbus_port: int = Field(default=502, ge=1, le=65535)
    modbus_unit: int = Field(default=1, ge=0, le=247)
    mailbox_base_register: int = Field(default=0, ge=0, le=65535 - 23)
    word_order: Literal["high_first", "low_first"] = "high_first"
    configuration_flags: int = Field(default=0, ge=0, le=0xFFFF)
    status_period_ms: PeriodMillis = 50.0
    status_timeout_ms: Millis = 500.0
    connect_timeout_ms: Millis = 1000.0
    acknowledge_timeout_ms: Millis = 2000.0
    arrival_timeout_ms: Millis = 30_000.0
    poll_period_ms: PeriodMillis = 20.0
    reconnect_initial_ms: Millis = 200.0
    reconnect_max_ms: Millis = 5000.0
    # The random part of each wait (drivers.backoff): at least half the step, so that a
    # controller that accepts and hangs up is never hammered.
    reconnect_jitter: float = Field(default=0.5, ge=0, le=1, allow_inf_nan=False)
    # Arrival is confirmed when the telegram's pose is this close to the target.
    arrival_position_tolerance_mm: float = Field(default=1.0, gt=0, le=1000, allow_inf_nan=False)
    arrival_angle_tolerance_deg: float = Field(default=0.5, gt=0, le=180, allow_inf_nan=False)
    # The box (robot base frame, x/y/z) a target must lie in before it is written: what
    # the robot can reach at this rig, with the rod (interfaces §14).
    workspace_min_mm: tuple[Finite, Finite, Finite] = (-500.0, 1200.0, -250.0)
    workspace_max_mm: tuple[Finite, Finite, Finite] = (850.0, 1500.0, 1800.0)

    @model_validator(mode="after")
    def _workspace_ordered(self) -> RobotConfig:
        for axis, low, high in zip(
            "xyz", self.workspace_min_mm, self.workspace_max_mm, strict=True
        ):
            if not low < high:
                raise ValueError(
                    f"workspace_min_mm must be below workspace_max_mm in {axis} "
                    f"({low:g} >= {high:g})"
                )
        return self


class MqttConfig(Frozen):
    enabled: bool = False
    host: str = "localhost"
    port: int = Field(default=1883, ge=1, le=65535)
    username: str = ""
    password: str = ""
    tls: bool = False
    # With tls: the CA bundle the broker's certificate must chain to (empty: the system's
    # CAs); a client certificate and its key for mutual TLS (both or neither).
    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""
    allow_motion_commands: bool = False
    # Reconnection backoff (drivers.backoff): full jitter, so that a fleet of rigs behind
    # one broker that restarts does not come back in lock step.
    reconnect_initial_ms: Millis = 500.0
    reconnect_max_ms: Millis = 30_000.0
    reconnect_jitter: float = Field(default=1.0, ge=0, le=1, allow_inf_nan=False)
    # zero, teach, refit and reload change what later targets are (interfaces §14).
    allow_commissioning_commands: bool = False
    # Set: every command but abort must carry an HMAC-SHA256 made with this key.
    command_key_file: str = ""
    # Home Assistant discovery (interfaces §12): its retained configs go under this prefix.
    discovery_prefix: Annotated[str, AfterValidator(topic_levels)] = "homeassistant"

    @model_validator(mode="after")
    def _tls_files(self) -> MqttConfig:
        # Whether the files can be read is checked when the TLS context is built
        # (drivers.mqtt.transport): the configuration may be shown on another machine.
        if bool(self.cert_file) != bool(self.key_file):
            raise KeysError(
                "cert_file and key_file go together (mutual TLS): give both or neither",
                ("mqtt.cert_file", "mqtt.key_file"),
            )
        files = [k for k in ("ca_file", "cert_file", "key_file") if getattr(self, k)]
        if files and not self.tls:
            # A CA file that is silently not used is a connection that is not secured.
            raise KeysError(
                f"{', '.join(files)} set but tls = false: set tls = true to use them",
                ("mqtt.tls", *(f"mqtt.{k}" for k in files)),
            )
        return self


def sparkplug_id(value: str) -> str:
    """A Sparkplug group, edge node or host id: one topic level (`RIG_ID_PATTERN`), since
    each is a level of ``spBv1.0/<group>/<type>/<edge node>`` (a field validator)."""
    if re.fullmatch(RIG_ID_PATTERN, value) is None:
        raise ValueError(
            "must be one MQTT topic level: 1 to 64 characters, none of them "
            "'/', '+', '#' or a control character"
        )
    return value


SparkplugId = Annotated[str, AfterValidator(sparkplug_id)]


class SparkplugConfig(Frozen):
    """The Sparkplug B 3.0 edge node (interfaces §15): a broker session of its own, its
    death certificate the will, topics ``spBv1.0/<group_id>/{NBIRTH|NDEATH|NDATA|NCMD}/
    <edge_node_id>``. The password is read from `password_file`, never written here."""

    enabled: bool = False
    host: str = "localhost"
    port: int = Field(default=1883, ge=1, le=65535)
    tls: bool = False
    ca_file: str = ""
    cert_file: str = ""
    key_file: str = ""
    username: str = ""
    password_file: str = ""
    group_id: SparkplugId = "rodfeed"
    # None: the rig id.
    edge_node_id: SparkplugId | None = None
    # Set: no birth until this host's STATE says it is online (spBv1.0/STATE/<id>).
    primary_host_id: SparkplugId | None = None
    # Rig commands over NCMD beyond abort, through the gate of the MQTT commands.
    allow_commands: bool = False
    reconnect_initial_ms: Millis = 500.0
    reconnect_max_ms: Millis = 30_000.0
    reconnect_jitter: float = Field(default=1.0, ge=0, le=1, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _no_password(cls, data: object) -> object:
        # Said plainly rather than as an unknown key: the password must live elsewhere.
        if isinstance(data, dict) and "password" in data:
            raise KeysError(
                "the password is never written in the configuration: put it in a file "
                "readable only by rodfeed's user and name it in password_file",
                ("sparkplug.password",),
            )
        return data

    @model_validator(mode="after")
    def _files(self) -> SparkplugConfig:
        if bool(self.cert_file) != bool(self.key_file):
            raise KeysError(
                "cert_file and key_file go together (mutual TLS): give both or neither",
                ("sparkplug.cert_file", "sparkplug.key_file"),
            )
        files = [k for k in ("ca_file", "cert_file", "key_file") if getattr(self, k)]
        if files and not self.tls:
            raise KeysError(
                f"{', '.join(files)} set but tls = false: set tls = true to use them",
                ("sparkplug.tls", *(f"sparkplug.{k}" for k in files)),
            )
        if self.password_file and not self.username:
            raise KeysError(
                "password_file set but username empty: a password needs a user name",
                ("sparkplug.password_file", "sparkplug.username"),
            )
        if self.reconnect_initial_ms > self.reconnect_max_ms:
            raise KeysError(
                "reconnect_initial_ms must not be above reconnect_max_ms",
                ("sparkplug.reconnect_initial_ms", "sparkplug.reconnect_max_ms"),
            )
        return self


# What every HTTP listener of rodfeed holds to (drivers.http): its connections, all and
# from one client address (IPv6: one /64), and how long one may sit outside a request
# (a request head or body that does not come, a response that is not read, a kept-alive
# connection between requests) before it is closed. A per-address limit above its total
# is the total.
Connections = Annotated[int, Field(ge=1, le=4096)]
IdleSeconds = Annotated[float, Field(ge=0.1, le=3600, allow_inf_nan=False)]


class MetricsConfig(Frozen):
    """The Prometheus text format at http://host:port/metrics (interfaces §11)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = Field(default=9108, ge=1, le=65535)
    max_connections: Connections = 16
    max_connections_per_address: Connections = 8
    idle_timeout_s: IdleSeconds = 10.0


# `rodfeed dashboard --hash-password`: scrypt$<n>$<r>$<p>$<salt, base64>$<hash, base64>.
PASSWORD_HASH_PATTERN = (
    r"scrypt\$[0-9]{1,8}\$[0-9]{1,3}\$[0-9]{1,3}\$[A-Za-z0-9+/]+={0,2}\$[A-Za-z0-9+/]+={0,2}"
)


class DashboardConfig(Frozen):
    """`rodfeed dashboard`: the operators' web page (interfaces §12). Read-only unless
    `allow_commands`, which needs an operator login checked against a salted scrypt hash
    (never the password itself)."""

    host: str = "127.0.0.1"
    port: int = Field(default=8080, ge=1, le=65535)
    allow_commands: bool = False
    operator_password_hash: str = ""
    # The names (or addresses) a browser may use for the page, as its Host header says;
    # empty: those that make sense for `host` (gateway.dashboard.hosts). A rebinding page
    # reaches the dashboard under its own name, and is refused by this.
    allowed_hosts: tuple[str, ...] = ()
    # HTTPS with these (PEM; both or neither): the session cookie is then Secure.
    cert_file: str = ""
    key_file: str = ""
    # A browser keeps a connection or two per page, and its event stream.
    max_connections: Connections = 128
    max_connections_per_address: Connections = 32
    idle_timeout_s: IdleSeconds = 15.0
    # Open event streams (one per browser tab), in all and from one address; a stream
    # whose browser takes nothing for this long is closed and its place freed.
    max_streams: Connections = 64
    max_streams_per_address: Connections = 8
    stream_send_timeout_s: IdleSeconds = 10.0

    @field_validator("allowed_hosts")
    @classmethod
    def _host_names(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for name in value:
            if not name or any(c in name for c in "/@?#* \t") or len(name) > 253:
                raise ValueError(
                    f"{name!r} is not a host name or address (no port, scheme or wildcard)"
                )
        return value

    @model_validator(mode="after")
    def _tls_files(self) -> DashboardConfig:
        if bool(self.cert_file) != bool(self.key_file):
            raise KeysError(
                "cert_file and key_file go together (HTTPS): give both or neither",
                ("dashboard.cert_file", "dashboard.key_file"),
            )
        return self

    @field_validator("operator_password_hash")
    @classmethod
    def _a_hash(cls, value: str) -> str:
        # The value is never quoted back: a password typed here by mistake stays unseen.
        if value and re.fullmatch(PASSWORD_HASH_PATTERN, value) is None:
            raise ValueError(
                "not a password hash (scrypt$n$r$p$salt$hash); make one with "
                "`rodfeed dashboard --hash-password`, and never put the password itself here"
            )
        return value

    @model_validator(mode="after")
    def _commands_need_a_login(self) -> DashboardConfig:
        if self.allow_commands and not self.operator_password_hash:
            raise KeysError(
                "allow_commands = true needs operator_password_hash (the operator's login; "
                "make it with `rodfeed dashboard --hash-password`)",
                ("dashboard.allow_commands", "dashboard.operator_password_hash"),
            )
        return self


def loopback_host(host: str) -> bool:
    """Whether a listen address reaches only this machine: 127.0.0.0/8, ::1, localhost
    (0.0.0.0 and :: listen on every interface)."""
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


# An OPC UA user name: what a client types, one line of printable text.
OPCUA_USER_PATTERN = r"^[^\x00-\x1f\x7f]{1,64}$"


class OpcuaConfig(Frozen):
    """The OPC UA server for control systems (interfaces §15; docs/opcua.md). On a
    loopback host: anonymous sessions that read, and users beside them when a
    certificate is given; on any other host only Basic256Sha256 SignAndEncrypt, with
    trusted client certificates and users (name → a salted scrypt hash)."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = Field(default=4840, ge=1, le=65535)
    # The server's application instance certificate and its RSA key (PEM or DER).
    cert_file: str = ""
    key_file: str = ""
    # The client certificates the server trusts, each itself (files, or directories of
    # .pem/.der/.crt files); a client whose channel certificate is not among them cannot
    # log in.
    trusted_certs: tuple[str, ...] = ()
    users: dict[str, str] = Field(default_factory=dict)
    # Methods other than Abort (which every session may call); they need a user, and Teach,
    # Zero, Refit and Reload [mqtt] allow_commissioning_commands too (as for Sparkplug).
    allow_commands: bool = False
    max_connections: Connections = 32
    max_connections_per_address: Connections = 8
    max_sessions: int = Field(default=16, ge=1, le=1024)
    max_subscriptions: int = Field(default=64, ge=1, le=4096)
    max_subscriptions_per_session: int = Field(default=8, ge=1, le=256)
    max_monitored_items_per_session: int = Field(default=1000, ge=1, le=100_000)
    max_message_bytes: int = Field(default=64 * 1024, ge=16 * 1024, le=64 * 1024 * 1024)
    max_nodes_per_request: int = Field(default=256, ge=16, le=10_000)
    max_request_bytes_per_s: int = Field(default=64 * 1024, ge=4096, le=64 * 1024 * 1024)
    min_publishing_interval_ms: float = Field(default=50.0, ge=10, le=10_000, allow_inf_nan=False)
    activation_timeout_s: IdleSeconds = 10.0
    max_session_timeout_s: float = Field(default=600.0, ge=10, le=86_400, allow_inf_nan=False)

    @field_validator("users")
    @classmethod
    def _hashes(cls, value: dict[str, str]) -> dict[str, str]:
        if len(value) > 64:
            raise ValueError("at most 64 users")
        for name, text in value.items():
            if re.fullmatch(OPCUA_USER_PATTERN, name) is None:
                raise ValueError("a user name is 1 to 64 characters of one line")
            # The value is never quoted back: a password typed here by mistake stays unseen.
            if re.fullmatch(PASSWORD_HASH_PATTERN, text) is None:
                raise ValueError(
                    f"user {name!r}: not a password hash (scrypt$n$r$p$salt$hash); make one "
                    "with `rodfeed dashboard --hash-password`, never put the password here"
                )
        return value

    @model_validator(mode="after")
    def _security(self) -> OpcuaConfig:
        if bool(self.cert_file) != bool(self.key_file):
            raise KeysError(
                "cert_file and key_file go together: give both or neither",
                ("opcua.cert_file", "opcua.key_file"),
            )
        if not self.enabled:
            return self
        if not loopback_host(self.host):
            missing = [
                f"opcua.{key}"
                for key in ("cert_file", "key_file", "trusted_certs", "users")
                if not getattr(self, key)
            ]
            if missing:
                raise KeysError(
                    f"host {self.host!r} is not loopback: the server then takes only "
                    "Basic256Sha256 SignAndEncrypt with trusted client certificates and users, "
                    f"and needs {', '.join(missing)}",
                    ("opcua.host", *missing),
                )
        if (self.users or self.trusted_certs) and not self.cert_file:
            raise KeysError(
                "users and trusted_certs need cert_file and key_file: a password is taken "
                "only on an encrypted channel",
                ("opcua.users", "opcua.trusted_certs", "opcua.cert_file", "opcua.key_file"),
            )
        if self.allow_commands and not self.users:
            raise KeysError(
                "allow_commands = true needs users: methods other than Abort need a user's session",
                ("opcua.allow_commands", "opcua.users"),
            )
        return self
