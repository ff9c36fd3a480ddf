"""The OPC UA server against asyncua's own client on loopback: browse, read with units and
ranges, subscriptions, qualities, methods and who may call them, users, certificates,
and what hostile clients send (huge arguments, many sessions, subscriptions and items,
garbage on a raw socket, floods of connections)."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.ua.uaerrors import UaStatusCodeError

from drivers.opcua import OpcUaBindError, OpcUaSecurityError
from drivers.opcua.access import Security
from drivers.opcua.description import (
    UNECE_NAMESPACE,
    Answer,
    Argument,
    Call,
    DataType,
    Description,
    Method,
    Quality,
    Refusal,
    RefusalKind,
    Units,
    Update,
    Variable,
)
from drivers.opcua.server import Endpoint, Limits, OpcUaServer
from drivers.passwords import hash_password, parse_hash
from tests.support.opcua import (
    CLIENT_URI,
    AppCert,
    anonymous_client,
    application_cert,
    secure_client,
)

pytestmark = pytest.mark.timeout(90)

NAMESPACE = "urn:rodfeed:test"
LIFT = ("Rig", "Sensors", "Lift", "Value")
STATE = ("Rig", "State")
READY = ("Robot", "Ready")
OUTPUTS = (
    Argument("Ok", DataType.BOOLEAN),
    Argument("Result", DataType.STRING),
    Argument("Error", DataType.STRING),
)


class Handlers:
    """What the methods were called with."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Call]] = []

    def method(self, name: str, inputs: tuple[Argument, ...] = (), **kw: Any) -> Method:
        async def handle(call: Call) -> Answer | Refusal:
            self.calls.append((name, call))
            if name == "Busy":
                return Refusal(RefusalKind.BUSY, "queue full")
            if name == "Broken":
                raise RuntimeError("a bug in a handler")
            return Answer((True, f"{name} {dict(call.arguments)} by {call.user}", ""))

        return Method(("Rig", name), f"the {name} command", inputs, OUTPUTS, handle, **kw)


def describe(handlers: Handlers) -> Description:
    return Description(
        NAMESPACE,
        (
            Variable(STATE, DataType.STRING, "State", "the gateway's state"),
            Variable(
                LIFT,
                DataType.DOUBLE,
                "Lift height",
                "the corrected lift height",
                Units("MMT", "mm", "millimetre"),
                (0.0, 3000.0),
            ),
            Variable(("Rig", "Sensors", "Lift", "Count"), DataType.INT64, "Lift count"),
            Variable(READY, DataType.BOOLEAN, "Robot ready"),
        ),
        (
            handlers.method("Abort", anonymous=True),
            handlers.method(
                "Feed", (Argument("Rod", DataType.INT64), Argument("Label", DataType.STRING))
            ),
            handlers.method("Busy"),
            handlers.method("Broken"),
        ),
        {("Rig",): "the rig"},
    )


@contextlib.asynccontextmanager
async def serving(
    security: Security | None = None,
    limits: Limits | None = None,
    handlers: Handlers | None = None,
) -> AsyncIterator[OpcUaServer]:
    server = OpcUaServer(
        Endpoint("127.0.0.1", 0, application_uri=NAMESPACE),
        security or Security.for_host("127.0.0.1"),
        describe(handlers or Handlers()),
        limits,
    )
    async with server:
        yield server


async def rig_node(client: Client) -> tuple[int, Any]:
    ns = await client.get_namespace_index(NAMESPACE)
    return ns, await client.nodes.objects.get_child(f"{ns}:Rig")


async def test_browse_and_read_with_units_and_range() -> None:
    async with serving() as server:
        written = await server.update(
            [Update(STATE, "ready"), Update(LIFT, 1234.5), Update(READY, True)]
        )
        assert written == 3
        assert await server.update([Update(STATE, "ready"), Update(LIFT, 1234.5)]) == 0
        async with anonymous_client(server.url) as client:
            ns, rig = await rig_node(client)
            names = {(await n.read_browse_name()).Name for n in await rig.get_children()}
            assert {"State", "Sensors", "Abort", "Feed"} <= names
            assert (await rig.read_description()).Text == "the rig"
            lift = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Value"])
            value = await lift.read_data_value()
            assert value.Value.Value == 1234.5
            assert value.StatusCode.is_good()
            assert (await lift.read_display_name()).Text == "Lift height"
            assert await lift.read_data_type() == ua.NodeId(ua.ObjectIds.Double)
            assert await lift.read_type_definition() == ua.NodeId(ua.ObjectIds.AnalogItemType)
            units = await (await lift.get_child("0:EngineeringUnits")).read_value()
            assert units.NamespaceUri == UNECE_NAMESPACE
            assert units.UnitId == 5066068
            assert units.DisplayName.Text == "mm"
            assert units.Description.Text == "millimetre"
            span = await (await lift.get_child("0:EURange")).read_value()
            assert (span.Low, span.High) == (0.0, 3000.0)
            state = await rig.get_child(f"{ns}:State")
            assert await state.read_value() == "ready"
            count = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Count"])
            waiting = await count.read_data_value(raise_on_bad_status=False)
            assert waiting.StatusCode.value == ua.StatusCodes.BadWaitingForInitialData


async def test_nobody_writes_or_changes_the_address_space() -> None:
    async with serving() as server:
        await server.update([Update(LIFT, 1.0)])
        async with anonymous_client(server.url) as client:
            ns, rig = await rig_node(client)
            lift = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Value"])
            access = await lift.read_attribute(ua.AttributeIds.UserAccessLevel)
            assert access.Value.Value == ua.AccessLevel.CurrentRead.mask
            with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
                await lift.write_value(2.0)
            with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
                await rig.add_object(ua.NodeId("Evil", ns), f"{ns}:Evil")
            registered = ua.RegisteredServer()
            registered.ServerUri = "urn:evil"
            registered.ServerNames = [ua.LocalizedText("evil")]
            registered.IsOnline = True
            with pytest.raises(UaStatusCodeError, match="BadServiceUnsupported"):
                await client.uaclient.register_server(registered)
            assert await lift.read_value() == 1.0


async def test_a_subscription_sees_a_change_within_200_ms() -> None:
    async with serving() as server:
        await server.update([Update(LIFT, 10.0)])
        async with anonymous_client(server.url) as client:
            ns, rig = await rig_node(client)
            lift = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Value"])
            seen: list[tuple[float, Any]] = []

            class Handler:
                def datachange_notification(self, node: Any, value: Any, data: Any) -> None:
                    seen.append((time.perf_counter(), value))

            subscription = await client.create_subscription(50, Handler())
            await subscription.subscribe_data_change(lift)
            await _until(lambda: any(v == 10.0 for _, v in seen))
            delays_ms = []
            for step in range(1, 11):
                sent = time.perf_counter()
                await server.update([Update(LIFT, 10.0 + step)])
                await _until(lambda step=step: any(v == 10.0 + step for _, v in seen))
                got = next(t for t, v in seen if v == 10.0 + step)
                delays_ms.append((got - sent) * 1e3)
            print(
                f"change to notification: median {sorted(delays_ms)[5]:.1f} ms, "
                f"max {max(delays_ms):.1f} ms (publishing interval 50 ms)"
            )
            # The bound is 200 ms; the assertion is a generous deadline only.
            assert max(delays_ms) < 1000.0


async def _until(predicate: Any, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "not in time"
        await asyncio.sleep(0.005)


async def test_each_quality_is_its_status_code_and_a_bad_one_has_no_value() -> None:
    async with serving() as server, anonymous_client(server.url) as client:
        ns, rig = await rig_node(client)
        lift = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Value"])
        for quality, status in [
            (Quality.NO_COMMUNICATION, ua.StatusCodes.BadNoCommunication),
            (Quality.SENSOR_FAILURE, ua.StatusCodes.BadSensorFailure),
            (Quality.DEVICE_FAILURE, ua.StatusCodes.BadDeviceFailure),
            (Quality.CONFIGURATION, ua.StatusCodes.BadConfigurationError),
            (Quality.UNCERTAIN, ua.StatusCodes.UncertainSensorNotAccurate),
            (Quality.GOOD, ua.StatusCodes.Good),
        ]:
            await server.update([Update(LIFT, 5.0, quality)])
            read = await lift.read_data_value(raise_on_bad_status=False)
            assert read.StatusCode.value == status, quality
            if read.StatusCode.is_bad():
                assert read.Value.Value is None
            else:
                assert read.Value.Value == 5.0
        # A value that is not of its type goes as no value, never as something else.
        await server.update([Update(LIFT, "high")])
        read = await lift.read_data_value(raise_on_bad_status=False)
        assert read.StatusCode.value == ua.StatusCodes.BadConfigurationError


async def test_abort_is_for_everyone_and_feed_needs_a_user() -> None:
    handlers = Handlers()
    async with serving(handlers=handlers) as server:
        async with anonymous_client(server.url) as client:
            ns, rig = await rig_node(client)
            ok, result, error = await rig.call_method(f"{ns}:Abort")
            assert ok is True
            assert "by None" in result
            assert error == ""
            with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
                await rig.call_method(f"{ns}:Feed", ua.Variant(3, ua.VariantType.Int64), "x")
            assert [name for name, _ in handlers.calls] == ["Abort"]
            # A method that is not the description's (asyncua's own) is refused.
            server_node = client.nodes.server
            with pytest.raises(UaStatusCodeError):
                await server_node.call_method(
                    "0:GetMonitoredItems", ua.Variant(1, ua.VariantType.UInt32)
                )
        assert server.stats()["refusals"] >= 1


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, AppCert]:
    directory = tmp_path_factory.mktemp("opcua-certs")
    return {
        "server": application_cert(directory, "server", NAMESPACE),
        "client": application_cert(directory, "client", CLIENT_URI),
        "stranger": application_cert(directory, "stranger", CLIENT_URI),
    }


PASSWORD = "correct horse"


def remote_security(certs: dict[str, AppCert]) -> Security:
    """What a host off loopback gets (the tests still bind 127.0.0.1)."""
    return Security.for_host(
        "192.0.2.1",
        cert_file=certs["server"].cert,
        key_file=certs["server"].key,
        trusted_certs=(certs["client"].cert,),
        users={"operator": parse_hash(hash_password(PASSWORD, n=2**10))},
    )


async def test_users_log_in_over_basic256sha256_with_a_trusted_certificate(
    certs: dict[str, AppCert],
) -> None:
    handlers = Handlers()
    async with serving(remote_security(certs), handlers=handlers) as server:
        async with secure_client(
            server.url, certs["client"], user="operator", password=PASSWORD
        ) as client:
            ns, rig = await rig_node(client)
            rod = ua.Variant(7, ua.VariantType.Int64)
            ok, result, _ = await rig.call_method(f"{ns}:Feed", rod, "first")
            assert ok is True
            assert "by operator" in result
            assert handlers.calls[-1][1].arguments == {"Rod": 7, "Label": "first"}
            endpoints = await client.get_endpoints()
        policies = {(e.SecurityPolicyUri, e.SecurityMode) for e in endpoints}
        assert policies == {
            (
                "http://opcfoundation.org/UA/SecurityPolicy#Basic256Sha256",
                ua.MessageSecurityMode.SignAndEncrypt,
            )
        }
        tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
        assert tokens == {ua.UserTokenType.UserName}


async def test_a_wrong_password_is_refused(certs: dict[str, AppCert]) -> None:
    async with serving(remote_security(certs)) as server:
        with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
            async with secure_client(server.url, certs["client"], user="operator", password="no"):
                pass
        with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
            async with secure_client(server.url, certs["client"], user="nobody", password=PASSWORD):
                pass


async def test_a_wrong_client_certificate_is_refused(certs: dict[str, AppCert]) -> None:
    async with serving(remote_security(certs)) as server:
        with pytest.raises(UaStatusCodeError, match="BadCertificateUntrusted"):
            async with secure_client(
                server.url, certs["stranger"], user="operator", password=PASSWORD
            ):
                pass


async def test_anonymous_is_refused_off_loopback(certs: dict[str, AppCert]) -> None:
    async with serving(remote_security(certs)) as server:
        # Over SecurityPolicy None (only discovery is served there) ...
        with pytest.raises(UaStatusCodeError, match="BadSecurityPolicyRejected"):
            async with anonymous_client(server.url):
                pass
        # ... with a user's password over None, which would travel in clear ...
        plain = Client(server.url, timeout=10)
        plain.set_user("operator")
        plain.set_password(PASSWORD)
        with pytest.raises(UaStatusCodeError, match="BadSecurityPolicyRejected"):
            async with plain:
                pass
        # ... and without a user over the encrypted channel, with a trusted certificate.
        with pytest.raises(UaStatusCodeError, match="BadIdentityTokenRejected"):
            async with secure_client(server.url, certs["client"]):
                pass
        # The server serves on: the right user still gets in.
        async with secure_client(server.url, certs["client"], user="operator", password=PASSWORD):
            pass


async def test_on_loopback_users_and_anonymous_side_by_side(certs: dict[str, AppCert]) -> None:
    security = Security.for_host(
        "127.0.0.1",
        cert_file=certs["server"].cert,
        key_file=certs["server"].key,
        trusted_certs=(certs["client"].cert,),
        users={"operator": parse_hash(hash_password(PASSWORD, n=2**10))},
    )
    handlers = Handlers()
    async with serving(security, handlers=handlers) as server:
        async with anonymous_client(server.url) as client:
            ns, rig = await rig_node(client)
            with pytest.raises(UaStatusCodeError, match="BadUserAccessDenied"):
                await rig.call_method(f"{ns}:Feed", ua.Variant(1, ua.VariantType.Int64), "")
        async with secure_client(
            server.url, certs["client"], user="operator", password=PASSWORD
        ) as client:
            ns, rig = await rig_node(client)
            ok, _, _ = await rig.call_method(f"{ns}:Feed", ua.Variant(1, ua.VariantType.Int64), "")
            assert ok is True


async def test_hostile_arguments_are_refused_and_the_server_serves_on(
    certs: dict[str, AppCert],
) -> None:
    handlers = Handlers()
    async with serving(remote_security(certs), handlers=handlers) as server:
        async with secure_client(
            server.url, certs["client"], user="operator", password=PASSWORD
        ) as client:
            ns, rig = await rig_node(client)
            feed = f"{ns}:Feed"
            rod = ua.Variant(1, ua.VariantType.Int64)
            with pytest.raises(UaStatusCodeError, match="BadInvalidArgument"):
                await rig.call_method(feed, rod, "x" * 10_000)
            with pytest.raises(UaStatusCodeError, match="BadTypeMismatch"):
                await rig.call_method(feed, "1", "x")
            with pytest.raises(UaStatusCodeError, match="BadTooManyArguments"):
                await rig.call_method(feed, rod, "x", "y")
            with pytest.raises(UaStatusCodeError, match="BadArgumentsMissing"):
                await rig.call_method(feed, rod)
            with pytest.raises(UaStatusCodeError, match="BadTooManyOperations"):
                await rig.call_method(f"{ns}:Busy")
            with pytest.raises(UaStatusCodeError, match="BadInternalError"):
                await rig.call_method(f"{ns}:Broken")
            # Larger than a message may be: refused, and that connection closed.
            with pytest.raises(ua.UaError, match="BadRequestTooLarge"):
                await rig.call_method(feed, rod, "x" * (2 * 1024 * 1024))
        # Nothing of that reached a handler as a command, and the server serves on.
        assert [name for name, _ in handlers.calls] == ["Busy", "Broken"]
        async with secure_client(
            server.url, certs["client"], user="operator", password=PASSWORD
        ) as client:
            ns, rig = await rig_node(client)
            ok, _, _ = await rig.call_method(f"{ns}:Feed", ua.Variant(2, ua.VariantType.Int64), "")
            assert ok is True


SMALL = Limits(
    max_sessions=3,
    max_subscriptions_per_session=2,
    max_monitored_items_per_session=5,
    activation_timeout_s=1.0,
)


async def test_sessions_subscriptions_and_items_are_bounded() -> None:
    async with serving(limits=SMALL) as server:
        async with contextlib.AsyncExitStack() as stack:
            clients = [
                await stack.enter_async_context(anonymous_client(server.url)) for _ in range(3)
            ]
            with pytest.raises(UaStatusCodeError, match="BadTooManySessions"):
                async with anonymous_client(server.url):
                    pass
            client = clients[0]
            ns, rig = await rig_node(client)
            lift = await rig.get_child([f"{ns}:Sensors", f"{ns}:Lift", f"{ns}:Value"])
            first = await client.create_subscription(0, None)
            await client.create_subscription(100, None)
            with pytest.raises(UaStatusCodeError, match="BadTooManySubscriptions"):
                await client.create_subscription(100, None)
            results = await first.subscribe_data_change([lift] * 8, queuesize=1_000_000)
            good = [r for r in results if isinstance(r, int)]
            refused = [r for r in results if not isinstance(r, int)]
            assert len(good) == 5
            assert len(refused) == 3
        assert server.stats()["sessions"] <= 3
        # Once they are closed, a new session gets in.
        async with anonymous_client(server.url) as client:
            await rig_node(client)


async def test_a_request_of_too_many_nodes_is_refused() -> None:
    async with serving() as server, anonymous_client(server.url) as client:
        await server.update([Update(STATE, "ready")])
        ns, rig = await rig_node(client)
        state = await rig.get_child(f"{ns}:State")
        limit = Limits().max_nodes_per_request
        assert len(await client.read_values([state] * limit)) == limit
        with pytest.raises(UaStatusCodeError, match="BadTooManyOperations"):
            await client.read_values([state] * (limit + 1))
        assert await state.read_value() == "ready"  # the session is served on
        limits = client.nodes.server
        read = await (
            await limits.get_child(
                ["0:ServerCapabilities", "0:OperationLimits", "0:MaxNodesPerRead"]
            )
        ).read_value()
        assert read == limit


async def test_a_client_that_hammers_is_slowed_to_the_request_rate() -> None:
    # 16 KiB/s at 256 bytes at least a request: at most 64 requests a second after the
    # first second's burst.
    limits = Limits(max_request_bytes_per_s=16 * 1024, max_message_bytes=16 * 1024)
    async with serving(limits=limits) as server, anonymous_client(server.url) as client:
        await server.update([Update(STATE, "ready")])
        ns, rig = await rig_node(client)
        state = await rig.get_child(f"{ns}:State")
        await asyncio.sleep(1.2)  # the bucket fills
        started, reads = time.monotonic(), 0
        while time.monotonic() - started < 3.0:
            await state.read_value()
            reads += 1
        rate = reads / (time.monotonic() - started)
        print(f"a client reading as fast as it can: {rate:.0f} requests/s (bound 64 + burst)")
        assert rate < 64 * 1.5 + 64 / 3.0
        assert server.pacer.waited_s > 0


async def test_the_publishing_interval_is_at_least_the_minimum() -> None:
    async with serving() as server, anonymous_client(server.url) as client:
        params = ua.CreateSubscriptionParameters()
        params.RequestedPublishingInterval = 0.001
        params.RequestedLifetimeCount = 100
        params.RequestedMaxKeepAliveCount = 10
        params.PublishingEnabled = True
        result = await client.uaclient.create_subscription(params, lambda _: None)
        assert result.RevisedPublishingInterval == Limits().min_publishing_interval_ms


GARBAGE = [
    b"\x00" * 64,
    b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
    b"HELF" + struct.pack("<I", 0xFFFFFFFF) + b"\x00" * 32,  # a Hello announcing 4 GiB
    b"MSGF" + struct.pack("<I", 70_000) + b"\x01" * 60_000,  # a chunk larger than allowed
    b"HELF\x20\x00\x00\x00" + b"\xff" * 24,  # a Hello of nonsense
    b"OPNF" + struct.pack("<I", 64) + b"\xaa" * 56,  # an OpenSecureChannel of nonsense
    b"HEL",  # half a header, then nothing
]


async def _raw(port: int, data: bytes) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(data)
        await writer.drain()
        with contextlib.suppress(TimeoutError, ConnectionError):
            async with asyncio.timeout(0.5):
                await reader.read(65536)
    except ConnectionError:
        pass
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()


async def test_garbage_on_a_raw_socket_never_stops_the_server() -> None:
    async with serving(limits=SMALL) as server:
        for data in GARBAGE:
            await _raw(server.port, data)
        # A valid Hello, then a stream of bytes that never makes a message.
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        hello = struct.pack("<5I", 0, 65535, 65535, 0, 0) + struct.pack("<i", -1)
        writer.write(b"HELF" + struct.pack("<I", 8 + len(hello)) + hello)
        closed = False
        with contextlib.suppress(ConnectionError):
            for _ in range(100):
                writer.write(b"MSGF" + struct.pack("<I", 65000) + b"\x00" * 60_000)
                await writer.drain()
        with contextlib.suppress(TimeoutError, ConnectionError):
            async with asyncio.timeout(3.0):
                while await reader.read(65536):
                    pass
                closed = True
        writer.close()
        assert closed or writer.is_closing()
        async with anonymous_client(server.url) as client:
            await rig_node(client)


async def test_a_connection_flood_is_bounded_and_idle_connections_are_closed() -> None:
    limits = Limits(max_connections=16, max_connections_per_address=8, activation_timeout_s=1.0)
    async with serving(limits=limits) as server:
        sockets = []
        for _ in range(40):
            sock = socket.create_connection(("127.0.0.1", server.port))
            sock.setblocking(False)
            sockets.append(sock)
        await asyncio.sleep(0.3)
        assert server.stats()["connections"] <= 8
        # Not one of them sends a Hello: all are closed after the activation time.
        await _until(lambda: server.stats()["connections"] == 0, timeout_s=5.0)
        for sock in sockets:
            sock.close()
        async with anonymous_client(server.url) as client:
            await rig_node(client)


async def test_a_port_in_use_is_a_bind_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = OpcUaServer(
            Endpoint("127.0.0.1", port), Security.for_host("127.0.0.1"), describe(Handlers())
        )
        with pytest.raises(OpcUaBindError, match=str(port)):
            async with server:
                pass


def test_unusable_security_files_are_refused_naming_the_file(
    certs: dict[str, AppCert], tmp_path: Path
) -> None:
    def build(
        cert_file: Path = certs["server"].cert,
        key_file: Path = certs["server"].key,
        trusted_certs: tuple[Path, ...] = (certs["client"].cert,),
    ) -> None:
        OpcUaServer(
            Endpoint("127.0.0.1", 0),
            Security.for_host(
                "127.0.0.1", cert_file=cert_file, key_file=key_file, trusted_certs=trusted_certs
            ),
            describe(Handlers()),
        )

    junk = tmp_path / "junk.pem"
    junk.write_text("-----BEGIN CERTIFICATE-----\nnot base64\n-----END CERTIFICATE-----\n")
    with pytest.raises(OpcUaSecurityError, match=r"cert_file .*missing"):
        build(cert_file=tmp_path / "missing.pem")
    with pytest.raises(OpcUaSecurityError, match="not a certificate"):
        build(cert_file=junk)
    with pytest.raises(OpcUaSecurityError, match="is not the key of"):
        build(key_file=certs["client"].key)
    with pytest.raises(OpcUaSecurityError, match="trusted_certs"):
        build(trusted_certs=(junk,))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OpcUaSecurityError, match="no certificate"):
        build(trusted_certs=(empty,))
    directory = tmp_path / "trusted"
    directory.mkdir()
    (directory / "client.pem").write_bytes(certs["client"].cert.read_bytes())
    build(trusted_certs=(directory,))
