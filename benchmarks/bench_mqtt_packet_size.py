"""The gateway's memory before and after a 120 MB `cmd/feed`, at the shipped broker
configuration and at one without `max_packet_size`.

    .venv/bin/python benchmarks/bench_mqtt_packet_size.py [--megabytes 120]

For each broker configuration: Mosquitto runs deploy/mosquitto/rodfeed.conf and
rodfeed.acl as the deploy tests install them (tests/system/test_mosquitto_deploy.py: test
certificates, a password file, loopback ports), once as shipped and once with its
`max_packet_size` line taken out (what a298ab3 shipped); a real `rodfeed run` logs in as
the rig over TLS (virtual CAN, no robot); the `operator` user publishes one payload of
the given size on ``rodfeed/<rig>/cmd/feed`` (QoS 1). Printed: the gateway process's
VmRSS before and after, and its VmHWM (the peak, /proc/<pid>/status), the broker's
VmHWM, what became of the message, and whether the gateway still answers an `abort`
afterwards. Asserts nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.broker import Observer
from tests.support.certs import CertificateAuthority
from tests.support.cli import RODFEED
from tests.support.mosquitto_site import RIG, USERS, Site, install

BASE = f"rodfeed/{RIG}"


def status_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of `pid`, in KiB."""
    found: dict[str, int] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            found[key] = int(value.split()[0])
    return found


def gateway_config(directory: Path, site: Site) -> Path:
    path = directory / "rodfeed.toml"
    path.write_text(
        textwrap.dedent(f"""
        rig_id = "{RIG}"
        [can]
        interface = "virtual"
        channel = "bench-packet-{os.getpid()}-{directory.name}"
        [robot]
        host = "127.0.0.1"
        status_port = 9
        modbus_port = 9
        [mqtt]
        enabled = true
        host = "127.0.0.1"
        port = {site.broker.port}
        tls = true
        ca_file = "{site.ca.cert}"
        username = "{RIG}"
        password = "{USERS[RIG]}"
        allow_motion_commands = true
        [paths]
        state_dir = "{directory / "state"}"
        [compensation]
        model = "{directory / "no-model.json"}"
        """)
    )
    return path


def wait(predicate: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


def results(observer: Observer, name: str) -> list[dict[str, object]]:
    return [json.loads(m.payload) for m in observer.on(f"{BASE}/cmd/{name}/result")]


def measure(directory: Path, ca: CertificateAuthority, size: int, limited: bool) -> None:
    site = install(directory, ca)
    if not limited:
        text = site.broker.config_path.read_text()
        kept = [line for line in text.splitlines() if not line.startswith("max_packet_size")]
        site.broker.config_path.write_text("\n".join(kept) + "\n")
    site.broker.start()
    gateway = subprocess.Popen(
        [RODFEED, "run", "--config", str(gateway_config(directory, site))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={k: v for k, v in os.environ.items() if not k.startswith("RODFEED_")},
    )
    dashboard = ("dashboard", USERS["dashboard"])
    operator = ("operator", USERS["operator"])
    try:
        with Observer(site.broker, credentials=dashboard).connect(f"{BASE}/#") as watcher:
            online = wait(lambda: [m.text() for m in watcher.on(f"{BASE}/status")][-1:]
                          == ["online"], 30.0)  # fmt: skip
            if not online:
                raise RuntimeError("the gateway did not come online")
            time.sleep(1.0)  # settled: its state published, its imports done
            before = status_kib(gateway.pid)
            sender = Observer(site.broker, credentials=operator).connect()
            start = time.monotonic()
            info = sender.client.publish(f"{BASE}/cmd/feed", b"{" + b" " * (size - 2) + b"}", qos=1)
            with contextlib.suppress(RuntimeError, ValueError):
                # Refused, paho reconnects and sends it again until this times out.
                info.wait_for_publish(timeout=30)
            taken = info.is_published()
            with contextlib.suppress(Exception):
                sender.close()
            wait(lambda: bool(results(watcher, "feed")), 60.0 if taken else 3.0)
            elapsed_s = time.monotonic() - start
            after = status_kib(gateway.pid)
            with Observer(site.broker, credentials=operator).connect() as again:
                again.publish(f"{BASE}/cmd/abort", json.dumps({"id": "after"}))
            alive = wait(lambda: bool(results(watcher, "abort")), 10.0)
        assert site.broker.pid is not None
        broker_peak = status_kib(site.broker.pid)["VmHWM"]
    finally:
        gateway.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            gateway.wait(timeout=15)
        gateway.kill()
        site.broker.kill()
    what = "as shipped (max_packet_size 262144)" if limited else "without max_packet_size"
    fate = "taken by the broker" if taken else "refused: the sender was disconnected"
    answer = results(watcher, "feed")
    print(f"broker {what}: a {size / 1e6:.0f} MB cmd/feed {fate}")
    print(
        f"  gateway VmRSS {before['VmRSS'] / 1024:6.1f} MiB before, "
        f"{after['VmRSS'] / 1024:6.1f} MiB after; VmHWM (peak) "
        f"{before['VmHWM'] / 1024:6.1f} -> {after['VmHWM'] / 1024:6.1f} MiB"
    )
    print(f"  broker VmHWM {broker_peak / 1024:6.1f} MiB; {elapsed_s:.1f} s until measured")
    print(f"  gateway's answer: {answer[0] if answer else 'none (it never saw the message)'}")
    print(f"  gateway answers an abort afterwards: {alive}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--megabytes", type=float, default=120.0)
    args = parser.parse_args()
    size = int(args.megabytes * 1e6)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        ca = CertificateAuthority.create(tmp / "pki", "bench CA")
        for limited in (True, False):
            measure(tmp / ("shipped" if limited else "unlimited"), ca, size, limited)


if __name__ == "__main__":
    main()
