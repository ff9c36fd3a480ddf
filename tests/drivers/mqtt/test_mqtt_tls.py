"""TLS and mutual TLS to a real Mosquitto (interfaces §10), with certificates the tests
make (`tests/support/certs.py`): the right CA connects; a wrong CA, a certificate for another host
name and an expired certificate each fail with their own message, in the log and in
`MqttLink.last_error` / `stats()`, are retried with the link's backoff and never get a
connection; the gateway keeps serving CAN meanwhile. Files of `[mqtt]` that cannot be
used are configuration errors (`rodfeed command` exits 2 on them)."""

from __future__ import annotations

import asyncio
import json
import logging
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives import serialization

from config.links import MqttConfig
from drivers.mqtt import (
    MqttConfigError,
    MqttLink,
    MqttTlsConfigError,
    MqttTlsError,
    TlsFailure,
    transport,
)
from tests.support import deadline
from tests.support.broker import Broker, BrokerFactory, BrokerTls, Observer
from tests.support.certs import CertificateAuthority, Leaf
from tests.support.cli import RODFEED
from tests.support.gateway_harness import running_system

RIG = "rig-tls"
BASE = f"rodfeed/{RIG}"
HOSTS = ("127.0.0.1", "localhost")


@dataclass(frozen=True)
class Pki:
    ca: CertificateAuthority
    rogue: CertificateAuthority  # a CA nobody here trusts
    broker: Leaf
    other_host: Leaf  # signed by `ca`, for another broker's name
    expired: Leaf  # signed by `ca`, for the right names, ended yesterday
    client: Leaf  # the gateway's client certificate, signed by `ca`
    rogue_client: Leaf  # a client certificate signed by `rogue`


@pytest.fixture
def pki(tmp_path: Path) -> Pki:
    ca = CertificateAuthority.create(tmp_path / "pki", "rig CA")
    rogue = CertificateAuthority.create(tmp_path / "pki", "rogue CA")
    return Pki(
        ca=ca,
        rogue=rogue,
        broker=ca.issue("broker", hosts=HOSTS),
        other_host=ca.issue("other-broker", hosts=("other-broker.example",)),
        expired=ca.issue("broker", hosts=HOSTS, expired=True),
        client=ca.issue(RIG, client=True),
        rogue_client=rogue.issue(RIG, client=True),
    )


def tls_broker(make: BrokerFactory, pki: Pki, leaf: Leaf | None = None, **kw: Any) -> Broker:
    leaf = leaf or pki.broker
    return make(tls=BrokerTls(pki.ca.cert, leaf.cert, leaf.key, **kw))


def make_link(config: MqttConfig, **kw: Any) -> MqttLink:
    kw.setdefault("backoff_initial_s", 0.05)
    kw.setdefault("backoff_max_s", 0.2)
    kw.setdefault("timeout_s", 1.0)
    return MqttLink(config, RIG, **kw)


def online(observer: Observer) -> bool:
    return [m.text() for m in observer.on(f"{BASE}/status")][-1:] == ["online"]


async def test_the_link_connects_with_the_right_ca(broker_factory: BrokerFactory, pki: Pki) -> None:
    b = tls_broker(broker_factory, pki)

    with Observer(b).connect(f"{BASE}/#") as observer:
        async with make_link(b.mqtt_config()) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "TLS connection")
            link.publish_event({"event": "hello"})
            await observer.wait_topic(f"{BASE}/events")
            await observer.wait_for(lambda _: online(observer), what="online")
            stats = link.stats()
            assert stats.tls is True
            assert stats.broker == f"mqtts://127.0.0.1:{b.port}"
            assert stats.last_error is None
            assert stats.tls_failure is None


async def test_the_host_name_is_checked_for_a_dns_name_too(
    broker_factory: BrokerFactory, pki: Pki
) -> None:
    # The broker's certificate names both; connecting by name works like by address.
    b = tls_broker(broker_factory, pki)

    async with make_link(b.mqtt_config(host="localhost")) as link:
        await deadline.eventually(lambda: link.connected, 5.0, "TLS connection by name")


async def test_mutual_tls_connects_with_the_client_certificate(
    broker_factory: BrokerFactory, pki: Pki
) -> None:
    b = tls_broker(broker_factory, pki, require_certificate=True)
    config = b.mqtt_config(cert_file=str(pki.client.cert), key_file=str(pki.client.key))

    with Observer(b, client_cert=(pki.client.cert, pki.client.key)).connect(
        f"{BASE}/#"
    ) as observer:
        async with make_link(config) as link:
            await deadline.eventually(lambda: link.connected, 5.0, "mutual TLS")
            await observer.wait_for(lambda _: online(observer), what="online")
            # The broker authenticates us by the certificate: motion needs credentials.
            assert link.has_credentials
    assert "New client connected" in b.log()


async def first_failure(link: MqttLink, attempts: int = 3) -> MqttTlsError:
    """The link's TLS failure, once it has retried it a few times with its backoff."""
    await deadline.eventually(
        lambda: len(link.recent_backoffs_s) >= attempts, 10.0, f"{attempts} attempts"
    )
    assert not link.connected
    assert link.connections == 0
    error = link.last_error
    assert isinstance(error, MqttTlsError), repr(error)
    return error


@pytest.mark.parametrize(
    ("case", "failure", "message"),
    [
        (
            "wrong CA",
            TlsFailure.UNTRUSTED,
            "cannot connect to mqtts://127.0.0.1:{port}: TLS: the broker's certificate is not "
            "signed by a CA in ca_file {ca_file} (self-signed certificate in certificate "
            "chain)",
        ),
        (
            "wrong host name",
            TlsFailure.HOST_NAME,
            "cannot connect to mqtts://127.0.0.1:{port}: TLS: the broker's certificate is not "
            "valid for the host name '127.0.0.1' (the name rodfeed connects to must be in "
            "its subjectAltName)",
        ),
        (
            "expired",
            TlsFailure.EXPIRED,
            "cannot connect to mqtts://127.0.0.1:{port}: TLS: the broker's certificate has expired",
        ),
    ],
)
async def test_a_bad_broker_certificate_is_reported_retried_and_never_connects(
    broker_factory: BrokerFactory,
    pki: Pki,
    caplog: pytest.LogCaptureFixture,
    case: str,
    failure: TlsFailure,
    message: str,
) -> None:
    leaf = {"wrong CA": pki.broker, "wrong host name": pki.other_host, "expired": pki.expired}
    b = tls_broker(broker_factory, pki, leaf[case])
    # The wrong CA: the broker's certificate is fine, but we trust another CA.
    ca_file = pki.rogue.cert if case == "wrong CA" else pki.ca.cert
    config = b.mqtt_config(ca_file=str(ca_file))
    expected = message.format(port=b.port, ca_file=ca_file)

    with caplog.at_level(logging.WARNING, logger="drivers.mqtt.link"):
        async with make_link(config) as link:
            error = await first_failure(link)
            assert str(error) == expected
            assert error.failure is failure
            stats = link.stats()
            assert stats.last_error == expected
            assert stats.tls_failure == failure.value
            assert stats.connected is False
            assert stats.as_json()["tls_failure"] == failure.value
    # Said once in the log, not once per attempt, with the wait before the next try.
    said = [r.getMessage() for r in caplog.records if expected in r.getMessage()]
    assert len(said) == 1, said
    assert said[0].startswith(f"MQTT: {expected}; retrying (next in ")
    # No MQTT connection was ever made: the broker never got as far as a CONNECT.
    assert "New client connected" not in b.log()


async def test_a_broker_that_wants_a_client_certificate_says_so(
    broker_factory: BrokerFactory, pki: Pki
) -> None:
    b = tls_broker(broker_factory, pki, require_certificate=True)

    async with make_link(b.mqtt_config()) as link:
        error = await first_failure(link, attempts=2)
    assert error.failure is TlsFailure.CLIENT_CERTIFICATE_REQUIRED
    assert str(error) == (
        f"cannot connect to mqtts://127.0.0.1:{b.port}: TLS: the broker requires a client "
        "certificate (set [mqtt] cert_file and key_file)"
    )

    rogue = b.mqtt_config(cert_file=str(pki.rogue_client.cert), key_file=str(pki.rogue_client.key))
    async with make_link(rogue) as link:
        error = await first_failure(link, attempts=2)
    assert error.failure is TlsFailure.CLIENT_CERTIFICATE_REFUSED
    assert str(error) == (
        f"cannot connect to mqtts://127.0.0.1:{b.port}: TLS: the broker refused our client "
        f"certificate {pki.rogue_client.cert} (tlsv1 alert unknown ca)"
    )
    assert "New client connected" not in b.log()


async def test_can_is_served_while_tls_fails_and_the_link_recovers(
    tmp_path: Path, model: Path, broker_factory: BrokerFactory, pki: Pki
) -> None:
    # The broker's certificate has expired: the gateway goes on serving the PLC, and once
    # the broker has a valid certificate again (same port), the link connects by itself.
    b = tls_broker(broker_factory, pki, pki.expired)
    good = broker_factory(
        start=False, port=b.port, tls=BrokerTls(pki.ca.cert, pki.broker.cert, pki.broker.key)
    )

    link = make_link(b.mqtt_config())
    async with running_system(tmp_path, model=model, mqtt=link) as system:
        await first_failure(link, attempts=2)
        assert await system.feed(rod=3) == [0x00, 0x01, 0x02]
        assert await system.feed(rod=4) == [0x00, 0x01, 0x02]
        assert system.gateway.state.value == "ready"
        # The link retries all along: on a loaded machine one try may end in a connect
        # timeout (no TLS failure) rather than the handshake. The next TLS one is awaited,
        # then the document read in the same turn of the loop.
        await deadline.eventually(
            lambda: link.stats().tls_failure == "expired", 10.0, "an expired certificate"
        )
        # Said in the state document (and STATUS=), not only in the log.
        mqtt = system.gateway.state_json()["mqtt"]
        assert mqtt["connected"] is False
        assert mqtt["tls_failure"] == "expired"
        assert "the broker's certificate has expired" in mqtt["last_error"]
        assert system.gateway.status_line() == (f"rodfeed ready (MQTT: {mqtt['last_error']})")
        b.kill()
        good.start()
        await deadline.eventually(lambda: link.connected, 10.0, "the link back")

        def states(messages: list[Any]) -> list[dict[str, Any]]:
            return [json.loads(x.payload) for x in messages if x.topic.endswith("/state")]

        with Observer(good).connect(f"{BASE}/#") as observer:
            received = await observer.wait_for(
                lambda m: any(s["mqtt"]["connected"] for s in states(m)),
                what="a state made while connected",
            )
        # Once connected again, the state says what had failed.
        state = [s for s in states(received) if s["mqtt"]["connected"]][-1]
        assert state["mqtt"]["tls_failure"] == "expired"
        assert await system.feed(rod=5) == [0x00, 0x01, 0x02]


# -- files that cannot be used: configuration errors -----------------------------------------


def _tls(**files: str) -> MqttConfig:
    return MqttConfig(enabled=True, tls=True, **files)


def test_unusable_tls_files_are_configuration_errors(tmp_path: Path, pki: Pki) -> None:
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    missing = tmp_path / "missing.pem"
    cases = {
        f"[mqtt] ca_file {missing}: No such file or directory": _tls(ca_file=str(missing)),
        f"[mqtt] ca_file {junk}: not a PEM CA bundle": _tls(ca_file=str(junk)),
        f"[mqtt] key_file {missing}: No such file or directory": _tls(
            cert_file=str(pki.client.cert), key_file=str(missing)
        ),
        # A key that is not the certificate's.
        f"[mqtt] cert_file {pki.client.cert} / key_file {pki.broker.key}: not a PEM "
        "certificate and its key": _tls(
            cert_file=str(pki.client.cert), key_file=str(pki.broker.key)
        ),
    }
    for start, config in cases.items():
        with pytest.raises(MqttTlsConfigError) as raised:
            MqttLink(config, RIG)
        assert str(raised.value).startswith(start), str(raised.value)
        assert isinstance(raised.value, MqttConfigError)


def test_an_encrypted_key_is_refused_not_prompted_for(tmp_path: Path, pki: Pki) -> None:
    key = serialization.load_pem_private_key(pki.client.key.read_bytes(), None)
    encrypted = tmp_path / "encrypted.key"
    encrypted.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.BestAvailableEncryption(b"secret"),
        )
    )
    config = _tls(cert_file=str(pki.client.cert), key_file=str(encrypted))
    with pytest.raises(MqttTlsConfigError, match="the key is encrypted"):
        transport.build_tls_context(config)


def test_the_context_checks_host_names_and_loads_the_ca(pki: Pki) -> None:
    context = transport.build_tls_context(_tls(ca_file=str(pki.ca.cert)))
    assert context is not None
    assert context.check_hostname is True
    assert [c["subject"] for c in context.get_ca_certs()] == [((("commonName", "rig CA"),),)]
    assert transport.build_tls_context(MqttConfig()) is None


def test_rodfeed_command_refuses_an_unusable_ca_file(tmp_path: Path) -> None:
    config = tmp_path / "operator.toml"
    missing = tmp_path / "missing-ca.pem"
    config.write_text(f'[mqtt]\nenabled = true\ntls = true\nca_file = "{missing}"\n')
    done = subprocess.run(
        [RODFEED, "command", "abort", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2, done.stdout + done.stderr
    assert f"[mqtt] ca_file {missing}: No such file or directory" in done.stderr


async def test_rodfeed_command_speaks_mutual_tls(
    tmp_path: Path, broker_factory: BrokerFactory, pki: Pki
) -> None:
    b = tls_broker(broker_factory, pki, require_certificate=True)
    config = tmp_path / "operator.toml"
    config.write_text(
        "[mqtt]\nenabled = true\ntls = true\n"
        f'host = "127.0.0.1"\nport = {b.port}\nca_file = "{pki.ca.cert}"\n'
        f'cert_file = "{pki.client.cert}"\nkey_file = "{pki.client.key}"\n'
    )
    gateway = b.mqtt_config(cert_file=str(pki.client.cert), key_file=str(pki.client.key))

    async with MqttLink(gateway, "zdy4500lk-01") as link:
        await deadline.eventually(lambda: link.connected, 5.0, "gateway link")

        async def answer() -> None:
            async for command in link.commands():
                await link.answer(command, ok=True, result={"aborted": []})
                return

        answering = asyncio.create_task(answer())
        done = await asyncio.to_thread(
            subprocess.run,
            [RODFEED, "command", "abort", "--timeout", "10", "--config", str(config)],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        await answering
        assert done.returncode == 0, done.stdout + done.stderr
        assert json.loads(done.stdout)["ok"] is True
