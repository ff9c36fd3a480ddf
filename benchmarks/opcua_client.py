"""An OPC UA client in a process of its own, for bench_gateway.py --opcua: it subscribes
to every variable under Objects/Rig (publishing interval 50 ms) and, with --reads-per-s,
also reads them all that often; on SIGTERM (or after --seconds) it prints one JSON line:
notifications received, reads done.

    python benchmarks/opcua_client.py opc.tcp://127.0.0.1:4840/rodfeed/ [--reads-per-s N]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import time
from typing import Any

from asyncua import Client, ua

NAMESPACE = "urn:rodfeed:rig"


async def variables(node: Any) -> list[Any]:
    found = []
    for child in await node.get_children():
        name = await child.read_browse_name()
        if name.NamespaceIndex == 0:
            continue  # EngineeringUnits, EURange, method arguments
        if await child.read_node_class() == ua.NodeClass.Variable:
            found.append(child)
        else:
            found.extend(await variables(child))
    return found


async def run(url: str, reads_per_s: float, seconds: float) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    counts = {"notifications": 0, "reads": 0, "variables": 0}

    class Handler:
        def datachange_notification(self, node: Any, value: Any, data: Any) -> None:
            counts["notifications"] += 1

    async with Client(url, timeout=30) as client:
        ns = await client.get_namespace_index(NAMESPACE)
        rig = await client.nodes.objects.get_child(f"{ns}:Rig")
        nodes = await variables(rig)
        counts["variables"] = len(nodes)
        subscription = await client.create_subscription(50, Handler())
        await subscription.subscribe_data_change(nodes)
        print(json.dumps({"ready": True, "variables": len(nodes)}), flush=True)
        deadline = time.monotonic() + seconds
        period_s = 1.0 / reads_per_s if reads_per_s > 0 else None
        while not stop.is_set() and time.monotonic() < deadline:
            if period_s is None:
                try:
                    async with asyncio.timeout(0.5):
                        await stop.wait()
                except TimeoutError:
                    pass
                continue
            started = time.monotonic()
            await client.read_values(nodes)
            counts["reads"] += 1
            await asyncio.sleep(max(0.0, period_s - (time.monotonic() - started)))
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("url")
    parser.add_argument("--reads-per-s", type=float, default=0.0)
    parser.add_argument("--seconds", type=float, default=600.0)
    args = parser.parse_args()
    print(json.dumps(asyncio.run(run(args.url, args.reads_per_s, args.seconds))), flush=True)


if __name__ == "__main__":
    main()
