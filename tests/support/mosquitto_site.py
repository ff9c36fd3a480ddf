"""A broker installed from the shipped files of `deploy/mosquitto/` (interfaces §10), as
tests/system/test_mosquitto_deploy.py and benchmarks/bench_mqtt_packet_size.py run it.

`install(directory, ca)` runs Mosquitto on the shipped ``rodfeed.conf`` (and
``bridge-to-mine.conf`` with `bridge_to`), with only what must differ on a test machine
put in: the certificates signed by `ca` and the password file for the paths under
``/etc/mosquitto/``, loopback ports for the listeners and the mine broker's address, the
bridge's password (each replacement must find its text, so a change of the shipped files
shows). The ACL is the shipped one with its rig block copied for ``other-rig``, as the
README says to do on the mine's broker. `USERS` are the users of the password file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tests.support.broker import Broker, BrokerTls, free_port, require_mosquitto
from tests.support.certs import CertificateAuthority
from tests.support.paths import ROOT

SHIPPED = ROOT / "deploy" / "mosquitto"
RIG = "zdy4500lk-01"  # the rig id of the shipped bridge
BASE = f"rodfeed/{RIG}"
USERS = {
    RIG: "rig-secret",
    "other-rig": "other-secret",
    "dashboard": "dashboard-secret",
    "operator": "operator-secret",
    "commissioning": "commissioning-secret",
}


def creds(user: str) -> tuple[str, str]:
    return user, USERS[user]


def rig_block(acl: str) -> str:
    """The shipped ACL's block for the rig `RIG` (its own lines, to copy per rig)."""
    start, end = f"# >>> rig {RIG}\n", f"# <<< rig {RIG}\n"
    if start not in acl:
        return ""  # an ACL that grants by pattern needs no block per rig
    return acl[acl.index(start) : acl.index(end) + len(end)]


def fleet_acl(directory: Path, rigs: tuple[str, ...] = ("other-rig",)) -> Path:
    """The shipped ACL, with the rig's block copied for each of `rigs`."""
    acl = (SHIPPED / "rodfeed.acl").read_text()
    path = directory / "rodfeed.acl"
    path.write_text(acl + "".join("\n" + rig_block(acl).replace(RIG, r) for r in rigs))
    return path


def localize(text: str, replacements: dict[str, str]) -> str:
    for old, new in replacements.items():
        assert old in text, f"the shipped file no longer has {old!r}"
        text = text.replace(old, new)
    assert "/etc/mosquitto/" not in text, text
    return text


@dataclass
class Site:
    """One broker installed from the shipped files: the rig's PC's, or the mine's."""

    broker: Broker
    mutual_port: int
    ca: CertificateAuthority


def install(
    directory: Path,
    ca: CertificateAuthority,
    *,
    bridge_to: tuple[int, CertificateAuthority] | None = None,
) -> Site:
    """A broker running the shipped rodfeed.conf (and bridge-to-mine.conf with
    `bridge_to`: the mine's port and CA), with certificates signed by `ca`."""
    require_mosquitto()
    etc = directory / "etc"
    (etc / "certs").mkdir(parents=True)
    leaf = ca.issue(f"{directory.name}-broker", hosts=("127.0.0.1", "localhost"))
    for name, source in (
        ("broker.crt", leaf.cert),
        ("broker.key", leaf.key),
        ("clients-ca.crt", ca.cert),
    ):
        (etc / "certs" / name).write_bytes(source.read_bytes())
    port, mutual = free_port(), free_port()
    config = localize(
        (SHIPPED / "rodfeed.conf").read_text(),
        {
            "listener 8883\n": f"listener {port} 127.0.0.1\n",
            "listener 8884\n": f"listener {mutual} 127.0.0.1\n",
            "/etc/mosquitto/rodfeed.acl": str(fleet_acl(directory)),
            "/etc/mosquitto/rodfeed.passwd": str(directory / "passwords"),
            "/etc/mosquitto/": f"{etc}/",
        },
    )
    if bridge_to is not None:
        mine_port, mine_ca = bridge_to
        (etc / "certs" / "mine-ca.crt").write_bytes(mine_ca.cert.read_bytes())
        config += "\n" + localize(
            (SHIPPED / "bridge-to-mine.conf").read_text(),
            {
                "address mine-broker.example:8883": f"address 127.0.0.1:{mine_port}",
                "remote_password CHANGE-ME": f"remote_password {USERS[RIG]}",
                "/etc/mosquitto/": f"{etc}/",
            },
        )
    broker = Broker(
        directory,
        users=USERS,
        port=port,
        tls=BrokerTls(ca.cert, leaf.cert, leaf.key),
        config=config,
    )
    return Site(broker, mutual, ca)
