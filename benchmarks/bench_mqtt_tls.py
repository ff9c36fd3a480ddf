"""What TLS costs the gateway's MQTT connect, against real Mosquitto on loopback.

    .venv/bin/python benchmarks/bench_mqtt_tls.py [--connects N]

For plain MQTT, TLS (the broker's certificate checked against the CA, host name
checked) and mutual TLS (a client certificate too), each with and without the
broker's `set_tcp_nodelay true` (the shipped deploy/mosquitto/rodfeed.conf sets
it): the median and the maximum of N connects with the gateway's own connect
(`drivers.mqtt.transport.connect`, CONNECT to CONNACK, TLS handshake included).
Certificates are EC P-256, made here (tests/support/certs.py). Prints figures; asserts
nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.mqtt import transport
from tests.support.broker import Broker, BrokerTls, free_port
from tests.support.certs import CertificateAuthority

HOSTS = ("127.0.0.1", "localhost")


async def connect_times_s(broker: Broker, overrides: dict[str, object], n: int) -> list[float]:
    config = broker.mqtt_config(**overrides)
    context = transport.build_tls_context(config)
    times: list[float] = []
    for i in range(n):
        start = time.perf_counter()
        client = await transport.connect(config, f"bench-{i}", tls_context=context)
        times.append(time.perf_counter() - start)
        await client.__aexit__(None, None, None)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--connects", type=int, default=60)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        ca = CertificateAuthority.create(tmp / "ca", "rodfeed bench CA")
        server = ca.issue("broker", hosts=HOSTS)
        client = ca.issue("zdy4500lk-01", client=True)
        cases: list[tuple[str, BrokerTls | None, dict[str, object]]] = [
            ("plain MQTT", None, {}),
            ("TLS", BrokerTls(ca.cert, server.cert, server.key), {"tls": True}),
            (
                "mutual TLS",
                BrokerTls(ca.cert, server.cert, server.key, require_certificate=True),
                {"tls": True, "cert_file": str(client.cert), "key_file": str(client.key)},
            ),
        ]
        for nodelay in (True, False):
            for name, tls, overrides in cases:
                port = free_port()
                lines = [f"listener {port} 127.0.0.1", "allow_anonymous true"]
                lines += tls.lines() if tls is not None else []
                lines += ["set_tcp_nodelay true"] if nodelay else []
                directory = tmp / f"{name.replace(' ', '-')}-{nodelay}"
                broker = Broker(directory, port=port, config="\n".join(lines))
                settings = {"ca_file": str(ca.cert), **overrides} if tls is not None else overrides
                broker.start()
                try:
                    times_s = asyncio.run(connect_times_s(broker, settings, args.connects))
                finally:
                    broker.stop()
                ms = [t * 1e3 for t in times_s]
                print(
                    f"{name:<11} set_tcp_nodelay {'true ' if nodelay else 'false'}: "
                    f"median {statistics.median(ms):6.2f} ms, max {max(ms):6.2f} ms "
                    f"({len(ms)} connects)"
                )


if __name__ == "__main__":
    main()
