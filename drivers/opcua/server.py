"""`OpcUaServer`: the edge to asyncua, the only module that imports it.

``async with OpcUaServer(endpoint, security, description, limits) as server`` loads the
standard address space (in a thread: a second or so), builds the description's objects,
variables and methods in their own namespace, and listens; `await server.update(batch)`
writes values, once per batch, only those that changed (each write wakes the monitored
items that watch it); leaving closes every connection.

What asyncua leaves open, and what is done about it here (each a subclass of its part):

* **A client decides nothing about security.** asyncua opens a session on a
  SecurityPolicy None channel even where no None endpoint is offered (such a channel is
  there for discovery: GetEndpoints, FindServers), and takes the certificate a client
  *names* in CreateSession without asking that it be the channel's. Here a session is
  refused on a channel whose policy no endpoint offers, and a session's activation is
  judged on the channel itself (`access.admit`): its policy and mode, its client
  certificate (proven by the channel's handshake) among the trusted ones, the token's
  kind; then, for a user, the password (`access.Logins`, in a worker thread: asyncua
  checks users synchronously, on the event loop).
* **Nobody writes, nobody registers.** The permission rules (`_ReadOnly`) let every
  session read, browse, subscribe and call, and refuse Write, HistoryUpdate, AddNodes,
  DeleteNodes, AddReferences, DeleteReferences and TransferSubscriptions;
  RegisterServer, which asyncua takes without a session, is refused (its table of
  servers grew for every call).
* **Bounded.** Connections in all and per client address; sessions (one pending per
  connection: asyncua kept every session a connection created and never activated);
  subscriptions in all and per session, their publishing interval at least
  `Limits.min_publishing_interval_ms` (asyncua takes 0.001 ms and spins); monitored items
  per session and their queues; a message's bytes, announced or buffered (asyncua
  buffered whatever size a header announced before its limits applied); the messages
  queued per connection; the calls in one request; the time to activate a session.
* **Quiet.** asyncua logs a line at INFO for every request and one at ERROR for every
  request it refuses: its loggers are set to WARNING, and a message that repeats is said
  once a minute with a count (`drivers.repeats`).
* **Methods know their caller.** asyncua calls a method without its session; here a
  session's Call is answered by the description's handler with the session's user, and a
  method the description does not have (asyncua's own) is refused.

Errors: asyncua's exceptions (`UaError`, `ServiceError`, status code errors) and
`OSError` are translated here (`_translated`), into the tree of `drivers.opcua`.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asyncua import Node, Server, ua
from asyncua.common.connection import TransportLimits
from asyncua.common.utils import Buffer, ServiceError
from asyncua.crypto.permission_rules import PermissionRuleset, User, UserRole
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256, SecurityPolicyNone
from asyncua.server.binary_server_asyncio import BinaryServer, OPCUAProtocol
from asyncua.server.internal_server import InternalServer
from asyncua.server.internal_session import InternalSession, SessionState
from asyncua.server.uaprocessor import UaProcessor
from asyncua.ua.ua_binary import struct_from_binary
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa

from drivers.http import client_key
from drivers.lifecycle import AsyncLifecycle
from drivers.opcua import OpcUaBindError, OpcUaSecurityError, OpcUaServerError
from drivers.opcua.access import Logins, Security, Token, admit
from drivers.opcua.description import (
    STATUS_OF,
    UNECE_NAMESPACE,
    Answer,
    Argument,
    Call,
    DataType,
    Description,
    Method,
    Quality,
    Refusal,
    Update,
    Variable,
    check,
    fit,
    read_arguments,
)
from drivers.repeats import Repeats

log = logging.getLogger("rodfeed.opcua")

# The chunk size both sides use (asyncua's, and every stack's usual): a header that
# announces more is refused at once.
CHUNK_BYTES = 65535
# What one read of the socket brings at most (asyncio's selector transports).
_READ_BYTES = 256 * 1024
MAX_CERT_FILE_BYTES = 64 * 1024
# What the cheapest request costs in the pacing of `Limits.max_request_bytes_per_s` (a
# Publish or a one-node Read is tens of bytes, but its answer costs as much as a few
# hundred): at most rate / MIN_REQUEST_COST requests a second.
MIN_REQUEST_COST = 256
MAX_TRUSTED_CERTS = 1000
_VARIANT = {
    DataType.BOOLEAN: ua.VariantType.Boolean,
    DataType.INT64: ua.VariantType.Int64,
    DataType.DOUBLE: ua.VariantType.Double,
    DataType.STRING: ua.VariantType.String,
}
_DATATYPE_ID = {
    DataType.BOOLEAN: ua.ObjectIds.Boolean,
    DataType.INT64: ua.ObjectIds.Int64,
    DataType.DOUBLE: ua.ObjectIds.Double,
    DataType.STRING: ua.ObjectIds.String,
}
_ENCRYPTED = (SecurityPolicyBasic256Sha256.URI, ua.MessageSecurityMode.SignAndEncrypt)


@dataclass(frozen=True)
class Limits:
    """The bounds of one server (module docstring); `gateway`'s `[opcua]` sets them."""

    max_connections: int = 32
    max_connections_per_address: int = 8
    max_sessions: int = 16
    max_subscriptions: int = 64
    max_subscriptions_per_session: int = 8
    max_monitored_items_per_session: int = 1000
    max_message_bytes: int = 64 * 1024
    max_queued_messages: int = 32
    max_calls_per_request: int = 16
    # Nodes (read, browsed, translated, monitored items created) in one request: asyncua
    # answers each node in pure Python on the event loop (tens of µs each).
    max_nodes_per_request: int = 256
    # The bytes of requests taken per second, in all; a request counts at least
    # `MIN_REQUEST_COST` bytes. Beyond, a connection's next request waits its turn (its
    # client slows down, nothing is refused): the server's share of the event loop that
    # serves the PLC stays bounded whatever the clients ask.
    max_request_bytes_per_s: int = 64 * 1024
    min_publishing_interval_ms: float = 50.0
    activation_timeout_s: float = 10.0
    max_session_timeout_s: float = 600.0
    monitored_item_queue: int = 100


@dataclass(frozen=True)
class Endpoint:
    host: str
    port: int
    name: str = "rodfeed"
    # The server's ApplicationUri; with a certificate, the URI its subjectAltName names.
    application_uri: str = "urn:rodfeed"
    path: str = "/rodfeed/"

    def url(self, port: int | None = None) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"opc.tcp://{host}:{self.port if port is None else port}{self.path}"


@dataclass(frozen=True)
class _Admission:
    user: str | None
    refusal: str | None


_ALLOWED_REQUESTS = frozenset(
    ua.NodeId(getattr(ua.ObjectIds, f"{name}Request_Encoding_DefaultBinary"))
    for name in (
        "CreateSession",
        "CloseSession",
        "ActivateSession",
        "Read",
        "Browse",
        "GetEndpoints",
        "FindServers",
        "TranslateBrowsePathsToNodeIds",
        "CreateSubscription",
        "ModifySubscription",
        "DeleteSubscriptions",
        "CreateMonitoredItems",
        "ModifyMonitoredItems",
        "DeleteMonitoredItems",
        "HistoryRead",
        "Publish",
        "Republish",
        "CloseSecureChannel",
        "Call",
        "SetMonitoringMode",
        "SetPublishingMode",
        "RegisterNodes",
        "UnregisterNodes",
    )
)


class _ReadOnly(PermissionRuleset):  # type: ignore[misc]
    """Every session may use the services above and no other (no Write, no node
    management, no TransferSubscriptions); asyncua answers the rest BadUserAccessDenied."""

    def check_validity(self, user: Any, action_type_id: Any, body: Any) -> bool:
        return action_type_id in _ALLOWED_REQUESTS


class _AdmittedElsewhere:
    """asyncua's user manager, called on the event loop: the session's user was decided
    before (`_Processor._admit`), so this only lets activation go on."""

    def get_user(
        self, iserver: Any, username: Any = None, password: Any = None, certificate: Any = None
    ) -> User:
        return User(role=UserRole.Anonymous)


def _variant(datatype: DataType, value: Any) -> ua.Variant:
    # asyncua takes no None in a scalar Variant but a String's: no value is a null Variant.
    if value is None and datatype is not DataType.STRING:
        return ua.Variant()
    return ua.Variant(value, _VARIANT[datatype])


def _status(name: str) -> ua.StatusCode:
    return ua.StatusCode(getattr(ua.StatusCodes, name))


def _service_error(name: str) -> ServiceError:
    return ServiceError(getattr(ua.StatusCodes, name))


class _Session(InternalSession):  # type: ignore[misc]
    """A client's session: its activation as judged before, its subscriptions and items
    bounded, its calls answered by the description's handlers."""

    owner: OpcUaServer
    admission: _Admission | None = None
    created_s: float = 0.0

    def activate_session(self, params: Any, peer_certificate: Any) -> Any:
        admission, self.admission = self.admission, None
        if admission is None:
            raise _service_error("BadUserAccessDenied")
        if admission.refusal is not None:
            self.owner.said("session refused", admission.refusal)
            raise _service_error(admission.refusal)
        result = super().activate_session(params, peer_certificate)
        role = UserRole.Anonymous if admission.user is None else UserRole.User
        self.user = User(role=role, name=admission.user)
        return result

    def _mine(self) -> list[Any]:
        return [
            sub
            for sub in self.subscription_service.subscriptions.values()
            if sub.session_id == self.session_id
        ]

    async def create_subscription(
        self, params: Any, callback: Any, request_callback: Any = None
    ) -> Any:
        limits = self.owner.limits
        if len(self._mine()) >= limits.max_subscriptions_per_session:
            raise _service_error("BadTooManySubscriptions")
        interval = params.RequestedPublishingInterval
        if not (isinstance(interval, float | int) and math.isfinite(interval)):
            interval = limits.min_publishing_interval_ms
        params.RequestedPublishingInterval = max(float(interval), limits.min_publishing_interval_ms)
        return await super().create_subscription(params, callback, request_callback)

    async def create_monitored_items(self, params: Any) -> list[Any]:
        self._bounded(params.ItemsToCreate)
        # asyncua counts no monitored items: its own table is read here, at the edge.
        have = sum(len(sub.monitored_item_srv._monitored_items) for sub in self._mine())
        room = max(0, self.owner.limits.max_monitored_items_per_session - have)
        beyond = params.ItemsToCreate[room:]
        params.ItemsToCreate = params.ItemsToCreate[:room]
        results = list(await super().create_monitored_items(params)) if params.ItemsToCreate else []
        for _ in beyond:
            result = ua.MonitoredItemCreateResult()
            result.StatusCode = _status("BadTooManyMonitoredItems")
            results.append(result)
        return results

    async def call(self, params: list[Any]) -> list[Any]:
        if len(params) > self.owner.limits.max_calls_per_request:
            raise _service_error("BadTooManyOperations")
        return [await self.owner.call(self, request) for request in params]

    def _bounded(self, nodes: Any) -> None:
        if len(nodes or ()) > self.owner.limits.max_nodes_per_request:
            self.owner.said("request refused", "more nodes than max_nodes_per_request")
            raise _service_error("BadTooManyOperations")

    async def read(self, params: Any) -> Any:
        self._bounded(params.NodesToRead)
        return await super().read(params)

    async def browse(self, params: Any) -> Any:
        self._bounded(params.NodesToBrowse)
        return await super().browse(params)

    async def translate_browsepaths_to_nodeids(self, params: Any) -> Any:
        self._bounded(params)
        return await super().translate_browsepaths_to_nodeids(params)

    async def history_read(self, params: Any) -> Any:
        self._bounded(params.NodesToRead)
        return await super().history_read(params)


class _InternalServer(InternalServer):  # type: ignore[misc]
    def __init__(self, owner: OpcUaServer) -> None:
        super().__init__(user_manager=_AdmittedElsewhere())
        self.owner = owner
        self.allow_remote_admin = False

    def register_server(self, server: Any, conf: Any = None) -> None:
        raise _service_error("BadServiceUnsupported")

    def register_server2(self, params: Any) -> None:
        raise _service_error("BadServiceUnsupported")

    def create_session(self, name: Any, user: Any = None, external: bool = False) -> Any:
        if not external:
            return super().create_session(name, user or User(role=UserRole.Admin), external)
        now = time.monotonic()
        for session in list(self._external_sessions.values()):
            stale = (
                now - getattr(session, "created_s", now) > self.owner.limits.activation_timeout_s
            )
            if session.state is SessionState.Created and stale:
                self.unregister_external_session(session)
                session.state = SessionState.Closed
        if len(self._external_sessions) >= self.owner.limits.max_sessions:
            self.owner.said("session refused", "BadTooManySessions")
            raise _service_error("BadTooManySessions")
        session = _Session(
            self, self.aspace, self.subscription_service, name, User(role=UserRole.Anonymous), True
        )
        session.owner = self.owner
        session.created_s = now
        return session

    def session_count(self) -> int:
        return len(self._external_sessions)


class _Processor(UaProcessor):  # type: ignore[misc]
    session: Any

    def __init__(self, owner: OpcUaServer, *args: Any) -> None:
        super().__init__(*args)
        self.owner = owner

    async def process(self, header: Any, body: Any) -> Any:
        await self.owner.pacer.take(max(MIN_REQUEST_COST, int(header.body_size)))
        return await super().process(header, body)

    async def _process_message(
        self, typeid: Any, requesthdr: Any, seqhdr: Any, body: Buffer
    ) -> Any:
        if typeid == _CREATE and self._connection.security_policy.URI not in self.owner.policy_uris:
            # A None channel is there for discovery (GetEndpoints) whatever the endpoints;
            # asyncua would open a session on it even where no None endpoint is offered.
            self.owner.said("session refused", "on a channel of a security policy not offered")
            raise _service_error("BadSecurityPolicyRejected")
        if typeid == _CREATE and self.session is not None and not self.session.is_activated():
            # One pending session per connection: asyncua kept every earlier one.
            await self.session.close_session()
            self.session = None
        if typeid == _ACTIVATE:
            await self._admit(requesthdr, body.copy())
        return await super()._process_message(typeid, requesthdr, seqhdr, body)

    async def _admit(self, requesthdr: Any, body: Buffer) -> None:
        session = self.session or self.iserver.lookup_external_session(
            requesthdr.AuthenticationToken
        )
        if not isinstance(session, _Session):
            return  # asyncua refuses it (no such session)
        session.admission = await self.owner.admission(self, session, body)


_CREATE = ua.NodeId(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary)
_ACTIVATE = ua.NodeId(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary)


class _Protocol(OPCUAProtocol):  # type: ignore[misc]
    address_key: str = ""
    processor: Any

    def __init__(self, owner: OpcUaServer, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.owner = owner

    def connection_made(self, transport: Any) -> None:
        peer = transport.get_extra_info("peername")
        self.address_key = client_key(peer[0] if peer else None)
        same = sum(1 for c in self.clients if getattr(c, "address_key", None) == self.address_key)
        if same >= self.owner.limits.max_connections_per_address:
            self.owner.said("connection refused", "too many from one address")
            transport.close()
            return
        super().connection_made(transport)
        if self.processor is not None:
            self.processor = _Processor(self.owner, self.iserver, self.transport, self.limits)
            self.processor.set_policies(self.policies)

    def data_received(self, data: bytes) -> None:
        if self.transport is None:
            return
        if len(self._buffer) + len(data) > CHUNK_BYTES + _READ_BYTES:
            self._refuse("more bytes than a chunk buffered")
            return
        super().data_received(data)
        if len(self._buffer) >= 8 and int.from_bytes(self._buffer[4:8], "little") > CHUNK_BYTES:
            self._refuse("a message header announcing more than a chunk")

    def _refuse(self, why: str) -> None:
        self.owner.said("connection closed", why)
        self._buffer = b""
        if self.transport is not None:
            self.transport.close()


class _BinaryServer(BinaryServer):  # type: ignore[misc]
    def __init__(self, owner: OpcUaServer, *args: Any) -> None:
        super().__init__(*args)
        self.owner = owner

    def _make_protocol(self) -> _Protocol:
        return _Protocol(
            self.owner,
            iserver=self.iserver,
            policies=self._policies,
            clients=self.clients,
            closing_tasks=self.closing_tasks,
            limits=self.limits,
        )


class _Server(Server):  # type: ignore[misc]
    def __init__(self, owner: OpcUaServer) -> None:
        super().__init__(iserver=_InternalServer(owner))
        self.owner = owner

    async def start(self) -> None:
        # asyncua's own start, with the binary server above in place of its own.
        await self._setup_server_nodes()
        await self.iserver.start()
        try:
            host, port = self._get_bind_socket_info()
            self.bserver = _BinaryServer(self.owner, self.iserver, host, port, self.limits)
            self.bserver.set_policies(self._policies)
            await self.bserver.start()
        except BaseException:
            await self.iserver.stop()
            raise


class Pacer:
    """A token bucket of `rate` a second holding at most `burst`, by reservation
    (GCRA): each taker is given its time in the order it came, and waits until then
    without holding anyone else up."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate = rate
        self.burst = burst
        self._theoretical_s = 0.0
        self.waited_s = 0.0

    def reserve(self, cost: float, now_s: float) -> float:
        """Take `cost` now: the seconds to wait before going on."""
        start = max(self._theoretical_s, now_s)
        self._theoretical_s = start + cost / self.rate
        return max(0.0, self._theoretical_s - self.burst / self.rate - now_s)

    async def take(self, cost: float) -> None:
        wait_s = self.reserve(cost, time.monotonic())
        self.waited_s += wait_s
        # Always a turn of the loop: a connection's queued requests never run back to back
        # ahead of the CAN frames and the feed cycle.
        await asyncio.sleep(wait_s)


@contextlib.contextmanager
def _translated(what: str) -> Iterator[None]:
    """asyncua's and the socket's exceptions, as ours (`drivers.opcua`)."""
    try:
        yield
    except (ua.UaError, ServiceError, ValueError, TypeError, KeyError) as exc:
        raise OpcUaServerError(f"{what}: {type(exc).__name__}: {exc}") from exc
    except OSError as exc:
        raise OpcUaServerError(f"{what}: {exc}") from exc


def _read_file(path: Path, what: str) -> bytes:
    try:
        with path.open("rb") as file:
            data = file.read(MAX_CERT_FILE_BYTES + 1)
    except OSError as exc:
        raise OpcUaSecurityError(f"{what} {path}: {exc.strerror or exc}") from exc
    if len(data) > MAX_CERT_FILE_BYTES:
        raise OpcUaSecurityError(f"{what} {path}: larger than {MAX_CERT_FILE_BYTES} bytes")
    return data


def _certificates(data: bytes, path: Path, what: str) -> list[x509.Certificate]:
    try:
        if b"-----BEGIN" in data:
            return x509.load_pem_x509_certificates(data)
        return [x509.load_der_x509_certificate(data)]
    except ValueError as exc:
        raise OpcUaSecurityError(f"{what} {path}: not a certificate (PEM or DER)") from exc


def load_identity(cert_file: Path, key_file: Path) -> tuple[x509.Certificate, rsa.RSAPrivateKey]:
    """The server's certificate and its RSA key (Basic256Sha256 takes RSA, 2048 to 4096
    bits); `OpcUaSecurityError` naming the file otherwise."""
    certificate = _certificates(_read_file(cert_file, "cert_file"), cert_file, "cert_file")[0]
    data = _read_file(key_file, "key_file")
    try:
        if b"-----BEGIN" in data:
            key = serialization.load_pem_private_key(data, password=None)
        else:
            key = serialization.load_der_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise OpcUaSecurityError(
            f"key_file {key_file}: not an unencrypted private key (PEM or DER)"
        ) from exc
    if not isinstance(key, rsa.RSAPrivateKey) or not 2048 <= key.key_size <= 4096:
        raise OpcUaSecurityError(
            f"key_file {key_file}: Basic256Sha256 needs an RSA key of 2048 to 4096 bits"
        )
    if key.public_key().public_numbers() != certificate.public_key().public_numbers():  # type: ignore[union-attr]
        raise OpcUaSecurityError(f"key_file {key_file} is not the key of cert_file {cert_file}")
    return certificate, key


def load_trusted(paths: Iterable[Path]) -> frozenset[bytes]:
    """The trusted client certificates (DER) of files and directories (their *.pem,
    *.der, *.crt files); each certificate is trusted itself, not as an issuer."""
    found: set[bytes] = set()
    for path in paths:
        files = (
            sorted(p for p in path.iterdir() if p.suffix.lower() in (".pem", ".der", ".crt"))
            if path.is_dir()
            else [path]
        )
        for file in files:
            for certificate in _certificates(
                _read_file(file, "trusted_certs"), file, "trusted_certs"
            ):
                found.add(certificate.public_bytes(serialization.Encoding.DER))
            if len(found) > MAX_TRUSTED_CERTS:
                raise OpcUaSecurityError(f"trusted_certs: more than {MAX_TRUSTED_CERTS}")
    if not found and paths:
        raise OpcUaSecurityError("trusted_certs: no certificate in " + ", ".join(map(str, paths)))
    return frozenset(found)


def application_uri(certificate: x509.Certificate | None, default: str) -> str:
    """The URI of the certificate's subjectAltName (clients compare it with the
    server's ApplicationUri), else `default`."""
    if certificate is None:
        return default
    try:
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName)
    except x509.ExtensionNotFound:
        return default
    uris = names.value.get_values_for_type(x509.UniformResourceIdentifier)
    return uris[0] if uris else default


class _Quieter(logging.Filter):
    """asyncua's repeated warnings and errors (a refused request each): the first said,
    the next ones counted and said with their count once a minute."""

    def __init__(self) -> None:
        super().__init__()
        self._repeats = Repeats()

    def filter(self, record: logging.LogRecord) -> bool:
        unsaid = self._repeats.occurred((record.name, record.msg), time.monotonic())
        if unsaid is None:
            return False
        if unsaid:
            record.msg = f"{record.msg} (and {unsaid} more like it in the last minute)"
        return True


_QUIETER = _Quieter()


def _quiet_asyncua() -> None:
    logging.getLogger("asyncua").setLevel(logging.WARNING)
    for name in list(logging.Logger.manager.loggerDict):
        if name == "asyncua" or name.startswith("asyncua."):
            logger = logging.getLogger(name)
            if _QUIETER not in logger.filters:
                logger.addFilter(_QUIETER)


class OpcUaServer(AsyncLifecycle):
    """The server of a `Description` (module docstring)."""

    def __init__(
        self,
        endpoint: Endpoint,
        security: Security,
        description: Description,
        limits: Limits | None = None,
        *,
        logins: Logins | None = None,
    ) -> None:
        check(description)
        self.endpoint = endpoint
        self.security = security
        self.description = description
        self.limits = limits or Limits()
        self.logins = logins or Logins(security.users)
        self.policy_uris: frozenset[str] = frozenset()
        self._trusted: frozenset[bytes] = frozenset()
        self._identity: tuple[x509.Certificate, rsa.RSAPrivateKey] | None = None
        if security.cert_file is not None and security.key_file is not None:
            self._identity = load_identity(security.cert_file, security.key_file)
            self._trusted = load_trusted(security.trusted_certs)
        self._server: _Server | None = None
        self._variables: dict[tuple[str, ...], tuple[ua.NodeId, Variable]] = {}
        self._methods: dict[ua.NodeId, tuple[ua.NodeId, Method]] = {}
        self._last: dict[tuple[str, ...], tuple[Any, Quality]] = {}
        self._said = Repeats()
        self.port = endpoint.port
        self.refusals = 0
        rate = self.limits.max_request_bytes_per_s
        self.pacer = Pacer(rate, max(rate, self.limits.max_message_bytes))

    @property
    def url(self) -> str:
        return self.endpoint.url(self.port)

    # -- the address space ---------------------------------------------------------------

    async def _on_enter(self) -> None:
        _quiet_asyncua()
        server = _Server(self)
        with _translated("loading the standard address space"):
            await server.init()
        try:
            with _translated("building the address space"):
                await self._configure(server)
                await self._build(server)
        except BaseException:
            await server.iserver.stop()
            raise
        try:
            await server.start()
        except OSError as exc:
            raise OpcUaBindError(
                f"cannot listen on {self.endpoint.host}:{self.endpoint.port}: {exc.strerror or exc}"
            ) from exc
        assert server.bserver is not None
        self.port = int(server.bserver.port)
        self._server = server

    async def _on_exit(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            with contextlib.suppress(Exception), _translated("stopping"):
                await server.stop()

    async def _configure(self, server: _Server) -> None:
        limits, security = self.limits, self.security
        server.set_endpoint(self.endpoint.url())
        server.set_server_name(self.endpoint.name)
        certificate = None if self._identity is None else self._identity[0]
        await server.set_application_uri(
            application_uri(certificate, self.endpoint.application_uri)
        )
        policies = []
        if security.anonymous:
            policies.append(ua.SecurityPolicyType.NoSecurity)
        if self._identity is not None:
            server.iserver.certificate, server.iserver.private_key = self._identity
            policies.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
        server.set_security_policy(policies, permission_ruleset=_ReadOnly())
        uris = {SecurityPolicyNone.URI} if security.anonymous else set()
        if self._identity is not None:
            uris.add(SecurityPolicyBasic256Sha256.URI)
        self.policy_uris = frozenset(uris)
        tokens: list[type] = [ua.AnonymousIdentityToken] if security.anonymous else []
        if security.users:
            tokens.append(ua.UserNameIdentityToken)
        server.set_identity_tokens(tokens)
        server.limits = TransportLimits(
            max_recv_buffer=CHUNK_BYTES,
            max_send_buffer=CHUNK_BYTES,
            max_chunk_count=math.ceil(limits.max_message_bytes / CHUNK_BYTES),
            max_message_size=limits.max_message_bytes,
        )
        iserver = server.iserver
        iserver.max_connections = limits.max_connections
        iserver.max_subscriptions = limits.max_subscriptions
        iserver.max_pending_activation_seconds = limits.activation_timeout_s
        iserver.max_pending_messages_per_connection = limits.max_queued_messages
        iserver.max_session_timeout_ms = limits.max_session_timeout_s * 1000
        iserver.min_session_timeout_ms = min(5000.0, limits.max_session_timeout_s * 1000)
        iserver.max_monitored_item_queue_size = limits.monitored_item_queue
        iserver.max_unacked_messages_per_subscription = limits.monitored_item_queue
        # What a client reads of the limits (asyncua writes 10000 for each).
        operation_limits = {
            "MaxNodesPerRead": limits.max_nodes_per_request,
            "MaxNodesPerBrowse": limits.max_nodes_per_request,
            "MaxNodesPerTranslateBrowsePathsToNodeIds": limits.max_nodes_per_request,
            "MaxMonitoredItemsPerCall": limits.max_nodes_per_request,
            "MaxNodesPerHistoryReadData": limits.max_nodes_per_request,
            "MaxNodesPerHistoryReadEvents": limits.max_nodes_per_request,
            "MaxNodesPerMethodCall": limits.max_calls_per_request,
            "MaxNodesPerWrite": 0,
        }
        for name, value in operation_limits.items():
            node_id = getattr(ua.ObjectIds, f"Server_ServerCapabilities_OperationLimits_{name}")
            await server.get_node(ua.NodeId(node_id)).write_value(
                ua.Variant(value, ua.VariantType.UInt32)
            )

    async def _build(self, server: _Server) -> None:
        namespace = await server.register_namespace(self.description.namespace)
        nodes: dict[tuple[str, ...], Node] = {}
        root = server.nodes.objects
        for path in self.description.object_paths():
            parent = root if len(path) == 1 else nodes[path[:-1]]
            node = await parent.add_object(
                ua.NodeId("/".join(path), namespace), ua.QualifiedName(path[-1], namespace)
            )
            text = self.description.objects.get(path)
            if text:
                await node.write_attribute(
                    ua.AttributeIds.Description, ua.DataValue(ua.LocalizedText(text))
                )
            nodes[path] = node
        for variable in self.description.variables:
            node_id = await self._add_variable(
                server, nodes[variable.path[:-1]], variable, namespace
            )
            self._variables[variable.path] = (node_id, variable)
        for method in self.description.methods:
            parent = nodes[method.path[:-1]]
            node = await parent.add_method(
                ua.NodeId("/".join(method.path), namespace),
                ua.QualifiedName(method.path[-1], namespace),
                _refuse_unrouted,
                [_argument(a) for a in method.inputs],
                [_argument(a) for a in method.outputs],
            )
            await node.write_attribute(
                ua.AttributeIds.Description, ua.DataValue(ua.LocalizedText(method.description))
            )
            self._methods[node.nodeid] = (parent.nodeid, method)

    # Longer than a screen: one AddNodes item spelled out (asyncua's helper makes every
    # variable a BaseDataVariableType with its browse name as its description), then its
    # EngineeringUnits and EURange properties.
    async def _add_variable(
        self, server: _Server, parent: Node, variable: Variable, namespace: int
    ) -> ua.NodeId:
        item = ua.AddNodesItem()
        item.RequestedNewNodeId = ua.NodeId("/".join(variable.path), namespace)
        item.BrowseName = ua.QualifiedName(variable.path[-1], namespace)
        item.NodeClass = ua.NodeClass.Variable
        item.ParentNodeId = parent.nodeid
        item.ReferenceTypeId = ua.NodeId(ua.ObjectIds.HasComponent)
        if variable.range is not None:
            item.TypeDefinition = ua.NodeId(ua.ObjectIds.AnalogItemType)
        elif variable.units is not None:
            item.TypeDefinition = ua.NodeId(ua.ObjectIds.BaseAnalogType)
        else:
            item.TypeDefinition = ua.NodeId(ua.ObjectIds.BaseDataVariableType)
        attrs = ua.VariableAttributes()
        attrs.DisplayName = ua.LocalizedText(variable.title)
        attrs.Description = ua.LocalizedText(variable.description)
        attrs.DataType = ua.NodeId(_DATATYPE_ID[variable.datatype])
        attrs.Value = _variant(variable.datatype, None)
        attrs.ValueRank = ua.ValueRank.Scalar
        attrs.ArrayDimensions = None
        attrs.WriteMask = attrs.UserWriteMask = 0
        attrs.AccessLevel = attrs.UserAccessLevel = ua.AccessLevel.CurrentRead.mask
        attrs.Historizing = False
        item.NodeAttributes = attrs
        (result,) = await server.iserver.isession.add_nodes([item])
        result.StatusCode.check()
        node = server.get_node(result.AddedNodeId)
        prefix = "/".join(variable.path)
        if variable.units is not None:
            units = variable.units
            information = ua.EUInformation(
                NamespaceUri=UNECE_NAMESPACE,
                UnitId=units.unit_id,
                DisplayName=ua.LocalizedText(units.display),
                Description=ua.LocalizedText(units.description),
            )
            await node.add_property(
                ua.NodeId(f"{prefix}/EngineeringUnits", namespace),
                ua.QualifiedName("EngineeringUnits", 0),
                information,
                ua.VariantType.ExtensionObject,
                ua.NodeId(ua.ObjectIds.EUInformation),
            )
        if variable.range is not None:
            low, high = variable.range
            await node.add_property(
                ua.NodeId(f"{prefix}/EURange", namespace),
                ua.QualifiedName("EURange", 0),
                ua.Range(Low=float(low), High=float(high)),
                ua.VariantType.ExtensionObject,
                ua.NodeId(ua.ObjectIds.Range),
            )
        await server.iserver.write_attribute_value(
            result.AddedNodeId,
            ua.DataValue(
                _variant(variable.datatype, None),
                StatusCode=_status(STATUS_OF[Quality.WAITING]),
            ),
        )
        return result.AddedNodeId

    # -- values --------------------------------------------------------------------------

    async def update(self, updates: Iterable[Update]) -> int:
        """Write the values that changed, each with its quality's StatusCode; the
        number written. Paths the description lacks are an `OpcUaServerError`."""
        server = self._server
        if server is None:
            return 0
        now = dt.datetime.now(dt.UTC)
        written = 0
        with _translated("updating values"):
            for update in updates:
                node_id, variable = self._variables[update.path]
                value, fitted = fit(variable.datatype, update.value)
                quality = update.quality if fitted else Quality.CONFIGURATION
                if (
                    value is None
                    and quality is Quality.GOOD
                    and variable.datatype is not DataType.STRING
                ):
                    quality = Quality.WAITING  # a number, a flag with no value is none yet
                if self._last.get(update.path) == (value, quality):
                    continue
                self._last[update.path] = (value, quality)
                status = await server.iserver.aspace.write_attribute_value(
                    node_id,
                    ua.AttributeIds.Value,
                    ua.DataValue(
                        _variant(variable.datatype, value),
                        StatusCode=_status(STATUS_OF[quality]),
                        SourceTimestamp=now,
                        ServerTimestamp=now,
                    ),
                )
                status.check()
                written += 1
        return written

    def stats(self) -> dict[str, int]:
        """Connections, sessions and subscriptions now, and refusals since the start."""
        server = self._server
        if server is None or server.bserver is None:
            return {"connections": 0, "sessions": 0, "subscriptions": 0, "refusals": self.refusals}
        iserver = server.iserver
        return {
            "connections": len(server.bserver.clients),
            "sessions": iserver.session_count(),
            "subscriptions": len(iserver.subscription_service.subscriptions),
            "refusals": self.refusals,
        }

    # -- sessions and calls --------------------------------------------------------------

    def said(self, what: str, why: str) -> None:
        """A refusal: counted, and logged once a minute per kind with a count."""
        self.refusals += 1
        unsaid = self._said.occurred((what, why), time.monotonic())
        if unsaid is not None:
            more = f" ({unsaid} more in the last minute)" if unsaid else ""
            log.warning("opcua: %s: %s%s", what, why, more)

    async def admission(self, processor: _Processor, session: _Session, body: Buffer) -> _Admission:
        """Who the activation in `body` makes the session's user, or why it is refused,
        from the channel it came on (`access.admit`) and, for a user, the password."""
        try:
            params = struct_from_binary(ua.ActivateSessionParameters, body)
        except Exception:  # asyncua refuses it again when it decodes it
            return _Admission(None, "BadDecodingError")
        token = params.UserIdentityToken
        if isinstance(token, ua.ExtensionObject) and token.TypeId == ua.NodeId(ua.ObjectIds.Null):
            token = ua.AnonymousIdentityToken()
        kind = (
            Token.ANONYMOUS
            if isinstance(token, ua.AnonymousIdentityToken)
            else Token.USERNAME
            if isinstance(token, ua.UserNameIdentityToken)
            else Token.OTHER
        )
        policy = processor._connection.security_policy
        encrypted = (policy.URI, policy.Mode) == _ENCRYPTED
        trusted = encrypted and policy.peer_certificate in self._trusted
        refusal = admit(self.security, kind, encrypted=encrypted, trusted=trusted)
        if refusal is not None or kind is Token.ANONYMOUS:
            return _Admission(None, refusal)
        try:
            name, password = processor.iserver.decrypt_user_token(session, token)
        except Exception:
            return _Admission(None, "BadIdentityTokenInvalid")
        address = client_key(str(session.name[0]) if isinstance(session.name, tuple) else None)
        if not isinstance(name, str) or not isinstance(password, str):
            return _Admission(None, "BadIdentityTokenInvalid")
        if not await self.logins.verify(address, name, password):
            return _Admission(None, "BadUserAccessDenied")
        return _Admission(name, None)

    # Longer than a screen: a call's checks in the order they refuse (the method, the
    # object, the user, the arguments), the handler, and its answer as OPC UA spells it.
    async def call(self, session: _Session, request: Any) -> Any:
        result = ua.CallMethodResult()
        found = self._methods.get(request.MethodId)
        if found is None or request.ObjectId != found[0]:
            result.StatusCode = _status("BadMethodInvalid")
            return result
        method = found[1]
        user = session.user.name if session.user.role is UserRole.User else None
        where = "/".join(method.path)
        if user is None and not method.anonymous:
            self.said(f"{where} refused", "it needs a user's session")
            result.StatusCode = _status("BadUserAccessDenied")
            return result
        values = [getattr(v, "Value", None) for v in request.InputArguments or []]
        arguments = read_arguments(method, values)
        if not isinstance(arguments, dict):
            result.StatusCode = _status(arguments.status)
            if arguments.index is not None:
                result.InputArgumentResults = [
                    _status(arguments.status if i == arguments.index else "Good")
                    for i in range(len(values))
                ]
            return result
        address = str(session.name[0]) if isinstance(session.name, tuple) else "?"
        try:
            answer = await method.handler(Call(user, address, arguments))
        except Exception:
            # A bug in a handler is one call's error, never the server's.
            log.exception("opcua: %s raised", where)
            result.StatusCode = _status("BadInternalError")
            return result
        if isinstance(answer, Refusal):
            self.said(f"{where} refused", answer.message)
            result.StatusCode = _status(answer.kind.value)
            return result
        assert isinstance(answer, Answer)
        result.OutputArguments = [
            _variant(argument.datatype, fit(argument.datatype, value)[0])
            for argument, value in zip(method.outputs, answer.outputs, strict=True)
        ]
        result.InputArgumentResults = [_status("Good") for _ in values]
        return result


def _argument(argument: Argument) -> ua.Argument:
    described = ua.Argument()
    described.Name = argument.name
    described.DataType = ua.NodeId(_DATATYPE_ID[argument.datatype])
    described.ValueRank = ua.ValueRank.Scalar
    described.Description = ua.LocalizedText(argument.description)
    return described


async def _refuse_unrouted(parent: ua.NodeId, *args: Any) -> ua.StatusCode:
    # Calls reach the description's handlers through the session (`_Session.call`),
    # which knows the caller; a call that comes any other way is refused.
    return _status("BadUserAccessDenied")


__all__ = [
    "CHUNK_BYTES",
    "Endpoint",
    "Limits",
    "OpcUaServer",
    "application_uri",
    "load_identity",
    "load_trusted",
]
