"""The shipped Mosquitto files of `deploy/mosquitto/` against real Mosquitto processes
(interfaces §10): the listeners of ``rodfeed.conf`` (TLS with passwords, mutual TLS), the
ACL of ``rodfeed.acl`` and the bridge of ``bridge-to-mine.conf``.

The files are used as shipped; only what must differ on a test machine is put in: the
test's certificates and password file for the paths under ``/etc/mosquitto/``, loopback
ports for the listeners and for the mine broker's address, the test's bridge password
(each replacement must find its text, so a change of the shipped files shows here). The
ACL file is the shipped one with its rig block copied for a second rig, ``other-rig``,
as the README says to do on the mine's broker.

The mine network going away is a TCP proxy between the bridge and the mine's broker that
is cut and restored, with both brokers running throughout.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.mqtt import Command, MqttLink
from gateway import __version__
from gateway.telemetry.discovery import discovery_configs
from tests.support import deadline
from tests.support.broker import Broker, Observer, free_port
from tests.support.certs import CertificateAuthority, Leaf
from tests.support.gateway_harness import running_system
from tests.support.mosquitto_site import BASE, RIG, SHIPPED, Site, creds, install

COMMANDS = ("feed", "unload", "abort", "teach", "zero", "refit", "reload")
PAYLOADS: dict[str, dict[str, Any]] = {
    "feed": {"rod": 1},
    "zero": {"sensor": "lift", "value": 150.0},
}
# Who may publish which command (deploy/mosquitto/rodfeed.acl, README "Broker ACLs").
MAY_PUBLISH = {
    "dashboard": set(),
    "operator": {"feed", "unload", "abort"},
    "commissioning": {"teach", "zero", "refit", "reload", "abort"},
}


@pytest.fixture
def sites() -> Iterator[list[Site]]:
    """Brokers the test installs; all killed at teardown."""
    made: list[Site] = []
    yield made
    for site in made:
        site.broker.kill()


@pytest.fixture
def rig_ca(tmp_path: Path) -> CertificateAuthority:
    return CertificateAuthority.create(tmp_path / "pki", "rig CA")


def rig_broker(sites: list[Site], tmp_path: Path, ca: CertificateAuthority, **kw: Any) -> Site:
    site = install(tmp_path / "rig", ca, **kw)
    sites.append(site)
    site.broker.start()
    return site


def gateway_link(site: Site, **config: Any) -> MqttLink:
    user, password = creds(RIG)
    mqtt = site.broker.mqtt_config(
        username=user,
        password=password,
        allow_motion_commands=True,
        allow_commissioning_commands=True,
        **config,
    )
    return MqttLink(mqtt, RIG, backoff_initial_s=0.05, backoff_max_s=0.3, timeout_s=2.0)


async def collect(link: MqttLink, into: list[Command]) -> None:
    async for command in link.commands():
        into.append(command)


def full_log(broker: Broker) -> list[str]:
    return broker.log_path.read_text(errors="replace").splitlines()


def command(name: str, command_id: str) -> str:
    return json.dumps({"id": command_id, **PAYLOADS.get(name, {})})


# -- the ACL -----------------------------------------------------------------------------


async def test_only_the_users_the_acl_names_reach_the_gateway_with_a_command(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker

    received: list[Command] = []
    async with gateway_link(site) as link:
        await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
        reader = asyncio.create_task(collect(link, received))
        for user in MAY_PUBLISH:
            with Observer(b, credentials=creds(user)).connect() as client:
                for name in COMMANDS:
                    client.publish(f"{BASE}/cmd/{name}", command(name, f"{user}-{name}"))
        # Another rig's gateway may neither command this rig nor read its commands.
        with Observer(b, credentials=creds("other-rig")).connect(f"{BASE}/cmd/+") as other:
            other.publish(f"{BASE}/cmd/abort", command("abort", "other-rig-abort"))
            # Last, and allowed: once it is in, everything before it has been decided.
            with Observer(b, credentials=creds("operator")).connect() as operator:
                operator.publish(f"{BASE}/cmd/abort", command("abort", "end"))
            await deadline.eventually(
                lambda: any(c.id == "end" for c in received), 5.0, "the last command"
            )
            assert other.messages == []
        reader.cancel()
    got = {str(c.id) for c in received} - {"end"}
    expected = {f"{user}-{name}" for user, names in MAY_PUBLISH.items() for name in names}
    assert got == expected
    assert any("Denied PUBLISH from" in line for line in full_log(b))


async def test_nobody_but_the_gateway_publishes_in_its_name(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker

    with Observer(b, credentials=creds("dashboard")).connect(f"{BASE}/#") as watcher:
        for user in ("dashboard", "operator", "commissioning", "other-rig"):
            with Observer(b, credentials=creds(user)).connect() as client:
                client.publish(f"{BASE}/state", '{"state": "ready"}')
                client.publish(f"{BASE}/cmd/feed/result", '{"id": "x", "ok": true}')
                client.publish(f"{BASE}/events", '{"event": "placed"}')
        async with gateway_link(site) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
            link.publish_event({"event": "from-the-gateway"})
            await watcher.wait_topic(f"{BASE}/events")
        topics = {(m.topic, m.payload) for m in watcher.messages}
    assert (f"{BASE}/events", b'{"event":"from-the-gateway"}') in topics
    assert {t for t, _ in topics} <= {f"{BASE}/events", f"{BASE}/status"}
    assert len([t for t, _ in topics if t.endswith("/events")]) == 1


async def test_only_the_commissioning_user_publishes_the_guides_progress(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker
    topic = f"{BASE}/commissioning"

    with Observer(b, credentials=creds("dashboard")).connect(topic) as watcher:
        for user in ("dashboard", "operator", "other-rig", "commissioning"):
            with Observer(b, credentials=creds(user)).connect() as client:
                client.publish(topic, json.dumps({"from": user}))
        await watcher.wait_topic(topic)
        await asyncio.sleep(0.3)  # what the broker would still pass on
        senders = [json.loads(m.payload)["from"] for m in watcher.on(topic)]
    assert senders == ["commissioning"]


PERSONS = ("dashboard", "operator", "commissioning")


def rig_topics(name: str) -> list[str]:
    """Every topic a rig called `name` publishes (and the Home Assistant configs)."""
    base = f"rodfeed/{name}"
    return [
        *(f"{base}/{t}" for t in ("status", "state", "sensors", "target", "events", "bridge")),
        f"{base}/cmd/feed/result",
        *(f"homeassistant/sensor/{name}_{s}/config" for s in ("lift", "state", "last_feed")),
        f"homeassistant/binary_sensor/{name}_robot_ready/config",
    ]


async def test_no_person_publishes_a_rig_of_its_own_name(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    """A user who is not a rig cannot make one appear: `dashboard` publishing
    rodfeed/dashboard/state was a rig on every page and in Home Assistant."""
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker

    with Observer(b, credentials=creds("dashboard")).connect(
        "rodfeed/#", "homeassistant/#"
    ) as watcher:
        for user in PERSONS:
            with Observer(b, credentials=creds(user)).connect() as client:
                for topic in rig_topics(user):
                    client.publish(topic, json.dumps({"fake": user}), retain=True)
        # Last, and allowed: once it is in, everything before it has been decided.
        with Observer(b, credentials=creds("other-rig")).connect() as rig:
            rig.publish("rodfeed/other-rig/state", '{"state": "ready"}', retain=True)
        await watcher.wait_topic("rodfeed/other-rig/state")
        topics = [m.topic for m in watcher.messages]
    assert topics == ["rodfeed/other-rig/state"]
    denied = [line for line in full_log(b) if "Denied PUBLISH" in line]
    assert len(denied) == len(PERSONS) * len(rig_topics("x"))


async def test_commissioning_writes_the_progress_of_the_rigs_the_acl_names_alone(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker
    listed = [f"rodfeed/{RIG}/commissioning", "rodfeed/other-rig/commissioning"]
    unlisted = ["rodfeed/not-a-rig/commissioning", "rodfeed/dashboard/commissioning"]

    async def body() -> set[str]:
        with Observer(b, credentials=creds("dashboard")).connect("rodfeed/+/commissioning") as w:
            with Observer(b, credentials=creds("commissioning")).connect() as engineer:
                for topic in [*unlisted, *listed]:
                    engineer.publish(topic, '{"phase": "teaching"}', retain=True)
            await w.wait_for(lambda ms: {m.topic for m in ms} >= set(listed), 5.0, "progress")
            await asyncio.sleep(0.3)  # what the broker would still pass on
            return {m.topic for m in w.messages}

    assert await body() == set(listed)


async def test_a_dashboard_cannot_feed_and_an_operator_can(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority, model: Path
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker

    link = gateway_link(site)
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
        with Observer(b, credentials=creds("operator")).connect(
            f"{BASE}/cmd/feed/result"
        ) as operator:
            with Observer(
                b, credentials=creds("dashboard"), client_id="dashboard-panel"
            ).connect() as dashboard:
                dashboard.publish(f"{BASE}/cmd/feed", command("feed", "from-dashboard"))
            operator.publish(f"{BASE}/cmd/feed", command("feed", "from-operator"))
            results = await operator.wait_topic(f"{BASE}/cmd/feed/result", timeout_s=15.0)
            answer = json.loads(results[0].payload)
            assert answer["id"] == "from-operator"
            assert answer["ok"] is True, answer
            await asyncio.sleep(0.5)
            assert len(operator.on(f"{BASE}/cmd/feed/result")) == 1
        # The gateway saw one feed over MQTT: the operator's.
        ids = [r.request.reply_to.id for r in system.gateway.history if r.request.reply_to]
        assert ids == ["from-operator"]
    denied = [line for line in full_log(b) if "Denied PUBLISH from dashboard-panel" in line]
    assert len(denied) == 1
    assert f"'{BASE}/cmd/feed'" in denied[0]


async def test_a_rig_writes_its_own_discovery_configs_and_dashboards_read_them(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority, model: Path
) -> None:
    """interfaces §12 through the shipped ACL: the gateway's user writes its configs
    under homeassistant/, nobody else writes them, and the readers read them."""
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker
    forged = f"homeassistant/sensor/{RIG}_lift/config"
    other = "homeassistant/sensor/other-rig_lift/config"

    async def body() -> dict[str, set[str]]:
        readers = {u: Observer(b, credentials=creds(u)) for u in MAY_PUBLISH}
        for reader in readers.values():
            reader.connect("homeassistant/#")
        try:
            for user in ("other-rig", "dashboard", "operator", "commissioning"):
                with Observer(b, credentials=creds(user)).connect() as client:
                    client.publish(forged, '{"forged": true}', retain=True)
            # Every rig with a block of its own writes its own, under its own name.
            with Observer(b, credentials=creds("other-rig")).connect() as client:
                client.publish(other, '{"name": "other"}', retain=True)
            link = gateway_link(site)
            async with running_system(tmp_path, model=model, mqtt=link) as system:
                expected = set(discovery_configs(system.config, __version__))
                for reader in readers.values():
                    await reader.wait_for(
                        lambda ms: expected <= {m.topic for m in ms}, 10.0, "the configs"
                    )
            return {u: {m.topic for m in r.messages} for u, r in readers.items()} | {
                "expected": expected,
                "forged": {
                    m.topic for m in readers["dashboard"].messages if b"forged" in m.payload
                },
            }
        finally:
            for reader in readers.values():
                reader.close()

    seen = await body()
    assert seen.pop("forged") == set()
    expected = seen.pop("expected")
    assert len(expected) > 6
    for user, topics in seen.items():
        assert topics == expected | {other}, user
    denied = [line for line in full_log(b) if "Denied PUBLISH" in line and forged in line]
    assert len(denied) == 4


async def test_the_gateway_logs_in_by_certificate_on_the_mutual_tls_listener(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker
    client: Leaf = rig_ca.issue(RIG, client=True)
    # No user name: the broker takes the certificate's common name as the user.
    mqtt = b.mqtt_config(
        port=site.mutual_port,
        cert_file=str(client.cert),
        key_file=str(client.key),
        allow_motion_commands=True,
    )

    received: list[Command] = []
    with Observer(b, credentials=creds("dashboard")).connect(f"{BASE}/status") as watcher:
        async with MqttLink(mqtt, RIG, timeout_s=2.0) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "mutual TLS link")
            await watcher.wait_for(lambda ms: any(m.text() == "online" for m in ms), what="online")
            reader = asyncio.create_task(collect(link, received))
            with Observer(b, credentials=creds("operator")).connect() as operator:
                operator.publish(f"{BASE}/cmd/feed", command("feed", "by-certificate"))
            await deadline.eventually(lambda: bool(received), 5.0, "the command")
            reader.cancel()
    assert [c.id for c in received] == ["by-certificate"]


# -- the bridge --------------------------------------------------------------------------


class Proxy:
    """A TCP forwarder on loopback standing for the mine network: `cut()` closes every
    connection and refuses new ones, `restore()` listens again on the same port."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = free_port()
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    async def restore(self) -> None:
        self._server = await asyncio.start_server(self._serve, "127.0.0.1", self.port)

    async def cut(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        for writer in list(self._writers):
            writer.transport.abort()
        self._writers.clear()
        if server is not None:
            await server.wait_closed()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.target_port)
        except OSError:
            writer.transport.abort()
            return
        self._writers |= {writer, up_writer}

        async def pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
            with contextlib.suppress(OSError, asyncio.CancelledError):
                while data := await src.read(65536):
                    dst.write(data)
                    await dst.drain()
            dst.transport.abort()

        await asyncio.gather(pump(reader, up_writer), pump(up_reader, writer))


@contextlib.asynccontextmanager
async def proxy_to(port: int) -> AsyncIterator[Proxy]:
    proxy = Proxy(port)
    await proxy.restore()
    try:
        yield proxy
    finally:
        await proxy.cut()


def event_numbers(observer: Observer) -> list[int]:
    return [json.loads(m.payload)["n"] for m in observer.on(f"{BASE}/events")]


def bridge_state(observer: Observer) -> str | None:
    states = [m.text() for m in observer.on(f"{BASE}/bridge")]
    return states[-1] if states else None


@pytest.mark.timeout(90)
async def test_the_bridge_queues_events_while_the_mine_network_is_away(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    mine_ca = CertificateAuthority.create(tmp_path / "pki", "mine CA")
    mine = install(tmp_path / "mine", mine_ca)
    sites.append(mine)
    mine.broker.start()

    async with proxy_to(mine.broker.port) as network:
        rig = rig_broker(sites, tmp_path, rig_ca, bridge_to=(network.port, mine_ca))
        with (
            Observer(mine.broker, credentials=creds("dashboard")).connect(f"{BASE}/#") as at_mine,
            Observer(rig.broker, credentials=creds("dashboard")).connect(
                f"{BASE}/bridge"
            ) as at_rig,
        ):
            await at_mine.wait_for(lambda _: bridge_state(at_mine) == "1", 15.0, "bridge")
            async with gateway_link(rig) as link:
                await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
                for n in range(5):
                    link.publish_event({"event": "test", "n": n})
                await at_mine.wait_for(
                    lambda _: event_numbers(at_mine) == list(range(5)), 10.0, "events"
                )

                await network.cut()
                await at_rig.wait_for(lambda _: bridge_state(at_rig) == "0", 10.0, "down")
                # Its will: the mine's dashboards learn that the rig is out of reach.
                await at_mine.wait_for(lambda _: bridge_state(at_mine) == "0", 10.0, "will")
                for n in range(5, 60):
                    link.publish_event({"event": "test", "n": n})
                # A command given at the mine meanwhile is not kept for later.
                with Observer(mine.broker, credentials=creds("operator")).connect() as op:
                    op.publish(f"{BASE}/cmd/feed", command("feed", "while-away"))
                await deadline.eventually(lambda: link.pending == 0, 5.0, "published")
                await asyncio.sleep(0.5)
                assert event_numbers(at_mine) == list(range(5))

                received: list[Command] = []
                reader = asyncio.create_task(collect(link, received))
                await network.restore()
                # QoS 1 is at least once: an event in flight when the network went
                # may come twice. Each comes, and in order of its first arrival.
                await at_mine.wait_for(
                    lambda _: list(dict.fromkeys(event_numbers(at_mine))) == list(range(60)),
                    30.0,
                    "the queued events, in order",
                )
                assert bridge_state(at_mine) == "1"
                # Commands come back over the bridge: an operator at the mine aborts.
                with Observer(mine.broker, credentials=creds("operator")).connect(
                    f"{BASE}/cmd/abort/result"
                ) as operator:
                    operator.publish(f"{BASE}/cmd/abort", command("abort", "from-mine"))
                    await deadline.eventually(lambda: bool(received), 10.0, "the command")
                    await link.answer(received[0], ok=True, result={})
                    answer = await operator.wait_topic(f"{BASE}/cmd/abort/result")
                reader.cancel()
                assert [c.id for c in received] == ["from-mine"]
                assert json.loads(answer[0].payload)["id"] == "from-mine"


# -- packet sizes ------------------------------------------------------------------------

MAX_PACKET_BYTES = 262144  # rodfeed.conf's max_packet_size
LARGEST_STATE_BYTES = 128 * 1024  # gateway.state.MAX_STATE_BYTES


def shipped_setting(name: str, text: str) -> int:
    found = re.search(rf"^{name} (\d+)$", text, re.MULTILINE)
    assert found is not None, f"no {name}"
    return int(found.group(1))


def test_every_shipped_file_bounds_the_packet_size() -> None:
    conf = (SHIPPED / "rodfeed.conf").read_text()
    bridge = (SHIPPED / "bridge-to-mine.conf").read_text()
    assert shipped_setting("max_packet_size", conf) == MAX_PACKET_BYTES
    assert shipped_setting("bridge_max_packet_size", bridge) == MAX_PACKET_BYTES
    from drivers.mqtt.link import MAX_PUBLISH_BYTES  # noqa: PLC0415
    from gateway.service.state import MAX_STATE_BYTES  # noqa: PLC0415

    # The largest message rodfeed sends, with room: the state, and any publish at all.
    assert MAX_STATE_BYTES == LARGEST_STATE_BYTES
    assert MAX_STATE_BYTES * 2 == MAX_PACKET_BYTES
    assert MAX_STATE_BYTES < MAX_PUBLISH_BYTES < MAX_PACKET_BYTES - 1024


def blast(broker: Broker, topic: str, size: int, **observer: Any) -> bool:
    """Publish `size` bytes on `topic` (QoS 1) as a client of its own; whether the
    broker took it (False: it closed the connection instead)."""
    client = Observer(broker, **observer).connect()
    try:
        info = client.client.publish(topic, b"{" + b" " * (size - 2) + b"}", qos=1)
        with contextlib.suppress(RuntimeError, ValueError):
            info.wait_for_publish(timeout=5)
        return info.is_published()
    finally:
        with contextlib.suppress(Exception):
            client.close()


@pytest.mark.parametrize("listener", ["password", "mutual-tls"])
async def test_an_oversize_command_is_refused_by_the_broker_not_read_by_the_gateway(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority, listener: str
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker
    if listener == "password":
        sender: dict[str, Any] = {"credentials": creds("operator")}
    else:
        leaf = rig_ca.issue("operator", client=True)
        sender = {"port": site.mutual_port, "client_cert": (leaf.cert, leaf.key)}

    async def body() -> list[Any]:
        with Observer(b, credentials=creds("dashboard")).connect(f"{BASE}/cmd/#") as watcher:
            async with gateway_link(site) as link:
                await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
                received: list[Command] = []
                reader = asyncio.create_task(collect(link, received))
                took = await asyncio.to_thread(
                    blast, b, f"{BASE}/cmd/feed", MAX_PACKET_BYTES + 1, **sender
                )
                assert not took
                with Observer(b, credentials=creds("operator")).connect() as operator:
                    operator.publish(f"{BASE}/cmd/abort", command("abort", "after"))
                await deadline.eventually(lambda: bool(received), 5.0, "the abort after it")
                reader.cancel()
                assert link.connected  # the gateway itself was never disconnected
            assert [c.id for c in received] == ["after"]
            return [(m.topic, len(m.payload)) for m in watcher.messages]

    # Not passed on to anyone: the gateway had nothing to refuse (no result at all).
    assert await body() == [(f"{BASE}/cmd/abort", len(command("abort", "after")))]
    assert any("disconnected due to oversize packet" in line for line in full_log(b))


async def test_the_gateway_never_sends_what_would_get_it_disconnected(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    site = rig_broker(sites, tmp_path, rig_ca)
    b = site.broker

    with Observer(b, credentials=creds("dashboard")).connect(f"{BASE}/#") as watcher:
        async with gateway_link(site) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
            big = {"state": "ready", "pad": "x" * (MAX_PACKET_BYTES + 10)}
            link.publish_retained("state", big)
            link.publish_event({"event": "after"})
            await watcher.wait_topic(f"{BASE}/events")
            assert link.connected
            assert link.reconnects == 0
            assert link.dropped == 1
        assert watcher.on(f"{BASE}/state") == []


@pytest.mark.timeout(60)
async def test_the_largest_state_crosses_the_bridge_and_an_oversize_message_does_not(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    mine_ca = CertificateAuthority.create(tmp_path / "pki", "mine CA")
    mine = install(tmp_path / "mine", mine_ca)
    sites.append(mine)
    mine.broker.start()
    largest = {"state": "ready", "pad": ""}
    largest["pad"] = "x" * (LARGEST_STATE_BYTES - len(json.dumps(largest)))

    rig = rig_broker(sites, tmp_path, rig_ca, bridge_to=(mine.broker.port, mine_ca))
    with Observer(mine.broker, credentials=creds("dashboard")).connect(f"{BASE}/#") as at_mine:
        await at_mine.wait_for(lambda _: bridge_state(at_mine) == "1", 15.0, "bridge")
        async with gateway_link(rig) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "the gateway's link")
            link.publish_retained("state", largest)
            got = await at_mine.wait_topic(f"{BASE}/state", timeout_s=10.0)
            assert json.loads(got[-1].payload) == largest
        # Over the limit, from the rig's own user on the rig's broker: never at the mine.
        assert not await asyncio.to_thread(
            blast, rig.broker, f"{BASE}/events", MAX_PACKET_BYTES + 1, credentials=creds(RIG)
        )
        # And at the mine, for the rig's commands: never over the bridge to the rig.
        assert not await asyncio.to_thread(
            blast,
            mine.broker,
            f"{BASE}/cmd/feed",
            MAX_PACKET_BYTES + 1,
            credentials=creds("operator"),
        )
        await asyncio.sleep(0.5)
        assert at_mine.on(f"{BASE}/events") == []
        assert bridge_state(at_mine) == "1"


@pytest.mark.timeout(60)
async def test_the_guides_progress_crosses_the_bridge_to_the_mine(
    sites: list[Site], tmp_path: Path, rig_ca: CertificateAuthority
) -> None:
    """`rodfeed commission` on the rig's broker: the mine's dashboards see its progress,
    which the bridge publishes there as the rig's user."""
    mine_ca = CertificateAuthority.create(tmp_path / "pki", "mine CA")
    mine = install(tmp_path / "mine", mine_ca)
    sites.append(mine)
    mine.broker.start()
    topic = f"{BASE}/commissioning"

    rig = rig_broker(sites, tmp_path, rig_ca, bridge_to=(mine.broker.port, mine_ca))
    with Observer(mine.broker, credentials=creds("dashboard")).connect(f"{BASE}/#") as at_mine:
        await at_mine.wait_for(lambda _: bridge_state(at_mine) == "1", 15.0, "bridge")
        with Observer(rig.broker, credentials=creds("commissioning")).connect() as guide:
            guide.publish(topic, '{"phase": "teaching", "k": 3}', retain=True)
        got = await at_mine.wait_topic(topic, timeout_s=10.0)
        assert json.loads(got[-1].payload) == {"phase": "teaching", "k": 3}
